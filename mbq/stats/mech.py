"""Mechanistic check: does run-level success fall as run-level divergence grows?

Spearman rho between run-level success and each run-level divergence signal over (variant, budget,
seed) points, with a percentile bootstrap CI over points. Identical configurations count once: points
are keyed by (variant content hash, budget, seed) and the duplicate rule of mbq.stats.units applies.
Points where a signal is missing are left out of that signal's correlation only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from mbq.errors import InputError
from mbq.records import RunRecord
from mbq.stats._result import Result
from mbq.stats.paired import DEFAULT_LEVEL, DEFAULT_RESAMPLES, DEFAULT_SEED, _check_boot_args
from mbq.stats.units import dedupe_runs, single_source

# Signal name -> how to read it from a RunRecord. "final_dist" is the run's mean final state distance.
MECH_SIGNALS = ("final_dist", "div_visual_emb", "div_proprio_emb")

_CHUNK_ELEMS = 4_000_000


def run_signal(r: RunRecord, name: str) -> float | None:
    """The value of a mechanistic signal for a run, or None when it is missing or not finite."""
    v = r.mean_final_dist if name == "final_dist" else r.signals.get(name)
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


@dataclass(frozen=True)
class MechRow(Result):
    """Spearman rho between run-level success and one signal."""

    signal: str
    n_points: int
    rho: float | None  # None when undefined (fewer than 2 points, or a constant column)
    p_value: float | None  # scipy.stats.spearmanr's two-sided p
    ci_low: float | None
    ci_high: float | None
    n_resamples_undefined: int  # bootstrap resamples with a constant column (left out of the CI)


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
    *,
    signals: Sequence[str] = MECH_SIGNALS,
    budgets: Sequence[str] | None = None,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> MechResult:
    """Spearman rho (success_rate vs signal) over run-level points, per signal, with bootstrap CIs.

    budgets None uses every budget present. One point per (variant hash, budget, seed); first wins.
    """
    _check_boot_args(n_resamples, level)
    sel = list(runs) if budgets is None else [r for r in runs if r.budget in set(budgets)]
    single_source(sel)
    kept, dedup = dedupe_runs(sel)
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
        rows.append(MechRow(s, n, rho, p, lo, hi, undefined))
    if not kept:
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
