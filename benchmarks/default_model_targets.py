"""The shipped default model's three targets (issue 16), measured and printed; nothing is asserted.

    .venv/bin/python benchmarks/default_model_targets.py [--model default] [--budget dinowm]
                                                         [--seeds 3] [--episodes 50] [--workers 2]
                                                         [--skip-planning]

1. FP planning success at the budget over the paired episodes of seeds 1..seeds (the starts, goals
   and CEM noise `mbq goals` + `mbq plan` use), beside the random-policy floor and the true-dynamics
   ceiling (`mbq.plan.oracle`), under the success rule the budget has in this code version; target
   >= 0.90, or >= 95 % of the ceiling where the ceiling is below 0.95.
2. The encoder's blocks' share of its output on the task's frames (`mbq.model.inspect`); target >= 0.5.
3. The training time and command recorded in the checkpoint (target: <= 45 min on 2 cores; one
   `mbq train --preset ...` command).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np
import torch

from mbq.model import load_model
from mbq.model.inspect import block_share, task_trajectories
from mbq.plan import get_budget, plan_episodes, random_policy_episodes
from mbq.plan.bench import bench_specs
from mbq.plan.oracle import TrueDynamicsModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--budget", default="dinowm")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--skip-planning", action="store_true", help="only targets 2 and 3")
    ap.add_argument("--workers", type=int, default=1, help="processes planning seeds in parallel (1 thread each)")
    args = ap.parse_args()
    model = load_model(args.model)
    info = model.info
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; model {args.model} "
          f"({info.get('weight_hash', '?')[:12]}, {model.config.name})")

    images, _, _ = task_trajectories(model.config.img_size)
    share = block_share(model.encoder, model.preprocess(images.reshape(-1, *images.shape[2:])))
    print(f"[2] encoder blocks' share of its output on {share.frames} task frames: {share.share:.3f} "
          f"(target >= 0.5: {'met' if share.share >= 0.5 else 'NOT met'}); skipping the blocks moves "
          f"the output by {100 * share.displacement:.1f} %")

    m = info.get("metrics") or {}
    wall = m.get("wall_time_s")
    print(f"[3] made by: {info.get('train_command', '?')}; training took {wall} s recorded "
          f"({'%.1f min' % (wall / 60) if wall else '?'}; target <= 45 min on 2 cores)")

    if args.skip_planning:
        return
    t0 = time.perf_counter()
    seeds = list(range(1, args.seeds + 1))
    jobs = [(args.model, args.budget, seed, args.episodes) for seed in seeds]
    if args.workers > 1:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(args.workers, len(jobs))) as pool:
            per_seed = pool.map(_plan_seed, jobs)
    else:
        per_seed = [_plan_seed(j) for j in jobs]
    floors, ceils, mine = ([x for r in per_seed for x in r[i]] for i in range(3))
    for seed, r in zip(seeds, per_seed):
        print(f"    seed {seed}: model {np.mean(r[2]):.2f}, true dynamics {np.mean(r[1]):.2f}, "
              f"random {np.mean(r[0]):.2f}  ({r[3]:.0f} s)")
    f, c, s = float(np.mean(floors)), float(np.mean(ceils)), float(np.mean(mine))
    target = 0.90 if c >= 0.95 else 0.95 * c
    budget = get_budget(args.budget)
    print(f"[1] FP success at {args.budget} ({budget.success_at}, oracle stop {budget.oracle_stop}) over "
          f"{len(mine)} episodes: {s:.3f} (random policy {f:.3f}, true dynamics {c:.3f}); target >= "
          f"{target:.3f}: {'met' if s >= target else 'NOT met'} ({time.perf_counter() - t0:.0f} s wall)")


def _plan_seed(job: tuple[str, str, int, int]) -> tuple[list[bool], list[bool], list[bool], float]:
    """(random, true dynamics, model) successes of one seed's paired episodes, and the seconds taken."""
    name, budget_name, seed, episodes = job
    torch.set_num_threads(1)
    t = time.perf_counter()
    model = load_model(name)
    budget = get_budget(budget_name)
    specs = bench_specs(episodes, seed=seed, goal_set="wall")  # as `mbq goals` + `mbq plan` draw them
    floor = [bool(r.success) for r in random_policy_episodes(model, specs, budget)]
    ceil = [bool(r.success) for r in plan_episodes(TrueDynamicsModel(model), specs, budget)]
    mine = [bool(r.success) for r in plan_episodes(model, specs, budget)]
    return floor, ceil, mine, time.perf_counter() - t


if __name__ == "__main__":
    main()
