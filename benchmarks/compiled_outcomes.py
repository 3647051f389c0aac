"""The compiled rollout path (MBQ_COMPILE) against eager on a study's own episodes (issue 22).

    .venv/bin/python benchmarks/compiled_outcomes.py [--model default] [--budgets bA,demoA]
        [--variants fp32,uniform_int4,mixed_int4] [--seeds 1,2] [--episodes 8] [--mode inductor]
        [--threads 1] [--json out.json]

Plans the same paired Wall episodes (goals drawn as `mbq goals` draws them, CEM noise of goal set
`wall`, one oracle batch per (variant, budget, seed) cell as a run of the study is) twice in one
process: eagerly, then with the predictor compiled (`MBQ_COMPILE=<mode>`, mbq.kernels.compiled).
Prints per cell the successes both ways, how many episodes took identical actions, the largest
action difference, and the process CPU seconds per episode both ways (the compiled figure excludes
each variant's compilation per horizon, done on a one-episode warm-up and printed on its own). Budgets are shipped names or a study's
own (`demoA`, `demoB` from the demo study). Figures only: nothing is asserted; tests/test_compiled.py
holds the assertion on a small problem.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from mbq.execute import draw_goals
from mbq.kernels import compiled as kc
from mbq.kernels.paths import kernel_path
from mbq.model import load_model
from mbq.plan import Budget, EpisodeSpec, episode_noise_seed, get_budget, plan_episodes
from mbq.quant import apply_variant, resolve_variant
from mbq.study.spec import load_study


def _budget(name: str):
    for study in ("demo",):
        spec = load_study(study)
        if name in spec.budgets:
            b = spec.budgets[name]
            return b if isinstance(b, Budget) else Budget.from_dict(name, b)
    return get_budget(name)


def _specs(seed: int, n: int) -> list[EpisodeSpec]:
    out = []
    for g in draw_goals([seed], range(n)):
        lay = g["layout"]
        out.append(EpisodeSpec.wall((g["start_x"], g["start_y"]), (g["goal_x"], g["goal_y"]), lay["W"], lay["D"],
                                    episode_noise_seed("wall", seed, g["episode"])))
    return out


def _plan(model, specs, budget):
    c0 = time.process_time()
    res = plan_episodes(model, specs, budget)
    return res, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--budgets", default="bA,demoA")
    ap.add_argument("--variants", default="fp32,uniform_int4,mixed_int4")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--mode", default="inductor", choices=[m for m in kc.MODES if m != "off"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    base = load_model(args.model).eval()
    seeds = [int(s) for s in args.seeds.split(",")]
    budgets = [_budget(b) for b in args.budgets.split(",")]
    models = {v: apply_variant(base, resolve_variant(v, base)).eval() for v in args.variants.split(",")}
    print(f"model {args.model} (weights {str(base.info.get('weight_hash', '?'))[:12]}), mode {args.mode}, "
          f"{args.threads} thread(s), torch {torch.__version__}, load {os.getloadavg()[0]:.1f}", flush=True)
    rows = []
    totals = {"eager_cpu": 0.0, "compiled_cpu": 0.0, "episodes": 0, "same_success": 0, "same_actions": 0}
    warmed: set = set()
    for budget in budgets:
        for vname, m in models.items():
            for seed in seeds:
                specs = _specs(seed, args.episodes)
                os.environ["MBQ_COMPILE"] = "off"
                eager, t_e = _plan(m, specs, budget)
                os.environ["MBQ_COMPILE"] = args.mode
                if (vname, budget.goal_H) not in warmed:  # compile on a one-episode warm-up, timed on its own
                    w0 = time.perf_counter()
                    plan_episodes(m, specs[:1], budget)
                    what = "compiling" if not warmed else "compiling again (a new module or shape; Inductor's disk cache)"
                    print(f"{what} ({args.mode}, {vname} at {budget.name}): {time.perf_counter() - w0:.1f} s wall "
                          f"for a one-episode warm-up; path: {kernel_path(m)}", flush=True)
                    warmed.add((vname, budget.goal_H))
                comp, t_c = _plan(m, specs, budget)
                os.environ["MBQ_COMPILE"] = "off"
                same = [np.array_equal(np.asarray(a.actions), np.asarray(b.actions)) for a, b in zip(eager, comp)]
                diff = max(float(np.max(np.abs(np.asarray(a.actions) - np.asarray(b.actions))))
                           if np.asarray(a.actions).shape == np.asarray(b.actions).shape else float("inf")
                           for a, b in zip(eager, comp))
                row = {"budget": budget.name, "variant": vname, "seed": seed, "episodes": len(specs),
                       "eager_success": sum(r.success for r in eager), "compiled_success": sum(r.success for r in comp),
                       "same_success": sum(a.success == b.success for a, b in zip(eager, comp)),
                       "same_actions": sum(same), "max_action_diff": diff,
                       "eager_cpu_s_per_episode": t_e / len(specs), "compiled_cpu_s_per_episode": t_c / len(specs)}
                rows.append(row)
                for k in ("same_success", "same_actions", "episodes"):
                    totals[k] += row[k]
                totals["eager_cpu"] += t_e
                totals["compiled_cpu"] += t_c
                print(f"{budget.name:>6} {vname:>13} seed {seed}: success eager {row['eager_success']}/{len(specs)}, "
                      f"compiled {row['compiled_success']}/{len(specs)}; same outcome {row['same_success']}, "
                      f"identical actions {row['same_actions']}, max action diff {diff:.2e}; CPU s/episode "
                      f"{row['eager_cpu_s_per_episode']:.2f} eager, {row['compiled_cpu_s_per_episode']:.2f} compiled",
                      flush=True)
    n = totals["episodes"]
    print(f"all: {n} episodes; same outcome {totals['same_success']}/{n}, identical actions {totals['same_actions']}/{n}; "
          f"compiled CPU time {totals['compiled_cpu'] / totals['eager_cpu']:.3f}x eager "
          f"({totals['eager_cpu']:.0f} s vs {totals['compiled_cpu']:.0f} s), load {os.getloadavg()[0]:.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "totals": totals, "mode": args.mode, "threads": args.threads}, f, indent=1)


if __name__ == "__main__":
    main()
