"""PushT's true-dynamics ceiling and random floor on the stored-goal draw (mbq goals --env pusht).

    nice -n 10 .venv/bin/python benchmarks/pusht_ceiling.py [--budget pusht] [--seed 1] [--episodes 4]

Plans episodes 0..N-1 of one seed, drawn as `mbq goals --env pusht` draws them (25 env steps along a
held-out scripted trajectory), with PushTTrueDynamicsModel (the real pymunk dynamics as the world
model, the original's action statistics) under a built-in budget, and the random-policy floor under
the same budget; prints each episode's outcome, the success rates and the wall time. Figures only.
"""

from __future__ import annotations

import argparse
import time

import torch

from mbq.env.pusht_data import draw_goal
from mbq.plan import EpisodeSpec, episode_noise_seed, get_budget, plan_episodes, random_policy_episodes
from mbq.plan.oracle import PushTTrueDynamicsModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", default="pusht")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--floor-episodes", type=int, default=0, help="also the random floor over this many episodes")
    args = ap.parse_args()
    torch.set_num_threads(1)
    budget = get_budget(args.budget)
    specs = []
    for e in range(args.first, args.first + args.episodes):
        g = draw_goal(args.seed, e)
        specs.append(EpisodeSpec.of_task("pusht", g["start"], g["goal"], episode_noise_seed("pusht", args.seed, e)))
    model = PushTTrueDynamicsModel()
    t0 = time.perf_counter()
    res = plan_episodes(model, specs, budget)
    t_plan = time.perf_counter() - t0
    floor = random_policy_episodes(model, specs, budget)
    print(f"budget {budget.name} ({budget.rules}), seed {args.seed}, episodes {args.first}..{args.first + args.episodes - 1}")
    for i, (r, f) in enumerate(zip(res, floor)):
        print(f"  episode {args.first + i}: ceiling success={r.success} iters={r.mpc_iters} cem_steps={r.cem_steps} "
              f"final state_dist={r.final_dist:.1f} (start {r.init_dist:.1f}); random success={f.success}")
    n = len(specs)
    print(f"ceiling (true dynamics) success {sum(r.success for r in res)}/{n}; random floor {sum(f.success for f in floor)}/{n}; "
          f"planning wall time {t_plan:.1f} s")
    if args.floor_episodes:
        more = [draw_goal(args.seed, e) for e in range(args.floor_episodes)]
        fspecs = [EpisodeSpec.of_task("pusht", g["start"], g["goal"], episode_noise_seed("pusht", args.seed, e))
                  for e, g in enumerate(more)]
        fl = random_policy_episodes(model, fspecs, budget)
        print(f"random floor over episodes 0..{args.floor_episodes - 1}: {sum(f.success for f in fl)}/{args.floor_episodes}; "
              f"goals whose 25-step replay moves the block: {sum(g['moved'] for g in more)}/{args.floor_episodes}")


if __name__ == "__main__":
    main()
