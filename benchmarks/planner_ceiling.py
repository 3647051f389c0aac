"""The planner's ceiling and floor: success with the Wall's true dynamics in place of the world
model, and with random actions.

    .venv/bin/python benchmarks/planner_ceiling.py [--model default] [--budget dinowm --budget bA ...]
                                                   [--seeds 3] [--episodes 50] [--batch 10] [--with-model]

Plans the paired episodes `mbq plan` would plan (the starts and goals of `mbq goals`, keyed by
(seed, episode); CEM noise keyed by goal set 'wall', seed and episode) with
`mbq.plan.oracle.TrueDynamicsModel`: the same CEM/MPC, budget, noise and action normalisation as
the model, but predictions from the environment itself. Episodes it fails are the planner's (its
last-frame cost is the Euclidean distance, so a plan pressed against the wall beats the detour
through the door). The random-policy floor (`random_policy_episodes`: max_iter x goal_H random model
actions, same success rule) is printed beside it. With --with-model the model is planned on the same
episodes and the table shows it and the episodes that only one of model and true dynamics solves.
Each budget judges success by its own rules (success_at, oracle_stop); under oracle_stop = "batch"
the episodes of a seed are oracle batches of --batch consecutive episodes (10: the study's runs).
Figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mbq.model import load_model
from mbq.plan import get_budget, plan_episodes, random_policy_episodes
from mbq.plan.bench import bench_specs
from mbq.plan.oracle import TrueDynamicsModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default", help="model whose action normalisation CEM samples in")
    ap.add_argument("--budget", action="append", help="budget name (repeatable; default dinowm, bA, bB)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--batch", type=int, default=10, help="episodes per oracle batch under oracle_stop = batch")
    ap.add_argument("--with-model", action="store_true", help="also plan the model itself (slow)")
    args = ap.parse_args()
    model = load_model(args.model)
    oracle = TrueDynamicsModel(model)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; model {args.model} "
          f"({model.info.get('weight_hash', '?')[:12]}); {args.episodes} episodes per seed")
    print(f"{'budget':18} {'seed':>4} {'random':>7} {'true dynamics':>14} {'model':>7}  episodes only one solves")
    batches = [e // args.batch for e in range(args.episodes)]
    for name in args.budget or ["dinowm", "bA", "bB"]:
        budget = get_budget(name)
        print(f"{name}: success_at {budget.success_at}, oracle_stop {budget.oracle_stop}")
        totals = []
        for seed in range(1, args.seeds + 1):
            specs = bench_specs(args.episodes, seed=seed, goal_set="wall")  # as `mbq goals` + `mbq plan`
            t = time.perf_counter()
            floor = np.mean([r.success for r in random_policy_episodes(model, specs, budget)])
            best = [r.success for r in plan_episodes(oracle, specs, budget, batches=batches)]
            line = f"{name:18} {seed:>4} {floor:>7.2f} {np.mean(best):>14.2f}"
            if args.with_model:
                mine = [r.success for r in plan_episodes(model, specs, budget, batches=batches)]
                diff = [f"{e}:{'model' if m else 'true'}" for e, (b, m) in enumerate(zip(best, mine)) if b != m]
                line += f" {np.mean(mine):>7.2f}  {' '.join(diff) or '-'}"
                totals.append((floor, np.mean(best), np.mean(mine)))
            else:
                totals.append((floor, np.mean(best), float("nan")))
            print(line + f"  ({time.perf_counter() - t:.1f} s)", flush=True)
        f, b, m = np.mean(totals, axis=0)
        print(f"{name:18} {'all':>4} {f:>7.3f} {b:>14.3f} " + (f"{m:>7.3f}" if args.with_model else f"{'-':>7}"), flush=True)


if __name__ == "__main__":
    main()
