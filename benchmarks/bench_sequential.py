"""Error rates of the group-sequential design (mbq.stats.sequential) by simulation, beside the naive rule.

    .venv/bin/python benchmarks/bench_sequential.py [--studies 100000] [--looks 5] [--seed 0]

For each discordance rate q in 0.05 .. 0.5 the smallest difference is delta = q / 2 (pi = 0.75: three
of four discordant pairs go to A) and the cap is the pair count at which ONE fixed exact sign test has
80 % power there (mbq.stats.power.required_units), rounded up to a multiple of the number of looks;
the looks are equally spaced. Per q it simulates --studies studies under no difference and as many
at delta, for the design with efficacy stopping only (O'Brien-Fleming-type spending) and with the
non-binding futility rule (delta and the prior q declared), and the naive rule (stop when the fixed
test's p <= alpha at any look) on the same simulated studies. Rates carry their Monte Carlo standard
errors. Figures only; nothing is asserted (the tests check the rates at a smaller scale).
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np

from mbq.stats import sequential as sq
from mbq.stats.power import required_units

RATES = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5)


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--studies", type=int, default=100_000, help="simulated studies per (q, delta, design)")
    ap.add_argument("--looks", type=int, default=5)
    ap.add_argument("--alpha", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only-agree", action="store_true", help="print only the second table (variants that agree)")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    n, L = args.studies, args.looks
    print(f"# {n:,} simulated studies per cell, {L} equally spaced looks, alpha {args.alpha}, seed {args.seed}; "
          f"CPU: {cpu_name()}")
    if not args.only_agree:
        main_table(args, rng, n, L)
    agree_table(args, rng, n)


def agree_table(args, rng, n) -> None:
    """Variants that rarely disagree (discordance below the smallest difference), under paper-sequential's
    design: delta 0.2, prior 0.25, looks 15/30/45/60 pairs. Only futility can decide here."""
    looks = (15, 30, 45, 60)
    design = sq.SequentialDesign(looks, args.alpha, delta=0.2, discordance=0.25)
    print()
    print(f"# no difference, discordance below delta = 0.2 (prior 0.25), looks {list(looks)}")
    head = ("q", "type-I", "futile", "stop look 1/2/3/4", "mean pairs", "s")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for q in (0.0001, 0.02, 0.05, 0.1, 0.15):
        t = time.perf_counter()
        r = sq.simulate(design, q, 0.0, n, rng, naive=False)
        sq.clear_cache()
        print(f"| {q:g} | {r.reject_rate:.4f} ± {r.reject_se:.4f} | {r.futility_rate:.4f} | "
              f"{' / '.join(f'{x:.3f}' for x in r.stop_look_share)} | {r.mean_pairs:.1f} | "
              f"{time.perf_counter() - t:.0f} |", flush=True)


def main_table(args, rng, n, L) -> None:
    head = ("q", "delta", "cap", "design", "type-I", "naive type-I", "power", "fixed power", "futile H0", "futile H1",
            "pairs H0", "pairs H1", "s")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for q in RATES:
        delta = q / 2
        cap = required_units(delta, q, alpha=args.alpha, power=0.8).n_units
        cap = int(math.ceil(cap / L) * L)
        looks = tuple(cap * (i + 1) // L for i in range(L))
        for name, design in (("efficacy", sq.SequentialDesign(looks, args.alpha)),
                             ("+futility", sq.SequentialDesign(looks, args.alpha, delta=delta, discordance=q))):
            t = time.perf_counter()
            h0 = sq.simulate(design, q, 0.0, n, rng)
            sq.clear_cache()
            h1 = sq.simulate(design, q, delta, n, rng, naive=False)
            sq.clear_cache()
            dt = time.perf_counter() - t
            print(f"| {q:.2f} | {delta:.3f} | {cap} | {name} | {h0.reject_rate:.4f} ± {h0.reject_se:.4f} | "
                  f"{h0.naive_reject_rate:.4f} ± {h0.naive_se:.4f} | {h1.reject_rate:.4f} ± {h1.reject_se:.4f} | "
                  f"{h1.fixed_power:.4f} | {h0.futility_rate:.4f} | {h1.futility_rate:.4f} | {h0.mean_pairs:.1f} | {h1.mean_pairs:.1f} | {dt:.0f} |",
                  flush=True)


if __name__ == "__main__":
    main()
