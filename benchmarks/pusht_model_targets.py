"""The shipped PushT model's targets (issue 21): FP success at `pusht` beside the floor and the ceiling.

    .venv/bin/python benchmarks/pusht_model_targets.py [--model pusht] [--budget pusht] [--seed 1]
        [--episodes 50] [--first 0] [--threads 1] [--skip-model] [--skip-ceiling] [--json out.json]

Plans episodes first..first+N-1 of one seed, drawn as `mbq goals --env pusht` draws them (a goal 25
env steps along a held-out scripted trajectory; CEM noise of goal set `pusht`), three ways under the
same budget, CEM/MPC and noise:

- the model at full precision (`mbq.plan.plan_episodes` with the PushT Task);
- the random-policy floor (`mbq.plan.random_policy_episodes`);
- the true-dynamics ceiling (`mbq.plan.oracle.PushTTrueDynamicsModel`: the real pymunk dynamics as
  the world model) in the model's action space (its action normalisation), so CEM's samples are the
  same raw actions for both.

All episodes of one call are one oracle batch (the `pusht` budget's batch oracle stop), as a study's
run of those episodes is. Prints each episode's outcome, the success rates, the model's share of the
ceiling and the wall time per episode, and the issue's targets (FP success >= 0.6 and >= 70 % of the
ceiling) met or not. Figures only: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from mbq.env.pusht_data import draw_goal
from mbq.model import load_model
from mbq.plan import EpisodeSpec, episode_noise_seed, get_budget, plan_episodes, random_policy_episodes
from mbq.plan.oracle import PushTTrueDynamicsModel

GOAL_SET = "pusht"


def _specs(seed: int, first: int, n: int) -> list[EpisodeSpec]:
    out = []
    for e in range(first, first + n):
        g = draw_goal(seed, e)
        out.append(EpisodeSpec.of_task("pusht", g["start"], g["goal"], episode_noise_seed(GOAL_SET, seed, e)))
    return out


def _row(r) -> dict:
    return {"success": bool(r.success), "mpc_iters": r.mpc_iters, "cem_steps": r.cem_steps,
            "final_dist": round(r.final_dist, 2), "init_dist": round(r.init_dist, 2), "wall_s": round(r.wall_time_s, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="pusht", help="'pusht' (the shipped PushT model) or a checkpoint folder")
    ap.add_argument("--budget", default="pusht")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-model", action="store_true", help="only the floor and the ceiling")
    ap.add_argument("--skip-ceiling", action="store_true", help="only the model and the floor")
    ap.add_argument("--json", default=None, help="also write the per-episode outcomes here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    budget = get_budget(args.budget)
    specs = _specs(args.seed, args.first, args.episodes)
    n = len(specs)
    label = f"episodes {args.first}..{args.first + n - 1} of seed {args.seed}"
    print(f"model {args.model} ({model.config.name}, weights {model.info.get('weight_hash', '?')[:12]}), "
          f"budget {budget.name} ({budget.rules}), {label}, {args.threads} thread(s), load {os.getloadavg()[0]:.1f}")
    out: dict = {"model": args.model, "weight_hash": model.info.get("weight_hash"), "budget": budget.name,
                 "seed": args.seed, "first": args.first, "episodes": n}

    floor = random_policy_episodes(model, specs, budget)
    out["floor"] = [bool(f.success) for f in floor]
    print(f"random policy (floor): {sum(out['floor'])}/{n}", flush=True)

    if not args.skip_model:
        t0 = time.perf_counter()
        res = plan_episodes(model, specs, budget, on_episode_done=lambda i, r: print(
            f"  model episode {args.first + i}: success={r.success} iters={r.mpc_iters} cem_steps={r.cem_steps} "
            f"final dist {r.final_dist:.1f} (start {r.init_dist:.1f})", flush=True))
        wall = time.perf_counter() - t0
        out["model_rows"] = [_row(r) for r in res]
        out["model_wall_s"] = round(wall, 1)
        ok = sum(r.success for r in res)
        print(f"model (FP): {ok}/{n} = {ok / n:.3f}; {wall:.0f} s wall, {wall / n:.1f} s per episode, "
              f"load {os.getloadavg()[0]:.1f}", flush=True)

    if not args.skip_ceiling:
        norm = model.normalization
        oracle = PushTTrueDynamicsModel(norm.action_mean, norm.action_std, frameskip=model.frameskip,
                                        img_size=model.img_size)
        t0 = time.perf_counter()
        ceil = plan_episodes(oracle, specs, budget)
        wall = time.perf_counter() - t0
        out["ceiling_rows"] = [_row(r) for r in ceil]
        out["ceiling_wall_s"] = round(wall, 1)
        ok = sum(r.success for r in ceil)
        print(f"true dynamics (ceiling), the model's action space: {ok}/{n} = {ok / n:.3f}; {wall:.0f} s wall", flush=True)

    if "model_rows" in out and "ceiling_rows" in out:
        m = sum(r["success"] for r in out["model_rows"]) / n
        c = sum(r["success"] for r in out["ceiling_rows"]) / n
        share = m / c if c else float("nan")
        print(f"| budget | episodes | model (FP) | random policy | true dynamics | model / ceiling |")
        print(f"| {budget.name} | {n} ({label}) | {m:.3f} | {sum(out['floor']) / n:.3f} | {c:.3f} | {share:.0%} |")
        print(f"targets: FP success >= 0.6: {'met' if m >= 0.6 else 'NOT met'}; >= 70 % of the ceiling: "
              f"{'met' if share >= 0.7 else 'NOT met'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
