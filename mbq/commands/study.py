"""`mbq study list|show|run`: a whole study from one TOML file, locally or on a Dask cluster."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, DeviceOption, MaxMemoryOption, console
from mbq.study.spec import list_shipped_studies  # light (tomllib, no torch): --help stays fast

study_app = typer.Typer(
    name="study",
    help="Declarative studies: goals -> quantize -> plan -> stats -> frontier -> report from one TOML file.",
    no_args_is_help=True,
)

StudyArg = Annotated[
    str, typer.Argument(help=f"A shipped study ({', '.join(list_shipped_studies())}) or a path to a study .toml file.")
]
OutOpt = Annotated[
    Optional[Path],
    typer.Option("--out", "-o", file_okay=False, help="Output folder for stats, frontier and report (default ./study-NAME)."),
]


class ExecutorKind(str, Enum):
    local = "local"
    dask = "dask"


def _out(out: Path | None, name: str) -> Path:
    return out if out is not None else Path(f"study-{name}")


@study_app.command("list")
def study_list() -> None:
    """The shipped studies with their declared cells and episodes."""
    from mbq.study import list_shipped_studies, load_study

    t = Table(title="shipped studies (run one with `mbq study run NAME`)")
    for c in ("name", "cells", "episodes", "budgets", "description"):
        t.add_column(c, justify="right" if c in ("cells", "episodes") else "left")
    for name in list_shipped_studies():
        spec = load_study(name)
        cells = spec.cells()
        t.add_row(name, str(len(cells)), str(sum(c.episodes for c in cells)), ", ".join(spec.budget_names), spec.description)
    console.print(t)
    console.print("cells and episodes as declared; `mbq study show NAME` resolves them against the model "
                  "(equal configurations collapse into one cell)")


StudyModelOpt = Annotated[
    Optional[str],
    typer.Option("--model", "-m", help="Plan with this model instead of the study file's: a name in the registry, "
                                       "a checkpoint folder, 'default' or 'pusht'. Budgets, variants and goals stay "
                                       "the study's; its budgets must fit the model (checked before any write)."),
]


def _resolve(study: str, db: Path, *, write: bool, model: str | None = None):
    from dataclasses import replace

    from mbq.db import open_registry
    from mbq.study import load_study
    from mbq.study.runner import resolve_study

    spec = load_study(study)
    if model is not None:  # a path on the command line is relative to the current folder, not the study file
        spec = replace(spec, model=str(Path(model).resolve()) if Path(model).exists() else model)
    if write:
        reg = open_registry(db)
    else:
        reg = open_registry(db, readonly=True) if Path(db).exists() else None
    try:
        rs = resolve_study(spec, reg)
    except BaseException:
        if reg is not None:
            reg.close()
        raise
    return spec, rs, reg


@study_app.command("show")
def study_show(study: StudyArg, out: OutOpt = None, model: StudyModelOpt = None, db: DbOption = DEFAULT_DB) -> None:
    """Print the study's plan: budgets, cells (equal configurations collapsed), episodes, which are stored, and a time estimate.

    The estimate covers the episodes not yet stored, from this registry's measured seconds per episode
    (same budget, model and variant where stored; the fallbacks are in mbq/estimate.py), in one
    process and spread over the default workers.
    """
    from mbq.study.runner import study_status

    spec, rs, reg = _resolve(study, db, write=False, model=model)
    declared = rs  # the design table is of the study file's own cells
    states = None
    try:
        if spec.sequential and reg is not None:  # the cells ask for what the comparisons' next looks need
            from mbq.study.runner import _own_episode_records
            from mbq.study.sequential import sequential_plans, sequential_state, sequential_targets, with_targets

            states = sequential_state(_own_episode_records(reg, rs), sequential_plans(rs))
            rs = with_targets(rs, sequential_targets(rs, states))
        status = study_status(reg, rs, _out(out, spec.name))
        summaries = reg.run_summaries() if reg is not None else []
    finally:
        if reg is not None:
            reg.close()
    console.print(f"[bold]study {spec.name}[/bold]: {spec.description}  [dim]({spec.source})[/]")
    console.print(f"model {rs.model_ref} (weights {rs.weight_hash[:12]}), goal set {spec.goal_set!r}, registry {db}")
    for name, b in rs.budgets.items():
        s = b.settings()
        console.print(f"budget {name}: goal_H {s['goal_H']}, opt_steps {s['opt_steps']}, max_iter {s['max_iter']}, "
                      f"samples {s['samples']}, topk {s['topk']}, success_at {s['success_at']}, oracle_stop {s['oracle_stop']}")
    t = Table(title=f"{len(rs.cells)} cells", caption="episodes: stored / asked for"
              + (" (sequential: what the comparisons' current looks need)" if spec.sequential else ""))
    for c in ("stage", "variant", "budget", "seed", "episodes", "status"):
        t.add_column(c, justify="right" if c in ("seed", "episodes") else "left", overflow="fold")
    for c in rs.cells:
        n = min(status.stored.get(c.key, 0), c.episodes)
        state = "done" if n >= c.episodes else ("partial" if n else "to plan")
        also = f" (= {', '.join(c.names[1:])})" if len(c.names) > 1 else ""
        t.add_row(", ".join(c.stages), c.variant + also, c.budget, str(c.seed), f"{n}/{c.episodes}", state,
                  style="dim" if state == "done" else None)
    console.print(t)
    collapsed = rs.n_declared - len(rs.cells)
    line = f"{rs.n_declared} declared cells -> {len(rs.cells)} distinct"
    if collapsed:
        line += (f" ({collapsed} declared cells are the same configuration as another and run once: "
                 + ", ".join(f"{a} = {b}" for a, b in rs.collapsed) + ")")
    console.print(line)
    console.print(f"episodes: {status.episodes_done(rs)} of {rs.n_episodes} stored; cells done: "
                  f"{status.cells_done(rs)} of {len(rs.cells)}")
    for line in _estimate_lines(rs, status, summaries):
        console.print(line)
    if spec.comparisons:
        console.print(_design_table(declared, summaries))
    if states is not None:
        from types import SimpleNamespace

        console.print(_sequential_table(SimpleNamespace(states=states)))
    if status.complete(rs):
        console.print(f"complete: the report in {_out(out, spec.name)} is up to date")
    elif status.cells_done(rs) == len(rs.cells):
        console.print(f"all episodes stored; `mbq study run {study}` writes the missing artifacts and the report")
    else:
        console.print(f"run it with `mbq study run {study}` (cells are planned in parallel, one worker process "
                      "per CPU core; --workers N to choose)")


def _estimate_lines(rs, status, summaries) -> list[str]:
    """The planning time of the episodes not yet stored, per cell from mbq.estimate (one process), and
    spread over the default local workers."""
    from mbq.estimate import NO_ESTIMATE, duration, estimate_cell
    from mbq.study.executors import default_workers

    todo = [(c, c.episodes - min(status.stored.get(c.key, 0), c.episodes)) for c in rs.cells]
    todo = [(c, n) for c, n in todo if n > 0]
    if not todo:
        return []
    total, unknown, rough, bases = 0.0, 0, 0, {}
    for c, n in todo:
        est = estimate_cell(summaries, rs.budgets[c.budget], model_hash=rs.weight_hash, variant_hash=c.variant_hash,
                            budgets=rs.budgets)
        if est is None:
            unknown += n
            continue
        total += n * est.seconds_per_episode
        rough += n if est.rough else 0
        bases[est.basis] = bases.get(est.basis, 0) + n
    n_todo = sum(n for _, n in todo)
    if unknown == n_todo:
        n_stored = sum(getattr(s, "n_done", 0) for s in summaries)
        if n_stored:  # episodes exist, but none at a budget or world these cells can be scaled from
            return [f"no time estimate: none of this registry's {n_stored:,} planned episodes is at a budget these "
                    "cells' time can be scaled from (`mbq bench` measures this machine's planning speed)"]
        return [NO_ESTIMATE]
    w = default_workers()
    line = (f"estimate: {n_todo - unknown:,} of the {n_todo:,} episodes to plan take about {duration(total)} in one "
            f"process" + (f", about {duration(total / w)} over the default {w} workers" if w > 1 else "")
            + " (planning only, from this registry's measured seconds per episode: "
            + "; ".join(f"{n:,} episodes {b}" for b, n in bases.items()) + ")")
    out = [line]
    if rough:
        out.append(f"rough: {rough:,} of them are scaled from another budget (nothing measured at theirs yet)")
    if unknown:
        out.append(f"{unknown:,} episodes have no estimate (their budget's settings are unknown here and nothing "
                   "was measured at it)")
    return out


def _design_table(rs, summaries) -> Table:
    """Per declared comparison and budget: its design, the pairs it needs and what they cost in time."""
    from mbq.estimate import duration, estimate_cell
    from mbq.study.design import plan_comparisons

    plans = plan_comparisons(rs.spec, rs.cells, {n: v.content_hash for n, v in rs.variants.items()})
    t = Table(title="declared comparisons (pre-registered; every other comparison the report shows is exploratory)",
              caption="pairs needed: one fixed exact sign test reaching the wanted power at delta and the "
                      "discordance prior (mbq.stats.power); time: planning both variants' episodes of those "
                      "pairs in one process (mbq.estimate); looks: pairs at each look of --sequential")
    for c in ("comparison", "delta", "alpha", "power wanted", "discordance", "pairs needed", "time",
              "planned", "power planned", "cap", "looks"):
        t.add_column(c, justify="left" if c in ("comparison", "looks") else "right", overflow="fold")
    for p in plans:
        c = p.comparison
        secs = None
        if p.pairs_needed:
            ests = [estimate_cell(summaries, rs.budgets[p.budget], model_hash=rs.weight_hash,
                                  variant_hash=rs.variants[v].content_hash, budgets=rs.budgets) for v in (c.a, c.b)]
            if all(e is not None for e in ests):
                secs = p.pairs_needed * sum(e.seconds_per_episode for e in ests)
        pw = "-" if p.power_planned is None else f"{p.power_planned:.0%}" + (" (under 80 %)" if p.power_planned < 0.8 else "")
        t.add_row(p.label, _g(c.delta), f"{c.alpha:g}", f"{c.power:.0%}", _g(c.discordance),
                  "-" if p.pairs_needed is None else str(p.pairs_needed) + (f" ({p.note})" if p.note else ""),
                  "-" if secs is None else duration(secs), str(p.pairs_planned), pw,
                  "-" if p.cap is None else str(p.cap), ", ".join(map(str, p.looks)) or "-")
    return t


def _g(x) -> str:
    return "-" if x is None else f"{x:g}"


class _RichStudyProgress:
    """One line per step; while planning, bars of cells done / total and episodes done / total with an ETA."""

    COLUMNS = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("ETA"), TimeRemainingColumn())

    def __init__(self, n_steps: int = 6):
        self.p: Progress | None = None
        self.cells = self.eps = None
        self.n_steps, self.i = n_steps, 0

    def step(self, name: str, detail: str = "") -> None:
        self.close()
        self.i += 1
        console.print(f"[bold][{self.i}/{self.n_steps}] {name}[/bold]  {detail}")

    def plan_start(self, cells_total: int, cells_done: int, episodes_total: int, episodes_done: int) -> None:
        from mbq.commands.common import make_progress  # a plain line every ~30 s where output is not a terminal

        self.p = make_progress(*self.COLUMNS, console=console, transient=False)
        self.p.start()
        self.cells = self.p.add_task("cells", total=cells_total, completed=cells_done)
        self.eps = self.p.add_task("episodes", total=episodes_total, completed=episodes_done)

    def unit_done(self, unit: Any, result: Any, n_success: int) -> None:
        if self.p is None:
            return
        self.p.update(self.cells, advance=1, description=f"cells (last: {unit.label}, {n_success}/{len(result.episodes)} succeeded)")
        self.p.update(self.eps, advance=len(result.episodes))

    def note(self, text: str) -> None:
        console.print(f"[dim]{text}[/]")

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()
            self.p = None


def _resources(items: list[str]) -> dict[str, float]:
    """--dask-resource NAME=N ... -> {NAME: N}; one clear line for anything else."""
    from mbq.errors import InputError

    out: dict[str, float] = {}
    for item in items:
        name, eq, n = item.partition("=")
        try:
            value = float(n)
        except ValueError:
            value = -1.0
        if not eq or not name.strip() or value <= 0:
            raise InputError(f"--dask-resource {item!r} is not NAME=N with N > 0; e.g. --dask-resource GPU=1")
        out[name.strip()] = value
    return out


@study_app.command("run")
def study_run(
    study: StudyArg,
    workers: Annotated[
        Optional[int],
        typer.Option("--workers", "-w", min=1, max=512, show_default=False,
                     help="Local worker processes, one torch thread each (1 = plan in this process). [default: one per CPU core]"),
    ] = None,
    executor: Annotated[ExecutorKind, typer.Option("--executor", help="local: this machine; dask: a dask.distributed cluster.")] = ExecutorKind.local,
    scheduler: Annotated[
        Optional[str],
        typer.Option("--scheduler", envvar="MBQ_DASK_SCHEDULER", help="Dask scheduler address (tcp://HOST:8786), with --executor dask."),
    ] = None,
    out: OutOpt = None,
    resamples: Annotated[Optional[int], typer.Option("--resamples", min=100, help="Bootstrap resamples of the report (default 4000).")] = None,
    sequential: Annotated[
        bool,
        typer.Option("--sequential", help="Plan the declared comparisons in looks and stop each one when its "
                                          "group-sequential design decides (see docs/sequential.md); the default "
                                          "of a study file with sequential = true."),
    ] = False,
    device: DeviceOption = "auto",
    max_memory: MaxMemoryOption = None,
    dask_resource: Annotated[
        Optional[list[str]],
        typer.Option("--dask-resource", help="With --executor dask: a worker resource each cell holds while it plans, "
                                            "NAME=N (repeatable), e.g. GPU=1 for workers started with --resources GPU=1."),
    ] = None,
    model: StudyModelOpt = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Run the study: goals -> quantize -> plan -> stats -> frontier -> report, skipping what is stored.

    The registry is written by this process only; workers (local processes or Dask workers) compute
    the episodes and send them back. Each cell is committed as it returns: a killed study resumes with
    the missing cells. A second run after completion does nothing and says so.
    """
    from mbq.errors import ConfigError
    from mbq.study.executors import DaskExecutor, make_executor
    from mbq.study.runner import run_study

    if executor is ExecutorKind.local and scheduler:
        raise ConfigError("--scheduler is for --executor dask")
    if executor is ExecutorKind.dask and workers is not None:
        raise ConfigError("--workers is for --executor local; a Dask cluster brings its own workers")
    import time

    t0 = time.perf_counter()
    from mbq.commands.common import pick_device
    from mbq.device import parse_memory

    pick_device(device)
    limit = parse_memory(max_memory)
    if dask_resource and executor is not ExecutorKind.dask:
        raise ConfigError("--dask-resource is for --executor dask")
    ex = make_executor(executor.value, workers=workers, scheduler=scheduler, device=device,
                       resources=_resources(dask_resource or []))
    spec, rs, reg = _resolve(study, db, write=True, model=model)
    sequential = sequential or spec.sequential
    out_dir = _out(out, spec.name)
    from mbq.commands.common import check_writable_dir

    try:
        check_writable_dir(out_dir)
    except BaseException:
        reg.close()
        raise
    try:
        if isinstance(ex, DaskExecutor):
            ex.connect()
        if sequential:
            from mbq.study.sequential import run_sequential

            seq = run_sequential(reg, rs, out_dir, executor=ex, new_progress=_RichStudyProgress, n_resamples=resamples,
                                 say=lambda text: console.print(f"[bold]{text}[/bold]"),
                                 device=device, max_memory=limit)
            res = seq.outcome
        else:
            from mbq.study.sequential import register_study_file, write_fixed_design

            info = register_study_file(reg, rs)  # the study file's hash, before its first episode
            progress = _RichStudyProgress()
            try:
                res = run_study(reg, rs, out_dir, executor=ex, progress=progress, n_resamples=resamples,
                                device=device, max_memory=limit)
            finally:
                progress.close()
            write_fixed_design(reg, rs, info, out_dir)
    finally:
        reg.close()
        if isinstance(ex, DaskExecutor):
            ex.close()
    if sequential:
        console.print(_sequential_table(seq))
        console.print(f"design: {', '.join(str(p) for p in seq.files)}")
    if res.nothing_to_do:
        where = ", ".join(str(p) for p in res.report_main) or str(out_dir)
        console.print(f"nothing to do: all {len(rs.cells)} cells ({rs.n_episodes} episodes) of study {spec.name} are "
                      f"stored and the report is up to date")
        console.print(f"[bold]report:[/bold] {where}")
        return
    for n in res.notes:
        console.print(f"[dim]{n}[/]")
    for n in res.skipped_busy:
        console.print(f"[yellow]left to another process: {n}[/]")
    if res.goals_added:
        console.print(f"made {res.goals_added} goals")
    if res.artifacts_written:
        console.print(f"wrote {len(res.artifacts_written)} packed artifacts under {reg.artifacts_dir / 'variants'}")
    console.print(f"planned {res.episodes_planned} episodes in {res.cells_planned} cells "
                  f"({res.step_s.get('plan', 0):.0f} s)")
    if res.points:
        console.print(_frontier_table(res.points))
    for key, note in res.skipped_pieces:
        console.print(f"[yellow]report skipped {key}:[/yellow] {note}")
    console.print(f"stats: {res.stats_file}   frontier: {res.frontier_file}")
    total, planning = time.perf_counter() - t0, res.step_s.get("plan", 0.0)
    console.print(f"study {spec.name} done in {total:.0f} s: planning {planning:.0f} s, outside planning "
                  f"{max(0.0, total - planning):.0f} s (start-up, goals, quantize, stats, frontier, report)")
    for p in res.report_main:
        console.print(f"[bold]report:[/bold] {p}")


def _sequential_table(seq) -> Table:
    """Per declared comparison: decision, stopping look, pairs used and saved, the repeated CI of delta."""
    t = Table(title="sequential comparisons (group-sequential sign test, O'Brien-Fleming-type spending)",
              caption="RCI: repeated confidence interval at the stopping look, valid under the design; saved: "
                      "pairs of the cap not planned")
    for c in ("comparison", "decision", "look", "pairs used", "saved", "A only", "B only", "RCI delta"):
        t.add_column(c, justify="left" if c in ("comparison", "decision") else "right")
    for st in seq.states:
        r, last = st.result, st.result.last
        look = f"{r.stop_look}/{len(st.plan.looks)}" if r.stopped else f"{len(r.rows)}/{len(st.plan.looks)} (going)"
        t.add_row(st.label, r.decision, look, str(r.pairs_used), str(r.pairs_saved),
                  "-" if last is None else str(last.a_only), "-" if last is None else str(last.b_only),
                  "-" if last is None else f"[{last.delta_low:+.2f}, {last.delta_high:+.2f}]")
    return t


def _frontier_table(points) -> Table:
    t = Table(title="success per variant and budget (run-level mean over seeds; * = Pareto-optimal)")
    for c in ("budget", "variant", "size MiB", "success", "seeds", ""):
        t.add_column(c, justify="left" if c in ("budget", "variant") else "right")
    for p in sorted(points, key=lambda p: (p.budget, -(p.size_mib or 0), p.variant)):
        t.add_row(p.budget, p.variant, "-" if p.size_mib is None else f"{p.size_mib:.3f}", f"{p.success:.2f}",
                  str(p.n_seeds), "*" if p.pareto else "")
    return t


def register(app: typer.Typer) -> None:
    """Add the `mbq study` sub-app."""
    app.add_typer(study_app)


__all__ = ["register", "study_app"]
