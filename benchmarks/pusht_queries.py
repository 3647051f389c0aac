"""PushT world models on the planner's own questions (issue 21's model choice, beside pusht_heldout.py).

    .venv/bin/python benchmarks/pusht_queries.py MODEL [MODEL ...] [--seed 2] [--episodes 40]
        [--samples 300] [--topk 30] [--near-std 0.5] [--budget pusht] [--threads N] [--json out.json]

Each MODEL is 'pusht' (the shipped PushT model) or a checkpoint folder. Episodes are drawn as `mbq goals
--env pusht` draws them (a goal 25 env steps along a held-out scripted trajectory), from a seed other
than the evaluation's (seed 1), and every model costs two sets of candidate plans the way CEM does
(last-frame objective, the budget's alpha) beside their true futures (pymunk, replayed from the
start) rendered and encoded by that model's own encoder (mbq.plan.agreement):

- ``cem0``: CEM's first step, N(0, var_scale^2) in the model's normalised action space;
- ``near``: around the goal trajectory's own actions (a plan known to reach the goal), N(a*, near_std^2):
  the region later CEM steps search.

Per set it prints the mean Spearman correlation of the model's cost with the encoded true cost (and of
each term alone: the visual term, and the proprio term, the agent's), the share of the true top-k the
model's top-k holds, and what the model's picks do in the real world: the share of its top-k (and of its
single best) that succeed by the task's rule, beside the top-k of the model's proprio term alone (what
the agent's position alone would pick), the encoded truth's top-k and all candidates; and how well the
model's visual term, and the true futures', rank by the block's true distance to its goal. `--steps H`
(1..5) asks about H-step plans instead, towards the state H model steps along the goal trajectory.
The noise is drawn once from --seed, so every model sees the same normalised candidates (each mapped
through its own action statistics, as CEM's are). Figures only: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mbq.commands.common import check_writable_file
from mbq.env import pusht as P
from mbq.env.pusht_data import draw_goal
from mbq.errors import InputError, MbqError
from mbq.model import load_model
from mbq.plan import get_budget
from mbq.plan.agreement import candidate_costs, rank_agreement
from mbq.plan.cem import last_frame_cost_parts
from mbq.plan.protocol import Latent


def _encode(model, states: np.ndarray):
    """The model's Latent (T = 1) of the renders of (B, 7) states, in blocks of 4,096 frames."""
    parts = []
    for lo in range(0, states.shape[0], 4096):
        st = states[lo : lo + 4096]
        with torch.no_grad():
            images = torch.from_numpy(P.render_batch(st, model.img_size))
            parts.append(model.encode(images, torch.from_numpy(P.proprio(st)).float()))
    return Latent(torch.cat([z.visual for z in parts]), torch.cat([z.proprio for z in parts]))


def evaluate(model, goals: list[dict], noise: torch.Tensor, budget, near_std: float, topk: int) -> dict:
    """Both candidate sets, costed by the model and by their true futures through its encoder."""
    starts = np.stack([g["start"] for g in goals])
    ends = np.stack([g["goal"] for g in goals])
    z0, zg = _encode(model, starts), _encode(model, ends)
    a_star = model.normalize_actions(torch.from_numpy(np.stack([g["actions"] for g in goals])).float())
    zero = torch.zeros_like(noise[:, :1])
    sets = {
        "cem0": torch.cat([zero, budget.var_scale * noise[:, 1:]], dim=1),
        "near": a_star[:, None] + torch.cat([zero, near_std * noise[:, 1:]], dim=1),
    }
    out = {}
    for name, cand in sets.items():
        e, s = cand.shape[:2]
        mv, mp = candidate_costs(model, z0, zg, cand)
        # the true futures (the original's replay from each start), encoded at their last frame only:
        # the last-frame objective reads nothing else
        raw = model.denormalize_actions(cand.reshape(e * s, *cand.shape[2:]).double()).numpy()
        final = P.rollout_batch(np.repeat(starts, s, axis=0), raw)[:, -1]
        tv, tp = (t.double().numpy() for t in last_frame_cost_parts(_encode(model, final), zg, s))
        a = budget.alpha
        ag = rank_agreement(mv + a * mp, tv + a * tp, topk)
        g = np.repeat(ends, s, axis=0)
        ok, dist = P.is_success(final, g).reshape(e, s), P.state_dist(final, g).reshape(e, s)
        block = np.linalg.norm(final[:, 2:4] - g[:, 2:4], axis=1).reshape(e, s)
        pick = lambda idx: np.take_along_axis(ok, idx, axis=1)  # noqa: E731
        agent_only = np.argsort(mp, axis=1, kind="stable")[:, :topk]
        out[name] = {
            "rho": float(np.nanmean(ag.rho)),
            "rho_visual": float(np.nanmean(rank_agreement(mv, tv, topk).rho)),
            "rho_proprio": float(np.nanmean(rank_agreement(mp, tp, topk).rho)),
            "rho_visual_block": float(np.nanmean(rank_agreement(mv, block, topk).rho)),
            "rho_true_visual_block": float(np.nanmean(rank_agreement(tv, block, topk).rho)),
            "topk_overlap": float(ag.topk_overlap.mean()),
            "success_model_topk": float(pick(ag.model_topk).mean()),
            "success_model_best": float(pick(ag.model_topk[:, :1]).mean()),
            "success_model_proprio_topk": float(pick(agent_only).mean()),
            "success_encoded_topk": float(pick(ag.ref_topk).mean()),
            "success_encoded_best": float(pick(ag.ref_topk[:, :1]).mean()),
            "success_all": float(ok.mean()),
            "dist_model_topk": float(np.take_along_axis(dist, ag.model_topk, axis=1).mean()),
            "dist_encoded_topk": float(np.take_along_axis(dist, ag.ref_topk, axis=1).mean()),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="'pusht' or checkpoint folders")
    ap.add_argument("--seed", type=int, default=2, help="goal seed (the planning targets use seed 1)")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--topk", type=int, default=30)
    ap.add_argument("--near-std", type=float, default=0.5)
    ap.add_argument("--budget", default="pusht")
    ap.add_argument(
        "--steps", type=int, default=None,
        help="model steps per candidate (default: the budget's horizon); the goal is then the state that "
        "many model steps along the goal trajectory",
    )
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    try:
        if args.episodes < 1 or args.samples < 2 or not 1 <= args.topk <= args.samples or args.near_std <= 0:
            raise InputError("need --episodes >= 1, --samples >= 2, 1 <= --topk <= --samples and --near-std > 0")
        if args.steps is not None and not 1 <= args.steps <= 5:
            raise InputError("--steps must be in 1..5 (the goal trajectory holds 5 model steps)")
        if args.json:
            check_writable_file(Path(args.json), "--json")
        budget = get_budget(args.budget)
        models = [(ref, load_model(ref)) for ref in args.models]
        if any(m.config.task != "pusht" for _, m in models):
            raise InputError("every model must be a PushT model")
    except MbqError as e:
        raise SystemExit(f"error: {e}") from None
    if args.threads:
        torch.set_num_threads(args.threads)
    fs = models[0][1].frameskip
    goals = [draw_goal(args.seed, e) for e in range(args.episodes)]
    steps = args.steps or budget.goal_H
    for g in goals:  # a shorter horizon: the goal that many model steps along the same replay
        if steps * fs < len(g["actions"]):
            g["actions"] = g["actions"][: steps * fs]
            g["goal"] = P.rollout_batch(g["start"][None], g["actions"][None])[0, -1].astype(np.float64)
    gen = torch.Generator().manual_seed(args.seed)
    noise = torch.randn((args.episodes, args.samples, steps, fs * models[0][1].action_dim), generator=gen)
    print(f"{args.episodes} episodes of seed {args.seed}, {args.samples} candidates of {steps} model steps each, "
          f"top {args.topk}, budget {budget.name}")
    result = {"seed": args.seed, "episodes": args.episodes, "samples": args.samples, "topk": args.topk,
              "near_std": args.near_std, "budget": budget.name, "steps": steps, "models": {}}
    head = (
        "set   rho (visual, proprio)  top-k overlap  success: model top-k  model best  model proprio top-k  "
        "encoded top-k  encoded best  all   state dist: model  encoded"
    )
    for ref, model in models:
        t0 = time.perf_counter()
        r = evaluate(model, goals, noise, budget, args.near_std, args.topk)
        wh = model.info.get("weight_hash", "")
        result["models"][ref] = {"weight_hash": wh, **r}
        print(f"\n{ref} ({wh[:12]}), {time.perf_counter() - t0:.0f} s\n{head}")
        for name, m in r.items():
            print(
                f"{name:<5} {m['rho']:.3f} ({m['rho_visual']:.3f}, {m['rho_proprio']:.3f})  {m['topk_overlap']:>13.3f}  "
                f"{m['success_model_topk']:>21.3f}  {m['success_model_best']:>10.3f}  {m['success_model_proprio_topk']:>19.3f}  "
                f"{m['success_encoded_topk']:>13.3f}  {m['success_encoded_best']:>12.3f}  {m['success_all']:>4.3f}  "
                f"{m['dist_model_topk']:>17.1f}  {m['dist_encoded_topk']:>7.1f}"
            )
        for name, m in r.items():
            print(f"{name}: rank correlation with the block's true distance to its goal: model visual term "
                  f"{m['rho_visual_block']:.3f}, true futures' visual term {m['rho_true_visual_block']:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
