"""Paired comparison of two variants on shared units: delta, score and bootstrap CIs, exact sign test.

Definitions (study protocol, Statistics):
- d_u = y_A(u) - y_B(u) in {-1, 0, 1}; delta = mean(d).
- CI (ci_low, ci_high): Tango's score interval for a paired difference of proportions
  (mbq.stats.intervals.paired_score_interval). It keeps its coverage when discordant pairs are few
  and is never zero-width; with none of 30 pairs discordant it is [-0.11, +0.11].
- Bootstrap CI beside it (boot_low, boot_high): percentile bootstrap over units: resample n units with replacement `n_resamples` times from
  ``np.random.default_rng(seed)``, take the (1-level)/2 and (1+level)/2 quantiles (numpy's default
  linear interpolation) of the resampled means. All-zero d gives exactly [0, 0], which is why it is
  not the headline interval.
- Sign test: two-sided exact binomial test (p = 0.5) on the discordant pairs (A-only vs B-only wins),
  i.e. the exact McNemar test, via scipy.stats.binomtest; p = 1 when there is no discordant pair.

The generator is created from the recorded seed inside each call, so every reported CI can be
reproduced from its own (data, seed, n_resamples) alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from mbq.errors import InputError
from mbq.records import EpisodeRecord, VariantInfo
from mbq.stats._result import Result
from mbq.stats.intervals import PAIRED_SCORE, check_level, paired_score_interval
from mbq.stats.units import POOLED, budgets_of, mixed_rules, paired_units

DEFAULT_RESAMPLES = 4000
DEFAULT_SEED = 0
DEFAULT_LEVEL = 0.95

# Resampled index matrices are built in chunks of at most this many elements to bound memory.
_CHUNK_ELEMS = 4_000_000


def bootstrap_mean_ci(
    values: np.ndarray, *, seed: int = DEFAULT_SEED, n_resamples: int = DEFAULT_RESAMPLES, level: float = DEFAULT_LEVEL
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of `values` (n,), resampling elements with replacement.

    Returns (low, high); (nan, nan) for n = 0. Reproducible: uses np.random.default_rng(seed).
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    _check_boot_args(n_resamples, level)
    n = x.size
    if n == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = np.empty(n_resamples, dtype=np.float64)
    rows = max(1, _CHUNK_ELEMS // n)
    for start in range(0, n_resamples, rows):
        stop = min(n_resamples, start + rows)
        idx = rng.integers(0, n, size=(stop - start, n))
        means[start:stop] = x[idx].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _check_boot_args(n_resamples: int, level: float) -> None:
    if int(n_resamples) < 1:
        raise InputError(f"the number of bootstrap resamples must be at least 1, got {n_resamples}")
    check_level(level)


def sign_test_p(n_a_only: int, n_b_only: int) -> float:
    """Two-sided exact sign test p value on the discordant pairs (scipy.stats.binomtest, p = 0.5).

    Returns 1.0 when there is no discordant pair.
    """
    k, m = int(n_a_only), int(n_b_only)
    if k < 0 or m < 0:
        raise InputError("discordant counts must be non-negative")
    if k + m == 0:
        return 1.0
    return float(sps.binomtest(k, k + m, 0.5, alternative="two-sided").pvalue)


@dataclass(frozen=True)
class PairedStats(Result):
    """Paired statistics of two aligned 0/1 outcome vectors (no labels)."""

    n_units: int
    success_a: float | None  # mean of y_A; None when n_units = 0
    success_b: float | None
    delta: float | None  # mean(y_A - y_B)
    ci_low: float | None  # score interval (ci_method); None when n_units = 0
    ci_high: float | None
    p_sign: float  # exact two-sided sign test; 1.0 with no discordant pair
    a_only: int  # A succeeds, B fails
    b_only: int
    both: int
    neither: int
    level: float
    n_resamples: int
    seed: int
    boot_low: float | None = None  # percentile bootstrap over units, beside the score interval; None where it
    boot_high: float | None = None  # would have zero width (no discordant pair): the score interval stands
    ci_method: str = PAIRED_SCORE


def paired_delta(
    y_a: np.ndarray,
    y_b: np.ndarray,
    *,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> PairedStats:
    """Paired delta, score and bootstrap CIs, sign test and matchup counts for outcomes y_a, y_b: (n,) in {0, 1}.

    Unit u of y_a must be the same unit as u of y_b. n = 0 gives None for every mean/CI and p = 1.
    """
    a = np.asarray(y_a).ravel()
    b = np.asarray(y_b).ravel()
    if a.shape != b.shape:
        raise InputError(f"paired outcomes must have the same length, got {a.size} and {b.size}")
    if a.size and not (np.isin(a, (0, 1)).all() and np.isin(b, (0, 1)).all()):
        raise InputError("paired outcomes must be 0/1 (success)")
    _check_boot_args(n_resamples, level)
    a = a.astype(np.int64)
    b = b.astype(np.int64)
    n = int(a.size)
    a_only = int(np.sum((a == 1) & (b == 0)))
    b_only = int(np.sum((a == 0) & (b == 1)))
    both = int(np.sum((a == 1) & (b == 1)))
    neither = int(np.sum((a == 0) & (b == 0)))
    p = sign_test_p(a_only, b_only)
    if n == 0:
        return PairedStats(0, None, None, None, None, None, p, 0, 0, 0, 0, level, int(n_resamples), int(seed))
    d = (a - b).astype(np.float64)
    lo = hi = None  # every resample of an all-zero vector has mean exactly 0: no bootstrap interval then
    if d.any():
        lo, hi = bootstrap_mean_ci(d, seed=seed, n_resamples=n_resamples, level=level)
        if lo == hi:  # a zero-width interval (e.g. every unit discordant one way) claims a certainty it lacks
            lo = hi = None
    s_lo, s_hi = paired_score_interval(a_only, b_only, n, level)
    return PairedStats(
        n_units=n,
        success_a=float(a.mean()),
        success_b=float(b.mean()),
        delta=float(d.mean()),
        ci_low=float(s_lo),
        ci_high=float(s_hi),
        p_sign=p,
        a_only=a_only,
        b_only=b_only,
        both=both,
        neither=neither,
        level=level,
        n_resamples=int(n_resamples),
        seed=int(seed),
        boot_low=lo,
        boot_high=hi,
    )


@dataclass(frozen=True)
class PairedResult(Result):
    """A labelled paired comparison within one budget (or pooled over budgets)."""

    variant_a: str
    variant_b: str
    hash_a: str
    hash_b: str
    budget: str  # budget name, or "pooled" (unit = (budget, seed, episode))
    stats: PairedStats
    n_unpaired_a: int  # units only A has (left out of the comparison)
    n_unpaired_b: int
    n_duplicates_dropped: int  # by the duplicate rule of mbq.stats.units


@dataclass(frozen=True)
class PairedComparison(Result):
    """Per-budget results, then the pooled one."""

    variant_a: str
    variant_b: str
    per_budget: tuple[PairedResult, ...]
    pooled: PairedResult | None  # None when a single budget was asked for

    @property
    def results(self) -> tuple[PairedResult, ...]:
        return self.per_budget + ((self.pooled,) if self.pooled is not None else ())


def paired_result(
    episodes: Sequence[EpisodeRecord],
    a: VariantInfo,
    b: VariantInfo,
    budget: str | None,
    *,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> PairedResult:
    """Compare variants a and b on their shared units within `budget` (None = pooled over all budgets)."""
    pu = paired_units(episodes, a.content_hash, b.content_hash, budget)
    st = paired_delta(pu.y_a, pu.y_b, seed=seed, n_resamples=n_resamples, level=level)
    return PairedResult(
        variant_a=a.name,
        variant_b=b.name,
        hash_a=a.content_hash,
        hash_b=b.content_hash,
        budget=pu.budget,
        stats=st,
        n_unpaired_a=pu.n_only_a,
        n_unpaired_b=pu.n_only_b,
        n_duplicates_dropped=pu.dedup.n_dropped,
    )


def compare_paired(
    episodes: Sequence[EpisodeRecord],
    a: VariantInfo,
    b: VariantInfo,
    *,
    budgets: Sequence[str] | None = None,
    pooled: bool = True,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> PairedComparison:
    """Paired comparison per budget (default: every budget where both variants have results) and pooled.

    The pooled result uses the units of the listed budgets only (unit = (budget, seed, episode)); it is
    None when those budgets judge success under different rules (`EpisodeRecord.rules`): such
    episodes are never pooled.
    """
    if budgets is None:
        ba = set(budgets_of(episodes, [a.content_hash]))
        bb = set(budgets_of(episodes, [b.content_hash]))
        budgets = sorted(ba & bb)
    per = tuple(
        paired_result(episodes, a, b, bud, seed=seed, n_resamples=n_resamples, level=level) for bud in budgets
    )
    pooled_res = None
    wanted = set(budgets)
    sub = [r for r in episodes if r.budget in wanted and r.variant_hash in (a.content_hash, b.content_hash)]
    if pooled and mixed_rules(sub) is None:
        pooled_res = paired_result(sub, a, b, None, seed=seed, n_resamples=n_resamples, level=level)
    return PairedComparison(a.name, b.name, per, pooled_res)


# --------------------------------------------------------------------------------------------------
# Matchups (the strict replication's contingency table)


@dataclass(frozen=True)
class MatchupRow(Result):
    """Contingency counts of one budget (or pooled)."""

    budget: str
    n_units: int
    a_only: int
    b_only: int
    both: int
    neither: int
    p_sign: float


@dataclass(frozen=True)
class MatchupTable(Result):
    variant_a: str
    variant_b: str
    hash_a: str
    hash_b: str
    rows: tuple[MatchupRow, ...]  # per budget, then "pooled"


def matchups(
    episodes: Sequence[EpisodeRecord], a: VariantInfo, b: VariantInfo, *, budgets: Sequence[str] | None = None
) -> MatchupTable:
    """A-only wins, B-only wins, both succeed, both fail, per budget and pooled (no bootstrap).

    No pooled row when the budgets judge success under different rules (they are never pooled).
    """
    if budgets is None:
        budgets = sorted(set(budgets_of(episodes, [a.content_hash])) & set(budgets_of(episodes, [b.content_hash])))
    wanted = set(budgets)
    sub = [r for r in episodes if r.budget in wanted]
    rows = []
    mixed = mixed_rules([r for r in sub if r.variant_hash in (a.content_hash, b.content_hash)])
    for bud in (*budgets, *(() if mixed else (None,))):
        pu = paired_units(sub, a.content_hash, b.content_hash, bud)
        ya, yb = pu.y_a.astype(bool), pu.y_b.astype(bool)
        a_only, b_only = int(np.sum(ya & ~yb)), int(np.sum(~ya & yb))
        rows.append(
            MatchupRow(pu.budget, pu.n, a_only, b_only, int(np.sum(ya & yb)), int(np.sum(~ya & ~yb)), sign_test_p(a_only, b_only))
        )
    return MatchupTable(a.name, b.name, a.content_hash, b.content_hash, tuple(rows))


__all__ = [
    "DEFAULT_LEVEL",
    "DEFAULT_RESAMPLES",
    "DEFAULT_SEED",
    "POOLED",
    "MatchupRow",
    "MatchupTable",
    "PairedComparison",
    "PairedResult",
    "PairedStats",
    "bootstrap_mean_ci",
    "compare_paired",
    "matchups",
    "paired_delta",
    "paired_result",
    "sign_test_p",
]
