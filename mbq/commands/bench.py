"""`mbq bench`: measure the planner, the predictor's FLOP rate and what the bits buy at run time."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from mbq.commands.common import err_console
from mbq.commands.common import console as _console

# The tables are wider than 80 columns; a pipe or a file (where rich assumes 80) gets them whole.
console = _console if _console.is_terminal else Console(width=160)


def _mib(b: int | None) -> str:
    return "-" if b is None else f"{b / 2**20:,.1f}"


def _ratio(x: float | None, fmt: str = "{:.2f}x") -> str:
    return "-" if x is None else fmt.format(x)


def _machine_lines(m) -> list[str]:
    dev = "" if m.device == "cpu" else f", device {m.device}"
    vec = ", ".join(m.vector) if m.vector else "no vector extensions reported"
    load = "" if m.load is None else f"; load average {m.load[0]:.2f} / {m.load[1]:.2f} / {m.load[2]:.2f} (1 / 5 / 15 min)"
    dnn = f", oneDNN {m.onednn}" if m.onednn else ""
    return [f"machine: {m.cpu} ({m.cores} cores; {vec}; torch dispatch {m.capability}){dev}{load}",
            f"torch {m.torch}{dnn}, {m.threads} threads, Python {m.python}"]


def _render_episode(e) -> None:
    t = Table(title=f"{e.model}: seconds per {e.budget} episode on this CPU ({e.cem_steps} CEM steps at max_iter, "
                    f"{e.episode_flops / 1e12:,.1f} TFLOP of rollouts; projected from one timed model step)",
              title_justify="left")
    for col in ("path", "kernel path", "s/episode", "vs the original's 45 s", "model step"):
        t.add_column(col, justify="left" if col in ("path", "kernel path") else "right")
    for p in e.paths:
        if p.s_per_episode is None:
            t.add_row(p.path, p.kernel_path, "-", p.verdict, "-")
        else:
            t.add_row(p.path, p.kernel_path, f"{p.s_per_episode:,.1f}", f"{p.s_per_episode / e.original_s:,.1f}x",
                      f"{p.step_s:.3f} s ({p.rows} sequences)")
    console.print(t)
    console.print(f"  encoder: {e.encode_s:.3f} s per episode (included); the rtn variants (uniform_int8, "
                  "uniform_int4, ...) compute the fp32 function, so they take fp32's time")


def _render_targets(rep) -> None:
    t = Table(title="Targets (issue 22), measured in this run on the machine above", title_justify="left")
    for col in ("target", "measured", "goal", "verdict"):
        t.add_column(col)
    for x in rep.targets():
        verdict = {True: "met", False: "MISSED", None: "-"}[x.met]
        if rep.quick and x.met is None:
            verdict = "n/a (--quick)"
        t.add_row(x.name, x.measured, x.goal, verdict + (f": {x.why}" if x.why and x.met is not True else ""))
    console.print(t)


def _render_planners(rows) -> None:
    from mbq.bench.suite import planner_dicts

    t = Table(title="Planners at their shipped budgets (same episodes)", title_justify="left")
    for col in ("planner", "budget", "s/episode", "CPU s/episode", "success", "time vs first"):
        t.add_column(col, justify="left" if col in ("planner", "budget") else "right")
    for d in planner_dicts(rows):
        t.add_row(d["planner"], d["budget"], f"{d['s_per_episode']:.2f}", f"{d['batched_cpu_s'] / d['episodes']:.2f}",
                  f"{d['success_rate']:.2f}", f"{d['time_vs_first']:.2f}x")
    console.print(t)


def _render_cpu(rep) -> None:
    for line in _machine_lines(rep.machine):
        console.print(line)
    console.print(f"model: {rep.model}; {rep.episodes} episodes per run")
    for n in rep.notes:
        console.print(f"[yellow]note:[/yellow] {n}")

    t = Table(title="Planner", title_justify="left")
    for col in ("budget", "episodes/min", "s/episode", "CPU s/episode", "success", "per-episode loop", "batched / loop"):
        t.add_column(col, justify="right" if col != "budget" else "left")
    for r in rep.throughput:
        loop = "-" if r.loop_s is None else f"{r.loop_s:.1f} s" + ("" if r.identical else " (outcomes differ!)")
        if r.signals_rel_diff:
            loop += f", signals within {r.signals_rel_diff:.0e}"
        t.add_row(r.budget, f"{r.episodes_per_min:.1f}", f"{r.s_per_episode:.2f}", f"{r.batched_cpu_s / r.episodes:.2f}",
                  f"{r.success_rate:.2f}", loop, _ratio(r.speedup))
    console.print(t)

    if rep.planners:
        _render_planners(rep.planners)

    ro = rep.rollout
    console.print(
        f"predictor rollouts ({ro.sequences} sequences x {ro.horizon} steps, one CEM step): "
        f"{ro.flops / 1e9:.1f} GFLOP (analytic) in {ro.seconds:.3f} s (CPU {ro.cpu_seconds:.3f} s) = "
        f"{ro.rate / 1e9:.1f} GFLOP/s; fp32 matmul peak {rep.matmul_peak / 1e9:.1f} GFLOP/s; "
        f"fraction {rep.rollout_fraction:.1%}; per CPU second {ro.cpu_rate / 1e9:.1f} vs "
        f"{rep.matmul_peak_cpu / 1e9:.1f} GFLOP = {rep.rollout_cpu_fraction:.1%}"
    )
    one = rep.rollout_one
    if one is not None:
        console.print(
            f"  in one episode's layout ({one.sequences} sequences, as the per-episode loop runs them): "
            f"{one.rate / 1e9:.1f} GFLOP/s = {one.rate / rep.matmul_peak:.1%} of the peak; batching "
            f"{ro.sequences // max(one.sequences, 1)} episodes raises the rollout rate {rep.rollout_batching_gain:.2f}x"
        )
    b = rep.breakdown
    if b is not None:
        shares = ", ".join(f"{k} {b.share(k):.0%}" for k in b.seconds)
        console.print(
            f"  where one thread's rollout time goes (torch.profiler): {shares}; the GEMMs alone "
            f"{b.gemm_rate / 1e9:.1f} GFLOP/s = {b.gemm_rate / rep.matmul_peak_cpu:.0%} of the peak per CPU second; "
            f"with every other op free: {b.all_free_rate / rep.matmul_peak_cpu:.0%} ({b.max_speedup:.2f}x faster)"
        )
    c = rep.rollout_compiled
    if c is not None:
        console.print(
            f"  with the predictor compiled (MBQ_COMPILE={c.mode}, opt-in; {c.path}): {c.rate.rate / 1e9:.1f} GFLOP/s = "
            f"{c.rate.rate / rep.matmul_peak:.1%} of the peak, {c.rate.cpu_rate / rep.matmul_peak_cpu:.1%} per CPU second, "
            f"{rep.rollout.seconds / c.rate.seconds:.2f}x eager's speed; the first call (compiling) took {c.compile_s:.0f} s"
        )

    if rep.variants:
        v = Table(title="Variants (each in a fresh process)", title_justify="left")
        for col in ("variant", "method", "hash", "disk MiB", "load s", "load / fp32", "s/episode", "CPU s/episode",
                    "peak RSS MiB", "success"):
            v.add_column(col, justify="left" if col in ("variant", "method", "hash") else "right")
        for r in rep.variants:
            v.add_row(r.variant, r.method, r.content_hash[:12], _mib(r.disk_bytes), f"{r.load_s:.4f}",
                      _ratio(rep.load_ratio(r.variant)), f"{r.plan_s_per_episode:.2f}",
                      f"{r.plan_cpu_s_per_episode:.2f}", _mib(r.peak_rss_bytes), f"{r.success_rate:.2f}")
        console.print(v)
    if rep.w8a8_rollout_ratio is not None:
        console.print(f"w8a8 vs fp32 (> 1: w8a8 faster): rollouts {rep.w8a8_rollout_ratio:.2f}x, "
                      f"planning {_ratio(rep.w8a8_plan_ratio())}")
    if rep.plan_peak_rss_bytes is not None:
        console.print(f"mbq plan at {rep.throughput[0].budget} (fp32, {rep.episodes} episodes): "
                      f"peak RSS {_mib(rep.plan_peak_rss_bytes)} MiB")
    p = rep.projection
    if p is not None:
        per = ", ".join(f"{b} {s:.2f} s" for b, s in p.s_per_episode.items())
        console.print(f"study {p.study!r} projected: {p.runs} distinct runs ({p.declared_runs} declared), "
                      f"{p.episodes} episodes, {p.seconds / 60:.1f} min at {per} per episode")
        if p.idle_seconds is not None:
            console.print(f"  from CPU time: {p.cpu_seconds / 60:.1f} CPU min = {p.idle_seconds / 60:.1f} min "
                          f"on {p.cores} cores of our own (if the threads scale)")
    if rep.episode is not None:
        _render_episode(rep.episode)
    _render_targets(rep)


def _render_gpu(rep) -> None:
    for line in _machine_lines(rep.machine):
        console.print(line)
    console.print(f"model: {rep.model}; budget {rep.budget}; {rep.episodes} episodes")
    for n in rep.notes:
        console.print(f"[yellow]note:[/yellow] {n}")
    t = Table(title="GPU planning", title_justify="left")
    for col in ("compute", "s/episode", "episodes/min", "success"):
        t.add_column(col, justify="left" if col == "compute" else "right")
    rows = [("fp32", rep.fp32), ("fp16", rep.fp16)]
    if rep.fp16_compiled is not None:
        rows.append((f"fp16, {rep.compiled_path}", rep.fp16_compiled))
    for label, r in rows:
        t.add_row(label, f"{r.s_per_episode:.2f}", f"{r.episodes_per_min:.1f}", f"{r.success_rate:.2f}")
    console.print(t)
    console.print(f"fp32 matmul peak {rep.matmul_peak / 1e12:.2f} TFLOP/s (the original: 45 s/episode on an M4)")


def bench(
    model: Annotated[str, typer.Option("--model", "-m", envvar="MBQ_MODEL", help="'default', a checkpoint path, or a preset name (tiny, wall-small: random weights); dinowm: only seconds per bA episode of the DINO-WM shape per kernel path.")] = "default",
    device: Annotated[str, typer.Option("--device", envvar="MBQ_DEVICE", help="Where to plan: auto (CUDA if present, else the CPU), cpu, cuda or cuda:N (on CUDA: fp32 and fp16 at bA; env MBQ_DEVICE).")] = "auto",
    quick: Annotated[bool, typer.Option("--quick", help="Tiny budgets, 2 episodes, 3 variants: checks the code runs.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result record as JSON instead of tables.")] = False,
    episodes: Annotated[int | None, typer.Option("--episodes", "-n", min=1, max=1000, help="Episodes per run (default 10; 2 with --quick).")] = None,
    threads: Annotated[int, typer.Option("--threads", min=0, max=1024, help="torch threads (0: leave torch's default).")] = 0,
    planners: Annotated[bool, typer.Option("--planners", help="Only each planner's seconds per episode and success at its shipped budget (CEM bA, gd_bA, mppi_bA), on the same episodes.")] = False,
) -> None:
    """Measure planner throughput, batching, the rollout FLOP rate (eager and, outside --quick, compiled) with where one thread's rollout time goes (GEMMs, attention, LayerNorm, other ops, between ops), and per variant load time, planning
    time, peak memory and disk size; then seconds per bA episode of the DINO-WM shape per kernel path,
    and the three performance targets with the machine's description (docs/measurements.md's "Measured
    figures" table lists them). --model dinowm measures only the DINO-WM episode."""
    import torch

    from mbq.bench import check_device, run_bench, run_gpu_bench
    from mbq.bench.suite import run_episode_bench

    from mbq.device import resolve_device
    from mbq.errors import InputError

    dev = resolve_device(device)
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"mbq bench measures the CPU or a CUDA device, not {dev.type}; give --device cpu or cuda")
    on_cuda = dev.type == "cuda"
    if on_cuda:
        torch.cuda.set_device(dev)
    check_device(dev.type)
    if threads:
        torch.set_num_threads(threads)
    status = err_console.status("benchmarking")

    def say(msg: str) -> None:
        status.update(msg)

    with status:
        if on_cuda:
            rep = run_gpu_bench(model, quick=quick, episodes=episodes, progress=say)
        elif model == "dinowm":
            rep = run_episode_bench(model, quick=quick, progress=say)
        elif planners:
            from mbq.bench.suite import run_planner_bench

            rep = run_planner_bench(model, quick=quick, episodes=episodes, progress=say)
        else:
            rep = run_bench(model, quick=quick, episodes=episodes, progress=say)
    if as_json:
        typer.echo(json.dumps(rep.to_dict(), indent=1, sort_keys=True))
    elif on_cuda:
        _render_gpu(rep)
    elif model == "dinowm":
        for line in _machine_lines(rep.machine):
            console.print(line)
        _render_episode(rep.episode)
    elif planners:
        for line in _machine_lines(rep.machine):
            console.print(line)
        console.print(f"model: {rep.model}; {rep.episodes} episodes per run")
        for n in rep.notes:
            console.print(f"[yellow]note:[/yellow] {n}")
        _render_planners(rep.planners)
    else:
        _render_cpu(rep)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.command("bench")(bench)
