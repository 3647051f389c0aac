"""Speed of the Wall and PushT environments: batched steps, rendering, and dataset generation.

    .venv/bin/python benchmarks/bench_env.py [--frames 100000] [--repeat 3]

Prints best-of-repeat wall times and rates for step_batch (N states at once, against a Python loop
of single-state calls), render_batch at 32 and 65 px for one fixed and for per-state random layouts,
and generate_dataset at the original's size (1920 episodes x 17 frames); then PushT's batched env steps
(N pymunk worlds stepped together, 10 physics substeps each), its state-application cost and its
render_batch at 64 and 224 px, beside the Wall's. Figures only; nothing is asserted. CPU time is printed too, since wall time suffers when other jobs share the machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mbq.env import render_batch, step_batch
from mbq.env.data import generate_dataset


def best_of(fn, repeat: int) -> tuple[float, float]:
    wall, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--pusht-worlds", type=int, default=300, help="PushT worlds stepped together")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.frames
    s = rng.uniform(5, 59, size=(n, 2))
    a = rng.normal(size=(n, 2))
    w, d = rng.integers(20, 45, size=n), rng.integers(10, 55, size=n)

    def line(name: str, t: tuple[float, float], count: int, unit: str) -> None:
        print(f"{name:<44} {t[0]:8.3f} s wall {t[1]:8.3f} s cpu  {count / t[0]:12,.0f} {unit}/s")

    line(f"step_batch, {n:,} states", best_of(lambda: step_batch(s, a), args.repeat), n, "steps")
    k = min(n, 2000)
    t_loop = best_of(lambda: [step_batch(s[i : i + 1], a[i : i + 1]) for i in range(k)], 1)
    line(f"step_batch one state at a time, {k:,} calls", t_loop, k, "steps")
    for size in (32, 65):
        line(f"render_batch {size}px, fixed layout", best_of(lambda: render_batch(s, size), args.repeat), n, "frames")
    line("render_batch 32px, random layout per frame", best_of(lambda: render_batch(s, 32, w, d), args.repeat), n, "frames")
    t = best_of(lambda: generate_dataset(1920, 16, seed=0), 1)
    line("generate_dataset 1920 x 17 frames, 32px", t, 1920 * 17, "frames")

    from mbq.env import pusht

    m, steps = args.pusht_worlds, 20
    ps = np.stack([pusht.reset_state(i) for i in range(m)])
    pa = rng.normal(0, 0.2, size=(m, steps, 2))
    line(f"PushT rollout_batch, {m} worlds x {steps} steps", best_of(lambda: pusht.rollout_batch(ps, pa), args.repeat), m * steps, "steps")
    line(f"PushT apply states (new worlds), {m}", best_of(lambda: pusht.PushTWorlds(ps), args.repeat), m, "states")
    for size in (64, 224):
        k = 200 if size == 64 else 50
        line(f"PushT render_batch {size}px, {k} frames", best_of(lambda: pusht.render_batch(ps[:k], size), args.repeat), k, "frames")


if __name__ == "__main__":
    main()
