"""Difficulty-conditioned success: episodes binned by start-goal distance quantiles.

Edges are computed once per budget on the union of the compared variants' units (each unit's
distance counted once, however many variants have it), so every variant is binned with the same
edges. With quantiles q_1 < ... < q_{k-1} (numpy's default linear interpolation), a unit with
distance x falls in bin i = number of inner edges strictly below x, i.e. bins are (q_{i-1}, q_i],
the first bin closed at the minimum. The protocol's default is tertiles at bA and halves at bB.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mbq.errors import InputError
from mbq.records import EpisodeRecord, VariantInfo
from mbq.stats._result import Result
from mbq.stats.intervals import wilson_interval
from mbq.stats.units import budgets_of, dedupe_episodes, outcomes_by_unit, single_source

# Protocol defaults (tertiles at bA, halves at bB); any other budget gets tertiles.
DEFAULT_BINS = {"bA": 3, "bB": 2}


def default_n_bins(budget: str) -> int:
    """The protocol's number of bins for a budget: 3 at bA, 2 at bB, 3 otherwise."""
    return DEFAULT_BINS.get(budget, 3)


def quantile_edges(distances: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin edges (n_bins + 1,) = [min, inner quantiles..., max] of distances (n,)."""
    x = np.asarray(distances, dtype=np.float64).ravel()
    if n_bins < 1:
        raise InputError(f"the number of bins must be at least 1, got {n_bins}")
    if x.size == 0:
        raise InputError("no units to bin")
    return np.quantile(x, np.linspace(0.0, 1.0, n_bins + 1))


def assign_bins(distances: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin index (n,) int in [0, len(edges) - 2] of each distance, bins (e_{i}, e_{i+1}], first closed."""
    inner = np.asarray(edges, dtype=np.float64)[1:-1]
    return np.searchsorted(inner, np.asarray(distances, dtype=np.float64), side="left").astype(np.int64)


@dataclass(frozen=True)
class BinCell(Result):
    """Success of one variant in one bin."""

    variant: str
    variant_hash: str
    bin: int
    n: int
    successes: int
    success: float | None  # None when the variant has no unit in the bin
    ci_low: float | None = None  # Wilson over the bin's episodes (mbq.stats.intervals)
    ci_high: float | None = None


@dataclass(frozen=True)
class BinsResult(Result):
    """Difficulty bins of one budget."""

    budget: str
    n_bins: int
    edges: tuple[float, ...]  # n_bins + 1 values
    n_units: int  # units in the union the edges were computed on
    units_per_bin: tuple[int, ...]
    cells: tuple[BinCell, ...]  # variant-major, bin-minor


def difficulty_bins(
    episodes: Sequence[EpisodeRecord],
    variants: Sequence[VariantInfo],
    budget: str,
    n_bins: int | None = None,
    level: float = 0.95,
) -> BinsResult:
    """Success per variant per start-goal distance quantile bin within one budget, with Wilson CIs.

    n_bins None uses the protocol default for the budget. Duplicates are dropped first.
    """
    if not variants:
        raise InputError("difficulty bins need at least one variant")
    k = default_n_bins(budget) if n_bins is None else int(n_bins)
    single_source(episodes)
    kept, _ = dedupe_episodes(episodes)
    per_var = [outcomes_by_unit(kept, v.content_hash, budget) for v in variants]
    dist: dict[tuple, float] = {}
    for m in per_var:
        for key, r in m.items():
            dist.setdefault(key, float(r.init_dist))  # first variant listed supplies a shared unit's distance
    if not dist:
        raise InputError(f"none of the variants has results at budget {budget!r}")
    keys = sorted(dist)
    d = np.array([dist[u] for u in keys])
    edges = quantile_edges(d, k)
    b_of = dict(zip(keys, assign_bins(d, edges).tolist()))
    units_per_bin = tuple(int(np.sum(np.array(list(b_of.values())) == i)) for i in range(k))
    cells = []
    for v, m in zip(variants, per_var):
        for i in range(k):
            ys = [int(bool(r.success)) for key, r in m.items() if b_of[key] == i]
            lo = hi = None
            if ys:
                lo, hi = (float(x) for x in wilson_interval(sum(ys), len(ys), level))
            cells.append(
                BinCell(v.name, v.content_hash, i, len(ys), int(sum(ys)), float(np.mean(ys)) if ys else None, lo, hi)
            )
    return BinsResult(budget, k, tuple(float(e) for e in edges), len(keys), units_per_bin, tuple(cells))


def difficulty_bins_all(
    episodes: Sequence[EpisodeRecord],
    variants: Sequence[VariantInfo],
    budgets: Sequence[str] | None = None,
    n_bins: int | None = None,
    level: float = 0.95,
) -> tuple[BinsResult, ...]:
    """difficulty_bins for each budget (default: every budget where any of the variants has results)."""
    if budgets is None:
        budgets = budgets_of(episodes, [v.content_hash for v in variants])
    return tuple(difficulty_bins(episodes, variants, b, n_bins, level) for b in budgets)
