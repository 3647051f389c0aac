"""Success per (variant, budget) with two intervals: over seeds and over episodes (mbq.stats.intervals).

- ci_low / ci_high: run-level, seeds as the unit: Student's t over the seed means with seeds - 1
  degrees of freedom; the Wilson interval over the pooled episodes where every seed has the same rate
  (or there is one seed), so it is never zero-width. Respects a seed clustering (imported training or
  planner seeds); conservative with 2 seeds.
- ep_low / ep_high: episodes as the unit: Wilson over the pooled episodes. Right for mbq's own runs,
  whose seeds only draw the start-goal pairs (every episode has its own planner noise).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mbq.records import RunRecord
from mbq.stats._result import Result
from mbq.stats.intervals import SEED_T, WILSON, check_level, seed_t_interval, wilson_interval
from mbq.stats.units import dedupe_runs, single_source


@dataclass(frozen=True)
class RunLevelCI(Result):
    """Success of one (variant, budget): the mean of the seed rates, and both intervals (module docstring)."""

    variant: str
    variant_hash: str
    budget: str
    n_seeds: int
    n_episodes: int  # total over the seeds
    mean: float  # mean of the seeds' success rates
    sd: float | None  # sd of the seed rates (ddof = 1); None with one seed
    ci_low: float  # over seeds (SEED_T)
    ci_high: float
    size_mib: float | None
    n_successes: int = 0  # over the pooled episodes (rate x episodes, rounded, for run summaries)
    ep_rate: float = float("nan")  # pooled episode success rate
    ep_low: float = float("nan")  # Wilson over the pooled episodes
    ep_high: float = float("nan")
    seeds_agree: bool = False  # every seed had the same rate: ci_* is the Wilson interval
    level: float = 0.95
    ci_method: str = SEED_T
    ep_method: str = WILSON


def run_level_ci(
    seed_successes: Sequence[float], seed_episodes: Sequence[int], level: float = 0.95
) -> tuple[float, float | None, float, float, bool]:
    """(mean, sd, low, high, seeds_agree) of one cell's seeds, (k,) successes and episodes each."""
    s = np.asarray(seed_successes, dtype=np.float64).ravel()
    n = np.asarray(seed_episodes, dtype=np.float64).ravel()
    if s.size == 0:
        raise ValueError("run_level_ci needs at least one run")
    m, lo, hi, agree = seed_t_interval(s, n, level)
    sd = float((s / n).std(ddof=1)) if s.size > 1 else None
    return float(m), sd, float(lo), float(hi), bool(agree)


def run_level_summary(runs: Sequence[RunRecord], *, level: float = 0.95) -> tuple[RunLevelCI, ...]:
    """One RunLevelCI per (variant hash, budget), in first-seen order; duplicates dropped (first wins).

    A run without an episode count (an imported summary that gives none) counts as one episode: its
    rate still enters the seed mean, and the Wilson interval over episodes is then only indicative.
    """
    level = check_level(level)
    single_source(runs)
    kept, _ = dedupe_runs(runs)
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for r in kept:
        groups.setdefault((r.variant_hash, r.budget), []).append(r)
    out = []
    for (h, b), rs in groups.items():
        n = [max(1, int(r.n_episodes)) for r in rs]
        rate_n = [r.success_rate * k for r, k in zip(rs, n)]  # the seed rates exactly as recorded
        s = [int(round(x)) for x in rate_n]
        m, sd, lo, hi, agree = run_level_ci(rate_n, n, level)
        elo, ehi = wilson_interval(sum(s), sum(n), level)
        sizes = [r.size_mib for r in rs if r.size_mib is not None]
        out.append(
            RunLevelCI(
                variant=rs[0].variant,
                variant_hash=h,
                budget=b,
                n_seeds=len(rs),
                n_episodes=int(sum(n)),
                mean=m,
                sd=sd,
                ci_low=lo,
                ci_high=hi,
                size_mib=sizes[0] if sizes else None,
                n_successes=int(sum(s)),
                ep_rate=sum(s) / sum(n),
                ep_low=float(elo),
                ep_high=float(ehi),
                seeds_agree=agree,
                level=level,
            )
        )
    return tuple(out)
