"""Mechanistic check: does success fall as divergence grows?

Two levels, per signal:
- run level: Spearman rho between run-level success and the run-level signal over (variant, budget,
  seed) points, with a percentile bootstrap CI over points. Identical configurations count once:
  points are keyed by (variant content hash, budget, seed) and the duplicate rule of mbq.stats.units
  applies. These points are not independent (runs of one seed share their goals), so the CI is
  only indicative.
- episode level (when episodes are given): Spearman rho between episode success (0/1) and the
  episode's signal over every episode, with a CLUSTER bootstrap over seeds: whole seeds are
  resampled with replacement (all variants' and budgets' episodes of a drawn seed come along), so
  episodes that share a seed's goals are never treated as independent. With few seeds the cluster
  bootstrap has few distinct resamples; n_clusters says how many there were.

Signals that DEFINE success are marked definitional: success is final_dist < the success radius, so
its correlation with success is guaranteed, not evidence of a mechanism. Figures leave them out.
Points where a signal is missing are left out of that signal's correlation only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from mbq.errors import InputError
from mbq.records import EpisodeRecord, RunRecord
from mbq.stats._result import Result
from mbq.stats.paired import DEFAULT_LEVEL, DEFAULT_RESAMPLES, DEFAULT_SEED, _check_boot_args
from mbq.stats.units import dedupe_episodes, dedupe_runs, single_source

# Signal name -> how to read it from a RunRecord. "final_dist" is the run's mean final state distance.
MECH_SIGNALS = ("final_dist", "div_visual_emb", "div_proprio_emb")
# Signals from which success is computed (success = final_dist < radius): correlating them with success
# is circular.
DEFINITIONAL = frozenset({"final_dist"})

_CHUNK_ELEMS = 4_000_000


def run_signal(r: RunRecord, name: str) -> float | None:
    """The value of a mechanistic signal for a run, or None when it is missing or not finite."""
    v = r.mean_final_dist if name == "final_dist" else r.signals.get(name)
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def episode_signal(r: EpisodeRecord, name: str) -> float | None:
    """The value of a signal for one episode, or None when it is missing or not finite."""
    v = r.final_dist if name == "final_dist" else r.signals.get(name)
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def _rank_rows(x: np.ndarray) -> np.ndarray:
    """Average ranks along the last axis (ties share their mean rank), (m, n) -> (m, n)."""
    return sps.rankdata(x, axis=-1, method="average")


def _pearson_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Pearson correlation of (m, n) arrays; NaN where a row is constant."""
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (a * b).sum(axis=1) / den
    r[den == 0] = np.nan
    return r


def spearman_bootstrap_ci(
    x: np.ndarray,
    y: np.ndarray,
    *,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> tuple[float, float, int]:
    """Percentile bootstrap CI of Spearman's rho of paired points x, y: (n,).

    Resamples points with replacement from np.random.default_rng(seed). Resamples in which x or y is
    constant have no rho and are left out. Returns (low, high, n_undefined); (nan, nan, n) if none is defined.
    """
    _check_boot_args(n_resamples, level)
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    n = x.size
    if n < 2:
        return float("nan"), float("nan"), int(n_resamples)
    rng = np.random.default_rng(seed)
    rhos = np.empty(n_resamples)
    rows = max(1, _CHUNK_ELEMS // n)
    for start in range(0, n_resamples, rows):
        stop = min(n_resamples, start + rows)
        idx = rng.integers(0, n, size=(stop - start, n))
        rhos[start:stop] = _pearson_rows(_rank_rows(x[idx]), _rank_rows(y[idx]))
    ok = rhos[np.isfinite(rhos)]
    undefined = int(n_resamples - ok.size)
    if ok.size == 0:
        return float("nan"), float("nan"), undefined
    lo, hi = np.quantile(ok, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi), undefined


MIN_CLUSTERS = 4
"""Fewest clusters a cluster bootstrap is run over. k whole clusters drawn with replacement give at most
C(2k - 1, k) distinct resamples (3 for two seeds, 10 for three, 35 for four): below four, the percentile
interval is a handful of resample values, often with the estimate on its edge, and is not reported."""


def spearman_cluster_ci(
    x: np.ndarray,
    y: np.ndarray,
    clusters: np.ndarray,
    *,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> tuple[float, float, int, int]:
    """Percentile cluster-bootstrap CI of Spearman's rho of points x, y: (n,) grouped by clusters: (n,).

    Each resample draws as many clusters as there are, with replacement, from np.random.default_rng(seed),
    and takes every point of each drawn cluster. Resamples with a constant x or y are left out.
    Returns (low, high, n_undefined, n_clusters); (nan, nan, ., k) with fewer than MIN_CLUSTERS clusters.
    """
    _check_boot_args(n_resamples, level)
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    keys, inv = np.unique(np.asarray(clusters), return_inverse=True)
    k = keys.size
    if k < MIN_CLUSTERS:
        return float("nan"), float("nan"), int(n_resamples), int(k)
    members = [np.flatnonzero(inv == c) for c in range(k)]
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, k, size=(n_resamples, k))
    rhos = np.empty(n_resamples)
    for i, d in enumerate(draws):
        idx = np.concatenate([members[c] for c in d])
        xs, ys = x[idx], y[idx]
        if np.ptp(xs) == 0 or np.ptp(ys) == 0:
            rhos[i] = np.nan
            continue
        rhos[i] = _pearson_rows(_rank_rows(xs[None]), _rank_rows(ys[None]))[0]
    ok = rhos[np.isfinite(rhos)]
    undefined = int(n_resamples - ok.size)
    if ok.size == 0:
        return float("nan"), float("nan"), undefined, int(k)
    lo, hi = np.quantile(ok, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi), undefined, int(k)


@dataclass(frozen=True)
class MechRow(Result):
    """Spearman rho between success and one signal: run level, and episode level when episodes were given."""

    signal: str
    n_points: int
    rho: float | None  # None when undefined (fewer than 2 points, or a constant column)
    p_value: float | None  # scipy.stats.spearmanr's two-sided p
    ci_low: float | None
    ci_high: float | None
    n_resamples_undefined: int  # bootstrap resamples with a constant column (left out of the CI)
    definitional: bool = False  # the signal defines success (DEFINITIONAL): the correlation is circular
    n_episodes: int = 0  # episode level: episodes with the signal
    n_clusters: int = 0  # seeds the cluster bootstrap resampled
    ep_rho: float | None = None
    ep_ci_low: float | None = None  # cluster bootstrap over seeds
    ep_ci_high: float | None = None


@dataclass(frozen=True)
class MechResult(Result):
    budgets: tuple[str, ...]  # budgets whose runs are included
    n_points: int  # distinct (variant hash, budget, seed) points
    n_duplicates_dropped: int
    rows: tuple[MechRow, ...]
    level: float
    n_resamples: int
    seed: int


def mechanistic(
    runs: Sequence[RunRecord],
    episodes: Sequence[EpisodeRecord] = (),
    *,
    signals: Sequence[str] = MECH_SIGNALS,
    budgets: Sequence[str] | None = None,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> MechResult:
    """Spearman rho (success vs signal) per signal: over run-level points, and over episodes if given.

    budgets None uses every budget present. One point per (variant hash, budget, seed); first wins.
    Episodes are deduplicated by the same rule; their CI is a cluster bootstrap over seeds.
    """
    _check_boot_args(n_resamples, level)
    sel = list(runs) if budgets is None else [r for r in runs if r.budget in set(budgets)]
    single_source(sel)
    kept, dedup = dedupe_runs(sel)
    eps = list(episodes) if budgets is None else [r for r in episodes if r.budget in set(budgets)]
    single_source(eps)
    eps, _ = dedupe_episodes(eps)
    rows = []
    for s in signals:
        pts = [(float(r.success_rate), run_signal(r, s)) for r in kept]
        pts = [(a, b) for a, b in pts if b is not None and np.isfinite(a)]
        n = len(pts)
        rho = p = lo = hi = None
        undefined = 0
        if n >= 2:
            x = np.array([a for a, _ in pts])
            y = np.array([b for _, b in pts])
            if np.ptp(x) > 0 and np.ptp(y) > 0:
                res = sps.spearmanr(x, y)
                rho, p = float(res.statistic), float(res.pvalue)
                lo, hi, undefined = spearman_bootstrap_ci(x, y, seed=seed, n_resamples=n_resamples, level=level)
        ep = [(float(bool(r.success)), episode_signal(r, s), int(r.seed)) for r in eps]
        ep = [t for t in ep if t[1] is not None]
        e_rho = e_lo = e_hi = None
        n_cl = len({t[2] for t in ep})
        if len(ep) >= 2:
            ex = np.array([t[0] for t in ep])
            ey = np.array([t[1] for t in ep])
            if np.ptp(ex) > 0 and np.ptp(ey) > 0:
                e_rho = float(sps.spearmanr(ex, ey).statistic)
                lo_, hi_, _, n_cl = spearman_cluster_ci(ex, ey, np.array([t[2] for t in ep]), seed=seed,
                                                        n_resamples=n_resamples, level=level)
                e_lo, e_hi = (None, None) if not np.isfinite(lo_) else (lo_, hi_)
        rows.append(MechRow(s, n, rho, p, lo, hi, undefined, s in DEFINITIONAL, len(ep), n_cl, e_rho, e_lo, e_hi))
    if not kept and not eps:
        raise InputError("no run-level results to correlate (import a summary/mechanistic file or plan runs first)")
    return MechResult(
        budgets=tuple(sorted({r.budget for r in kept})),
        n_points=len(kept),
        n_duplicates_dropped=dedup.n_dropped,
        rows=tuple(rows),
        level=level,
        n_resamples=int(n_resamples),
        seed=int(seed),
    )
