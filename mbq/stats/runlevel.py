"""Run-level success with a normal-approximation CI over seeds, for plots (frontier, ladders, curves)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mbq.records import RunRecord
from mbq.stats._result import Result
from mbq.stats.units import dedupe_runs, single_source


@dataclass(frozen=True)
class RunLevelCI(Result):
    """mean +- 1.96 sd / sqrt(n_seeds) over run-level success, clipped to [0, 1]; sd with ddof = 1.

    With a single seed sd is undefined (None) and the interval collapses to the mean.
    """

    variant: str
    variant_hash: str
    budget: str
    n_seeds: int
    n_episodes: int  # total over the seeds
    mean: float
    sd: float | None
    ci_low: float
    ci_high: float
    size_mib: float | None


def run_level_ci(success_rates: Sequence[float]) -> tuple[float, float | None, float, float]:
    """(mean, sd, low, high) of run-level success rates (n_seeds,), CI clipped to [0, 1]."""
    x = np.asarray(success_rates, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("run_level_ci needs at least one run")
    m = float(x.mean())
    if x.size < 2:
        return m, None, m, m
    sd = float(x.std(ddof=1))
    h = 1.96 * sd / np.sqrt(x.size)
    return m, sd, float(max(0.0, m - h)), float(min(1.0, m + h))


def run_level_summary(runs: Sequence[RunRecord]) -> tuple[RunLevelCI, ...]:
    """One RunLevelCI per (variant hash, budget), in first-seen order; duplicates dropped (first wins)."""
    single_source(runs)
    kept, _ = dedupe_runs(runs)
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for r in kept:
        groups.setdefault((r.variant_hash, r.budget), []).append(r)
    out = []
    for (h, b), rs in groups.items():
        m, sd, lo, hi = run_level_ci([r.success_rate for r in rs])
        sizes = [r.size_mib for r in rs if r.size_mib is not None]
        out.append(
            RunLevelCI(
                variant=rs[0].variant,
                variant_hash=h,
                budget=b,
                n_seeds=len(rs),
                n_episodes=int(sum(r.n_episodes for r in rs)),
                mean=m,
                sd=sd,
                ci_low=lo,
                ci_high=hi,
                size_mib=sizes[0] if sizes else None,
            )
        )
    return tuple(out)
