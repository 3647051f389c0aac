"""Planner throughput: episodes per minute at bA, and the batched planner against a per-episode loop.

    .venv/bin/python benchmarks/bench_planner.py [--model default] [--budget bA] [--episodes 10]
                                                 [--threads 0] [--no-loop] [--no-flops]

Plans --episodes paired episodes (drawn like `mbq goals` draws them) with one batched
`plan_episodes` call, then the same episodes with one call per episode (the per-episode loop), on
the same model and budget in this one process, and prints wall times, episodes per minute, the
speed ratio and whether both gave bit-identical outcomes. It also prints the FLOP rate of the
planner-shaped predictor rollouts against the fp32 2048^3 matmul peak measured here. Figures only;
nothing is asserted. If the shipped default model is missing, a randomly initialised wall-small
model is used and the output says so (speed is the same; the success rate is meaningless then).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from mbq.errors import MbqError
from mbq.plan import get_budget, load_budgets
from mbq.bench.measure import matmul_rates, rollout_rate
from mbq.plan.bench import bench_planner, bench_specs


def _model(ref: str):
    from mbq.model import build_model, load_model

    try:
        m = load_model(ref)
        return m, f"{ref} ({getattr(m, 'info', {}).get('weight_hash', '?')[:12]})"
    except MbqError as e:
        if ref != "default":
            raise
        return build_model("wall-small", seed=0), f"wall-small, random weights (default model unavailable: {e})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--budget", default="bA")
    ap.add_argument("--budgets-file", default=None, help="TOML file with user budgets")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave the default)")
    ap.add_argument("--no-loop", action="store_true", help="skip the per-episode loop")
    ap.add_argument("--no-flops", action="store_true", help="skip the FLOP-rate measurement")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    extra = load_budgets(args.budgets_file) if args.budgets_file else None
    budget = get_budget(args.budget, extra)
    model, desc = _model(args.model)
    model.eval()
    print(f"machine: {platform.machine()} {platform.processor() or ''} cores={os.cpu_count()} "
          f"torch {torch.__version__} threads={torch.get_num_threads()}")
    print(f"model: {desc}")
    print(f"budget: {budget.name} (goal_H {budget.goal_H}, opt_steps {budget.opt_steps}, max_iter {budget.max_iter}, "
          f"samples {budget.samples}, topk {budget.topk}, oracle_stop {budget.oracle_stop})")
    specs = bench_specs(args.episodes)
    plan_episodes_warm = bench_planner(model, budget, specs[:1], loop=False)  # first-call costs out of the figures
    del plan_episodes_warm
    r = bench_planner(model, budget, specs, loop=not args.no_loop)
    print(f"batched: {r.episodes} episodes in {r.batched_s:.2f} s = {r.episodes_per_min:.1f} episodes/min "
          f"({r.batched_s / r.episodes:.2f} s/episode), success {r.success_rate:.2f}")
    if r.loop_s is not None:
        print(f"per-episode loop: {r.loop_s:.2f} s; batched speed-up {r.speedup:.2f}x; "
              f"outcomes bit-identical: {r.identical}")
    if not args.no_flops:
        t = time.perf_counter()
        peak = matmul_rates()[0]
        ro = rollout_rate(model, budget, args.episodes)
        peak = max(peak, matmul_rates()[0])  # best of before and after: drift on a shared machine
        print(f"predictor rollout ({ro.sequences} sequences x {ro.horizon} steps): "
              f"{ro.flops / 1e9:.1f} GFLOP in {ro.seconds:.3f} s = {ro.rate / 1e9:.1f} GFLOP/s; "
              f"fp32 matmul peak {peak / 1e9:.1f} GFLOP/s; fraction {ro.rate / peak:.1%} "
              f"(measured in {time.perf_counter() - t:.1f} s)")


if __name__ == "__main__":
    main()
