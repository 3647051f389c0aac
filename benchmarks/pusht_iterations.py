"""Where a PushT episode stands at the end of each MPC iteration (a diagnostic for issue 21).

    .venv/bin/python benchmarks/pusht_iterations.py {model|ceiling} EPISODES [--model pusht]
        [--budget pusht] [--seed 1]

Plans each listed episode of seed `--seed` (drawn as `mbq goals --env pusht` draws them, CEM noise of
goal set `pusht`) alone, with the model at full precision or with the true dynamics in the model's
action space. It then replays the executed actions from the start in the real world
(mbq.env.pusht.rollout_batch) and prints, at every iteration's end, the success test's 4-number
distance, split into the agent's and the block's part, and the angle error. A miss shows where the
planner settled: for example the agent at its own goal with the block far from its goal. Figures
only: nothing is asserted.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from mbq.env import pusht
from mbq.env.pusht_data import draw_goal
from mbq.model import load_model
from mbq.plan import EpisodeSpec, episode_noise_seed, get_budget, plan_episodes
from mbq.plan.oracle import PushTTrueDynamicsModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("which", choices=["model", "ceiling"])
    ap.add_argument("episodes", help="comma-separated episode numbers, e.g. 0,2,20")
    ap.add_argument("--model", default="pusht")
    ap.add_argument("--budget", default="pusht")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model)
    budget = get_budget(args.budget)
    norm = model.normalization
    wm = model if args.which == "model" else PushTTrueDynamicsModel(
        norm.action_mean, norm.action_std, frameskip=model.frameskip, img_size=model.img_size)
    step = budget.goal_H * model.frameskip
    for e in (int(x) for x in args.episodes.split(",")):
        g = draw_goal(args.seed, e)
        spec = EpisodeSpec.of_task("pusht", g["start"], g["goal"], episode_noise_seed("pusht", args.seed, e))
        r = plan_episodes(wm, [spec], budget)[0]
        traj = pusht.rollout_batch(np.asarray(g["start"], dtype=np.float64)[None],
                                   np.asarray(r.actions, dtype=np.float64)[None])[0]
        goal = np.asarray(g["goal"], dtype=np.float64)
        parts = []
        for k in range(step, len(traj), step):
            d = goal - traj[k]
            turn = abs(d[4]) % (2 * np.pi)
            parts.append(f"{k // step}: {np.linalg.norm(d[:4]):.0f} px (agent {np.linalg.norm(d[:2]):.0f}, "
                         f"block {np.linalg.norm(d[2:4]):.0f}), angle {np.degrees(min(turn, 2 * np.pi - turn)):.0f} deg")
        print(f"{args.which} episode {e}: success {r.success} after {r.mpc_iters} iterations | " + "; ".join(parts),
              flush=True)


if __name__ == "__main__":
    main()
