"""Wall time of whole studies on this machine: the demo measured, the paper study projected (or measured).

    .venv/bin/python benchmarks/bench_study.py                 # demo measured, paper projected
    .venv/bin/python benchmarks/bench_study.py --measure paper # also run the paper study (hours on 2 cores)
    .venv/bin/python benchmarks/bench_study.py --workers 2     # the same with 2 local worker processes

A measured study runs exactly what a user runs, `mbq study run NAME` in a fresh folder with a fresh
registry, and the time printed is that command's wall time (start-up, goals, quantization, planning,
statistics and report). The projection plans a few sampled cells of each budget of the study (serially,
in this process with one torch thread, as one worker process plans, from a fresh registry), takes the mean
seconds per episode per budget, multiplies by the study's distinct episodes per budget, divides by the
number of worker processes, then adds the demo's measured non-planning time. Figures
only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MBQ = [sys.executable, "-m", "mbq"]


def measure(study: str, workers: int) -> tuple[float, float | None, str]:
    """Run `mbq study run STUDY` in a fresh folder; returns (wall s, planning s as printed, its last lines)."""
    with tempfile.TemporaryDirectory(prefix=f"mbq-bench-{study}-") as d:
        env = {**os.environ, "MBQ_DB": str(Path(d) / "mbq.db"), "COLUMNS": "120"}
        cmd = [*MBQ, "study", "run", study] + (["--workers", str(workers)] if workers else [])
        t = time.perf_counter()
        r = subprocess.run(cmd, cwd=d, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if r.returncode != 0:
            raise SystemExit(f"`{' '.join(cmd[2:])}` failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
        m = re.search(r"planned \d+ episodes in \d+ cells \((\d+) s\)", r.stdout)
        return wall, float(m.group(1)) if m else None, "\n".join(r.stdout.strip().splitlines()[-3:])


def project(study: str, per_budget: int, seed: int = 0, model: str | None = None) -> tuple[float, dict[str, tuple[int, float]]]:
    """Projected planning seconds of STUDY (serial): sampled cells per budget -> s/episode x episodes.

    Returns (seconds, {budget: (distinct episodes, measured s/episode)}).
    """
    import numpy as np

    from mbq.db import open_registry
    from mbq.study import load_study
    from mbq.quant import ResolvedVariant
    from mbq.study.executors import _base_model, _variant_model, run_unit
    from mbq.study.runner import _prepare, _units, resolve_study, StudyOutcome

    import torch

    torch.set_num_threads(1)  # as one worker process of `mbq study run` plans
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix=f"mbq-proj-{study}-") as d:
        with open_registry(Path(d) / "mbq.db") as reg:
            spec = load_study(study)
            if model is not None:  # the same study on another checkpoint
                spec = dataclasses.replace(spec, model=str(Path(model).resolve()))
            rs = resolve_study(spec, reg)
            units, _ = _units(rs, _prepare(reg, rs, StudyOutcome()))
            out: dict[str, tuple[int, float]] = {}
            total = 0.0
            for budget in rs.budgets:
                mine = [u for u in units if u.budget["name"] == budget]
                n_eps = sum(c.episodes for c in rs.cells if c.budget == budget)
                pick = rng.choice(len(mine), size=min(per_budget, len(mine)), replace=False)
                secs = eps = 0
                for i in sorted(pick):
                    u = mine[i]
                    # load and quantize first, so the time is planning only (a worker does that once per variant)
                    _variant_model(u, _base_model(u.model_path, u.weight_hash), ResolvedVariant.from_json(u.variant_json))
                    t = time.perf_counter()
                    res = run_unit(mine[i])
                    secs += time.perf_counter() - t
                    eps += len(res.episodes)
                s_ep = secs / eps
                out[budget] = (n_eps, s_ep)
                total += n_eps * s_ep
    return total, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=0, help="local worker processes (0 = mbq's default, one per core)")
    ap.add_argument("--measure", action="append", default=[], help="also measure this study (repeatable)")
    ap.add_argument("--project", default="paper", help="study to project from sampled cells ('' = none)")
    ap.add_argument("--sample", type=int, default=2, help="sampled cells per budget for the projection")
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--model", default=None, help="project on this checkpoint instead of the study's model")
    args = ap.parse_args()

    import torch

    print(f"machine: {platform.machine()} {platform.processor() or ''} cores={os.cpu_count()} "
          f"torch {torch.__version__} threads={torch.get_num_threads()} python {platform.python_version()}")
    print(f"load average at start: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    demo_overhead = 0.0
    measured = ([] if args.skip_demo else ["demo"]) + [s for s in args.measure if s != "demo" or args.skip_demo]
    for study in measured:
        wall, plan_s, tail = measure(study, args.workers)
        print(f"{study}: `mbq study run {study}`{f' --workers {args.workers}' if args.workers else ''} "
              f"took {wall:.1f} s ({wall / 60:.1f} min) wall time")
        print("  " + tail.replace("\n", "\n  "))
        if study == "demo" and plan_s is not None:
            demo_overhead = wall - plan_s
            print(f"  of which planning {plan_s:.0f} s, the rest (start-up, goals, quantization, stats, report) "
                  f"{demo_overhead:.0f} s")
    if args.project:
        secs, per = project(args.project, args.sample, model=args.model)
        for b, (n, s) in per.items():
            print(f"{args.project}: budget {b}: {n} distinct episodes x {s:.2f} s/episode (measured on "
                  f"{args.sample} sampled cells)")
        from mbq.study.executors import default_workers

        n = args.workers if args.workers > 1 else default_workers()
        for k in sorted({1, n}):
            total = secs / k + demo_overhead
            print(f"{args.project}: projected {total:.0f} s ({total / 3600:.2f} h) with {k} worker process(es) on "
                  f"this machine (planning {secs / k:.0f} s, split evenly" + (f", + {demo_overhead:.0f} s start-up, "
                  "quantization and report as measured for the demo)" if demo_overhead else ")"))
    print(f"load average at end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
