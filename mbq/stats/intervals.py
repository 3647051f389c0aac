"""Confidence intervals with stated coverage, vectorised over studies (numpy arrays in, arrays out).

Three intervals, each for the unit it treats as independent (tests/test_stats_coverage.py draws
thousands of synthetic studies with known rates and checks each one's coverage):

- ``wilson_interval`` -- success over EPISODES: Wilson's score interval for a binomial proportion.
  Right when episodes are independent draws, as in mbq's own runs, where a seed only seeds the
  draw of start-goal pairs (every episode has its own planner noise). Never zero-width. Equal to
  ``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``; written in closed form here
  because the coverage test needs it over thousands of studies at once.
- ``seed_t_interval`` -- run-level success over SEEDS: Student's t over the seed means with
  k - 1 degrees of freedom, for results whose seeds may differ systematically (imported training or
  planner seeds). When every seed has the same rate (sample sd 0, or a single seed) the t-interval
  would have zero width; the Wilson interval over the pooled episodes is used instead (the binomial
  uncertainty that is left when the seeds show no spread). Coverage: 93-96 % with 3-5 seeds, with or
  without a spread between seeds; conservative (96-99.6 %) with 2 seeds, where t has 1 degree of
  freedom.
- ``paired_score_interval`` -- a paired difference of proportions: Tango's (1998) score interval,
  which inverts the score test of delta = P(A only) - P(B only) with the constrained maximum-likelihood
  estimate of P(B only). It keeps its coverage when discordant pairs are few and has width > 0 with
  none (0 of n discordant gives +-z^2 / (n + z^2)), where a percentile bootstrap gives [0, 0].
  Conservative (coverage above 97 %) when the discordance rate is only a few percent.
"""

from __future__ import annotations

import numpy as np
from scipy import stats as sps

from mbq.errors import InputError

# The interval names the tables print (one place, so every table says the same).
WILSON = "Wilson score interval over episodes"
SEED_T = "t over seed means (seeds - 1 df; Wilson over the pooled episodes when all seeds agree)"
PAIRED_SCORE = "Tango score interval over paired units"
PAIRED_BOOT = "percentile bootstrap over paired units"

_BISECT_STEPS = 64  # interval ends to 2**-63 of the unit interval


def check_level(level: float) -> float:
    """The confidence level as a float in (0, 1); InputError otherwise."""
    lv = float(level)
    if not (0 < lv < 1):
        raise InputError(f"the confidence level must lie strictly between 0 and 1, got {level}")
    return lv


def _z(level: float) -> float:
    return float(sps.norm.ppf((1 + check_level(level)) / 2))


def wilson_interval(successes, n, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a proportion, elementwise.

    Args:
        successes: (...) counts; n: (...) trials (> 0; broadcast against successes).
    Returns:
        (low, high) arrays in [0, 1]; NaN where n = 0.
    """
    k = np.asarray(successes, dtype=np.float64)
    m = np.asarray(n, dtype=np.float64)
    z = _z(level)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / m
        den = 1 + z * z / m
        centre = (p + z * z / (2 * m)) / den
        half = z * np.sqrt(p * (1 - p) / m + z * z / (4 * m * m)) / den
    lo, hi = np.clip(centre - half, 0, 1), np.clip(centre + half, 0, 1)
    # at k = 0 (k = n) the lower (upper) end is exactly 0 (1); rounding can leave 1e-17
    lo = np.where(k <= 0, 0.0, lo)
    hi = np.where(k >= m, 1.0, hi)
    return lo, hi


def seed_t_interval(
    seed_successes, seed_n, level: float = 0.95
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run-level interval over seeds: t over the seed means, Wilson over the pooled episodes when they agree.

    Args:
        seed_successes, seed_n: (..., k) successes and episodes of each of k seeds (k >= 1).
    Returns:
        (mean of the seed rates, low, high, used_wilson) arrays of shape (...); used_wilson is True
        where every seed had the same rate (or k = 1) and the Wilson interval stands in.
    """
    s = np.asarray(seed_successes, dtype=np.float64)
    n = np.asarray(seed_n, dtype=np.float64)
    if s.shape != n.shape or s.ndim == 0 or s.shape[-1] == 0:
        raise InputError("seed_t_interval needs matching (..., k) arrays of successes and episodes, k >= 1")
    if np.any(n <= 0):
        raise InputError("every seed needs at least one episode")
    k = s.shape[-1]
    y = s / n
    mean = y.mean(axis=-1)
    wl, wh = wilson_interval(s.sum(axis=-1), n.sum(axis=-1), level)
    if k < 2:
        return mean, wl, wh, np.ones(mean.shape, dtype=bool)
    sd = y.std(axis=-1, ddof=1)
    half = sps.t.ppf((1 + check_level(level)) / 2, k - 1) * sd / np.sqrt(k)
    agree = np.ptp(y, axis=-1) == 0
    lo = np.where(agree, wl, np.clip(mean - half, 0, 1))
    hi = np.where(agree, wh, np.clip(mean + half, 0, 1))
    return mean, lo, hi, agree


def _tango_z(b, c, n, d):
    """Tango's score statistic at delta = d for b A-only and c B-only of n pairs (arrays)."""
    a2 = 2 * n
    bq = -b - c + (2 * n - b + c) * d
    cq = -c * d * (1 - d)
    p21 = (-bq + np.sqrt(np.maximum(bq * bq - 4 * a2 * cq, 0.0))) / (2 * a2)
    var = n * (2 * p21 + d - d * d)
    with np.errstate(invalid="ignore", divide="ignore"):
        zz = (b - c - n * d) / np.sqrt(var)
    # var = 0 only where the numerator is 0 too (d at the observed edge): the statistic is 0 there
    return np.where(var > 0, zz, 0.0)


def paired_score_interval(a_only, b_only, n, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Tango's score interval of delta = P(A only) - P(B only) from paired 0/1 outcomes, elementwise.

    Args:
        a_only, b_only: (...) discordant counts; n: (...) paired units (> 0).
    Returns:
        (low, high) arrays in [-1, 1], found by bisection on the score statistic, which falls
        monotonically in delta; NaN where n = 0.
    """
    b = np.asarray(a_only, dtype=np.float64)
    c = np.asarray(b_only, dtype=np.float64)
    m = np.asarray(n, dtype=np.float64)
    b, c, m = np.broadcast_arrays(b, c, m)
    z = _z(level)
    ok = m > 0
    mm = np.where(ok, m, 1.0)
    est = (b - c) / mm

    def solve(lo, hi, target):
        # the root of z(d) = target between lo and hi, z decreasing in d
        for _ in range(_BISECT_STEPS):
            mid = (lo + hi) / 2
            above = _tango_z(b, c, mm, mid) > target
            lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
        return (lo + hi) / 2

    low = solve(np.full(est.shape, -1.0), est.copy(), z)
    high = solve(est.copy(), np.full(est.shape, 1.0), -z)
    return np.where(ok, low, np.nan), np.where(ok, high, np.nan)


__all__ = [
    "PAIRED_BOOT",
    "PAIRED_SCORE",
    "SEED_T",
    "WILSON",
    "check_level",
    "paired_score_interval",
    "seed_t_interval",
    "wilson_interval",
]
