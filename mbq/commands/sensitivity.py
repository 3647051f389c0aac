"""`mbq sensitivity` (where bits matter, per Linear and per block) and `mbq allocate` (budgeted widths)."""

from __future__ import annotations

import contextlib
import json
import time
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from mbq.commands.common import (DEFAULT_DB, DbOption, DeviceOption, ModelOption, check_writable_dir, console, err_console,
                                 pick_device)
from mbq.errors import ConfigError, InputError


class Objective(str, Enum):
    planning = "planning"
    output = "output"


class Units(str, Enum):
    block = "block"
    layer = "layer"


def _widths(text: str, what: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"{what} must be a comma-separated list of integers, e.g. 2,3,4,6,8; got {text!r}") from None
    if not vals:
        raise InputError(f"{what} is empty")
    return vals


def _settings(bits: str, budget: str, problems: int, samples: int, seed: int, calib_episodes: int,
              act_bits: str = ""):
    from mbq.plan import get_budget
    from mbq.quant.sensitivity import SensitivitySettings

    b = get_budget(budget)
    topk = max(2, round(samples * b.topk / b.samples))
    return SensitivitySettings(bits=_widths(bits, "--bits"), problems=problems, samples=samples,
                               horizon=min(b.goal_H, 5), topk=topk, var_scale=b.var_scale, alpha=b.alpha,
                               seed=seed, calib_episodes=calib_episodes,
                               act_bits=_widths(act_bits, "--act-bits") if act_bits.strip() else ())


@contextlib.contextmanager
def _unit_bar(to_stderr: bool):
    """A progress bar over the measured units (elapsed, ETA); yields the callback for measure_sensitivity.
    On stderr when stdout carries JSON."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from mbq.commands.common import make_progress

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("ETA"), TimeRemainingColumn())
    with make_progress(*columns, console=err_console if to_stderr else console, transient=False) as p:
        task = p.add_task("sensitivity", total=None)

        def update(done: int, total: int, what: str) -> None:
            p.update(task, completed=done, total=total, description=f"sensitivity: {what}")

        yield update


def _open(db: Path):
    from mbq.db import open_registry

    return open_registry(db)


def sensitivity(
    model: ModelOption = "default",
    budget: Annotated[str, typer.Option("--budget", "-b", help="Budget whose CEM settings (topk share, std, alpha; "
                                        "horizon capped at 5) the planning sensitivity uses.")] = "bA",
    bits: Annotated[str, typer.Option("--bits", help="Widths to measure, comma-separated (2..8, 16).")] = "2,3,4,6,8",
    act_bits: Annotated[str, typer.Option(
        "--act-bits", help="Also measure each block with its Linear inputs fake-quantized at these activation "
                           "widths (4..16, comma-separated; dynamic per token, weights at full precision). "
                           "Default: none.")] = "",
    problems: Annotated[int, typer.Option("--problems", min=1, max=64, help="Sampled planning problems.")] = 4,
    samples: Annotated[int, typer.Option("--samples", min=4, max=1000, help="Fixed action samples per problem.")] = 32,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the problems and samples.")] = 0,
    calib_episodes: Annotated[int, typer.Option("--calib-episodes", min=1, max=256,
                                                help="Calibration episodes for the output error (seed 0).")] = 8,
    metric: Annotated[str, typer.Option("--metric", help="Metric of the printed table and the heat map.")] = "planning",
    out: Annotated[Path | None, typer.Option("--out", "-o", file_okay=False,
                                             help="Also write the heat map (sensitivity-<metric>.png/.pdf) here.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print every unit x width as JSON (the progress bar goes to stderr).")] = False,
    device: DeviceOption = "auto",
    db: DbOption = DEFAULT_DB,
) -> None:
    """Per Linear and per block, at each width with the rest at full precision: weight, output, latent and planning error.

    Read from the registry when a measurement with the same model weights and settings is stored, else
    measured (a progress bar over the units, with an ETA) and stored. Ends with the elapsed time.
    """
    from mbq.allocation import sensitivity_for
    from mbq.device import to_device
    from mbq.execute import resolve_model
    from mbq.quant.sensitivity import METRICS

    if metric not in METRICS:
        raise ConfigError(f"unknown metric {metric!r}; valid: {', '.join(METRICS)}")
    st = _settings(bits, budget, problems, samples, seed, calib_episodes, act_bits)
    pick_device(device)
    if out is not None:  # before anything is measured or stored
        check_writable_dir(out)
    t0 = time.perf_counter()
    with _open(db) as reg:
        net, name, path = resolve_model(reg, model)
        net = to_device(net, device)
        with _unit_bar(as_json) as bar:
            res, cached = sensitivity_for(reg, net, name, path, st, progress=bar)
    wall = time.perf_counter() - t0
    if as_json:
        typer.echo(json.dumps({**res.to_dict(), "cached": cached, "wall_s": wall}, indent=1))
    else:
        units, widths, vals = res.table(metric)
        t = Table(title=f"{metric} per block on {name} ({'from the registry' if cached else 'measured'})")
        t.add_column("block")
        for w in widths:
            t.add_column(f"int{w}" if w <= 8 else f"fp{w}", justify="right")
        for u, row in zip(units, vals):
            t.add_row(u, *(f"{v:.3g}" for v in row))
        console.print(t)
        if st.act_bits:
            units, widths, vals = res.act_table(metric)
            t = Table(title=f"{metric} per block with its activations quantized (weights fp32)")
            t.add_column("block")
            for w in widths:
                t.add_column(f"a{w}", justify="right")
            for u, row in zip(units, vals):
                t.add_row(u, *(f"{v:.3g}" for v in row))
            console.print(t)
        console.print(f"measured in {res.seconds:.1f} s" + (" (then; now read from the registry)" if cached else ""))
    if out is not None:
        from mbq.report.build import save_figure
        from mbq.report.sensitivity import sensitivity_heatmap

        units, widths, vals = res.table(metric)
        paths = save_figure(sensitivity_heatmap(units, widths, vals, metric), out / f"sensitivity-{metric}")
        if not as_json:
            console.print("wrote " + ", ".join(str(p) for p in paths))
    if not as_json:
        console.print(f"sensitivity done in {time.perf_counter() - t0:.1f} s (model loading, measuring or reading, "
                      "storing and figures)")


def allocate_cmd(
    size: Annotated[float | None, typer.Option("--size", help="Size budget in MiB (paper convention).")] = None,
    avg_bits: Annotated[float | None, typer.Option("--avg-bits", help="Bound on the mean width of the quantizable weights.")] = None,
    objective: Annotated[Objective, typer.Option("--objective", help="Summed sensitivity to minimise.")] = Objective.planning,
    widths: Annotated[str, typer.Option("--widths", help="Candidate widths, comma-separated (2..8, 16, 32).")] = "2,3,4,6,8,16",
    units: Annotated[Units, typer.Option("--units", help="One width per block or per Linear.")] = Units.block,
    frontier: Annotated[int | None, typer.Option("--frontier", min=2, max=50,
                                                 help="N allocations along the size axis instead of one budget.")] = None,
    name: Annotated[str | None, typer.Option("--name", help="Variant name (default alloc-<objective>-<bytes>).")] = None,
    act_bits: Annotated[str, typer.Option(
        "--act-bits", help="Also choose an activation width per block among these (4..16, comma-separated) or "
                           "float inputs: a (weight, activation) pair per block under --size and --bitops. "
                           "Default: weights only.")] = "",
    bitops: Annotated[float | None, typer.Option(
        "--bitops", min=1, help="With --act-bits: bound on the BitOps (weight bits x activation bits x MACs of "
                                "one encoded frame and one predictor step; see 'mbq variants show').")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", file_okay=False,
                                             help="Folder of the bit-map files (default <registry stem>-artifacts/allocations).")] = None,
    model: ModelOption = "default",
    budget: Annotated[str, typer.Option("--budget", "-b", help="Budget of the sensitivity measurement (see mbq sensitivity).")] = "bA",
    problems: Annotated[int, typer.Option("--problems", min=1, max=64, help="Sensitivity: sampled planning problems.")] = 4,
    samples: Annotated[int, typer.Option("--samples", min=4, max=1000, help="Sensitivity: action samples per problem.")] = 32,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Sensitivity: seed of the problems and samples.")] = 0,
    calib_episodes: Annotated[int, typer.Option("--calib-episodes", min=1, max=256,
                                                help="Sensitivity: calibration episodes for the output error.")] = 8,
    as_json: Annotated[bool, typer.Option("--json", help="Print the allocations as JSON.")] = False,
    device: DeviceOption = "auto",
    db: DbOption = DEFAULT_DB,
) -> None:
    """Choose a width per block minimising summed sensitivity under a size budget (MILP); writes a named custom variant.

    The sensitivity it minimises is read from the registry when `mbq sensitivity` stored one with the
    same settings (widths = --widths without 32), else measured and stored first.
    """
    from mbq.allocation import register_variant, sensitivity_for, write_allocation
    from mbq.device import to_device
    from mbq.execute import resolve_model
    from mbq.quant.allocate import allocate, check_request, frontier_sizes
    from mbq.quant.size import MIB

    ws = _widths(widths, "--widths")
    if frontier is None and (size is None) == (avg_bits is None):
        raise InputError("give exactly one of --size MIB and --avg-bits B (or --frontier N)")
    if size is not None and not (size > 0 and size < 1e7):
        raise InputError(f"--size must be a positive number of MiB, not {size}")
    if name is not None and not name.replace("-", "").replace("_", "").isalnum():
        raise InputError(f"--name must be letters, digits, '-' and '_', not {name!r}")
    pairs = bool(act_bits.strip())
    if pairs and (size is None or bitops is None or frontier is not None or avg_bits is not None
                  or units != Units.block):
        raise InputError("--act-bits allocates a (weight, activation) pair per block under --size MIB and --bitops N "
                         "together (no --avg-bits, --frontier or --units layer)")
    if bitops is not None and not pairs:
        raise InputError("--bitops bounds a (weight, activation) allocation: give --act-bits too")
    pick_device(device)
    measured = tuple(sorted({w for w in ws if w != 32}))
    st = _settings(",".join(map(str, measured)) or "8", budget, problems, samples, seed, calib_episodes, act_bits)
    folder = out or db.parent / f"{db.stem}-artifacts" / "allocations"
    check_writable_dir(folder)  # before anything is measured or stored
    if pairs:
        _allocate_pairs_cmd(st, ws, size, bitops, objective.value, name, folder, model, as_json, device, db)
        return
    with _open(db) as reg:
        net, mname, mpath = resolve_model(reg, model)
        net = to_device(net, device)
        if frontier is not None:
            budgets = [(b, None) for b in frontier_sizes(net, ws, frontier)]
        elif size is not None:
            budgets = [(int(size * MIB), None)]
        else:
            budgets = [(None, float(avg_bits))]
        for nb, ab in budgets:  # a budget no allocation meets is refused before the sensitivity is measured
            check_request(net, size_bytes=nb, avg_bits=ab, objective=objective.value, widths=ws, kind=units.value)
        with _unit_bar(as_json) as bar:
            sens, _ = sensitivity_for(reg, net, mname, mpath, st, progress=bar)
        results = []
        for nb, ab in budgets:
            t0 = time.perf_counter()
            alloc = allocate(net, sens, size_bytes=nb, avg_bits=ab, objective=objective.value, widths=ws, kind=units.value)
            solve_s = time.perf_counter() - t0
            vname = name if (name and frontier is None) else (
                f"{name or 'alloc'}-{objective.value}-{alloc.paper_bytes}" if nb is not None or frontier else
                f"{name or 'alloc'}-{objective.value}-avg{ab:g}")
            rv, path = write_allocation(folder, net, alloc, vname)
            register_variant(reg, net, mname, mpath, rv)
            results.append({"name": vname, "file": str(path), "content_hash": rv.content_hash, "solve_s": solve_s,
                            **alloc.to_dict()})
    if as_json:
        typer.echo(json.dumps({"objective": objective.value, "widths": list(ws), "allocations": results}, indent=1))
        return
    t = Table(title=f"allocations ({objective.value}, per {units.value}) on {mname}")
    for c in ("variant", "budget bytes", "size bytes", "MiB", "mean bits", "objective", "solve s", "file"):
        t.add_column(c)
    for r in results:
        t.add_row(r["name"], str(r["budget_bytes"] if r["budget_bytes"] is not None else f"avg {r['avg_bits']}"),
                  str(r["paper_bytes"]), f"{r['paper_mib']:.4f}", f"{r['mean_bits']:.2f}", f"{r['objective']:.4g}",
                  f"{r['solve_s']:.2f}", r["file"])
    console.print(t)
    if len(results) == 1:
        ub = results[0]["unit_bits"]
        console.print(", ".join(f"{u}: {b}" for u, b in ub.items()))


def _allocate_pairs_cmd(st, ws, size: float, bitops: float, objective: str, name: str | None, folder: Path,
                        model: str, as_json: bool, device: str, db: Path) -> None:
    """`mbq allocate --act-bits ... --bitops N`: one (weight, activation) pair per block (mbq.quant.allocate_pairs)."""
    from mbq.allocation import register_variant, sensitivity_for
    from mbq.device import to_device
    from mbq.execute import resolve_model
    from mbq.quant.allocate_pairs import allocate_pairs
    from mbq.quant.bitops import linear_macs
    from mbq.quant.size import MIB
    from mbq.quant.variants import parse_bitmap_text, resolve_bitmap

    with _open(db) as reg:
        net, mname, mpath = resolve_model(reg, model)
        net = to_device(net, device)
        with _unit_bar(as_json) as bar:
            sens, _ = sensitivity_for(reg, net, mname, mpath, st, progress=bar)
        t0 = time.perf_counter()
        alloc = allocate_pairs(net, sens, linear_macs(net), size_bytes=int(size * MIB), bitops=int(bitops),
                               widths=ws, act_widths=tuple(st.act_bits) + (None,), objective=objective)
        solve_s = time.perf_counter() - t0
        vname = name or f"alloc-{objective}-{alloc.paper_bytes}-ops{alloc.bitops:.3g}".replace("+", "")
        text = alloc.bitmap_text(net, vname)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{vname}.toml"
        path.write_text(text, encoding="utf-8")
        rv = resolve_bitmap(parse_bitmap_text(text, "toml", vname), net, source=str(path))
        register_variant(reg, net, mname, mpath, rv)
    doc = {"name": vname, "file": str(path), "content_hash": rv.content_hash, "solve_s": solve_s,
           "objective": alloc.objective, "paper_bytes": alloc.paper_bytes, "bitops": alloc.bitops,
           "budget_bytes": int(size * MIB), "budget_bitops": int(bitops),
           "unit_pairs": {u: {"weight_bits": w, "act_bits": a} for u, (w, a) in alloc.unit_pairs.items()}}
    if as_json:
        typer.echo(json.dumps({"objective": objective, "widths": list(ws), "act_widths": list(st.act_bits),
                               "allocations": [doc]}, indent=1))
        return
    console.print(f"{vname}: {alloc.paper_bytes} bytes ({alloc.paper_bytes / MIB:.4f} MiB), {alloc.bitops:.4g} BitOps, "
                  f"objective {alloc.objective:.4g}, solved in {solve_s:.2f} s; wrote {path}")
    console.print(", ".join(f"{u}: w{w}" + (f"a{a}" if a is not None else "") for u, (w, a) in alloc.unit_pairs.items()))


def register(app: typer.Typer) -> None:
    """Add `mbq sensitivity` and `mbq allocate` to the root app."""
    app.command("sensitivity")(sensitivity)
    app.command("allocate")(allocate_cmd)
