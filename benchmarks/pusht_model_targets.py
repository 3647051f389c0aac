"""The shipped PushT model's targets (issue 21): FP success at `pusht` beside the floor and the ceiling.

    .venv/bin/python benchmarks/pusht_model_targets.py [--model pusht] [--budget pusht] [--seed 1]
        [--episodes 50] [--first 0] [--chunk N] [--threads 1] [--skip-model] [--skip-ceiling] [--encoded] [--json out.json]

Plans episodes first..first+N-1 of one seed, drawn as `mbq goals --env pusht` draws them (a goal 25
env steps along a held-out scripted trajectory; CEM noise of goal set `pusht`), three ways under the
same budget, CEM/MPC and noise:

- the model at full precision (`mbq.plan.plan_episodes` with the PushT Task);
- the random-policy floor (`mbq.plan.random_policy_episodes`);
- the true-dynamics ceiling (`mbq.plan.oracle.PushTTrueDynamicsModel`: the real pymunk dynamics as
  the world model) in the model's action space (its action normalisation), so CEM's samples are the
  same raw actions for both;
- with `--encoded`, also the true dynamics seen through the model's encoder
  (`mbq.plan.oracle.PushTEncodedDynamicsModel`: real futures, the model's latent cost), which splits
  the model's gap to the ceiling into the encoder's share and the predictor's.

All episodes are one oracle batch (the `pusht` budget's batch oracle stop), as a study's run of those
episodes is; `--chunk N` plans them instead in consecutive calls of N episodes, each its own oracle
batch (as runs of N episodes would be), printing and writing (--json) the results after each call, so
a long measurement that is stopped keeps every finished chunk. Prints each episode's outcome, the success rates, the model's share of the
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
from mbq.plan.oracle import PushTEncodedDynamicsModel, PushTTrueDynamicsModel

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
    ap.add_argument("--chunk", type=int, default=0, help="plan in calls of this many episodes (0: one call)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-model", action="store_true", help="only the floor and the ceiling")
    ap.add_argument("--skip-ceiling", action="store_true", help="only the model and the floor")
    ap.add_argument("--encoded", action="store_true", help="also the true dynamics through the model's encoder")
    ap.add_argument("--json", default=None, help="also write the per-episode outcomes here")
    args = ap.parse_args()
    if args.json:  # one clear line now, not a traceback after an hour of planning
        from pathlib import Path

        from mbq.commands.common import check_writable_file
        from mbq.errors import InputError

        try:
            check_writable_file(Path(args.json), "--json")
        except InputError as e:
            raise SystemExit(f"error: {e}") from None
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

    chunk = args.chunk if args.chunk > 0 else n
    out["chunk"] = chunk

    def measure(key: str, wm, what: str) -> None:
        rows: list[dict] = []
        t0 = time.perf_counter()
        for lo in range(0, n, chunk):
            part = specs[lo : lo + chunk]
            res = plan_episodes(wm, part, budget, on_episode_done=lambda i, r, lo=lo: print(
                f"  {what} episode {args.first + lo + i}: success={r.success} iters={r.mpc_iters} "
                f"cem_steps={r.cem_steps} final dist {r.final_dist:.1f} (start {r.init_dist:.1f})", flush=True))
            rows += [_row(r) for r in res]
            wall = time.perf_counter() - t0
            out[f"{key}_rows"], out[f"{key}_wall_s"] = rows, round(wall, 1)
            ok = sum(r["success"] for r in rows)
            print(f"{what}: {ok}/{len(rows)} = {ok / len(rows):.3f} after episodes {args.first}..{args.first + len(rows) - 1}; "
                  f"{wall:.0f} s wall, {wall / len(rows):.1f} s per episode, load {os.getloadavg()[0]:.1f}", flush=True)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(out, f, indent=1)

    if not args.skip_model:
        measure("model", model, "model (FP)")
    if not args.skip_ceiling:
        norm = model.normalization
        oracle = PushTTrueDynamicsModel(norm.action_mean, norm.action_std, frameskip=model.frameskip,
                                        img_size=model.img_size)
        measure("ceiling", oracle, "true dynamics (ceiling), the model's action space")
    if args.encoded:
        measure("encoded", PushTEncodedDynamicsModel(model), "true dynamics, the model's encoder as the cost")

    if len(out.get("model_rows", ())) == n and len(out.get("ceiling_rows", ())) == n:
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
