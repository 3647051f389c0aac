"""Pareto logic and the data behind the success-vs-size frontier.

A variant is on the frontier of a budget when no other variant of that budget is at least as small
and at least as successful, and strictly better in one of the two. Sizes use the paper's idealised
packed-size convention (mbq.records.VariantInfo.size_mib); the real bytes on disk are carried along
for the table only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Sequence


def pareto_flags(sizes: Sequence[float | None], scores: Sequence[float | None]) -> list[bool]:
    """Non-dominated flags for points where smaller size and higher score are better.

    Args:
        sizes: (N,) sizes; None or NaN marks a point without a size, which is never on the frontier
            (and does not dominate anything) because it cannot be placed on the size axis.
        scores: (N,) scores (success rates); None/NaN handled like sizes.

    Returns:
        (N,) list of bools. Identical points do not dominate each other, so both are flagged.
    """
    if len(sizes) != len(scores):
        raise ValueError(f"sizes and scores differ in length: {len(sizes)} != {len(scores)}")
    ok = [_finite(s) and _finite(y) for s, y in zip(sizes, scores)]
    flags = []
    for i, (si, yi) in enumerate(zip(sizes, scores)):
        if not ok[i]:
            flags.append(False)
            continue
        dominated = any(
            ok[j] and sizes[j] <= si and scores[j] >= yi and (sizes[j] < si or scores[j] > yi)
            for j in range(len(sizes))
            if j != i
        )
        flags.append(not dominated)
    return flags


def frontier_order(sizes: Sequence[float], scores: Sequence[float], flags: Sequence[bool]) -> list[int]:
    """Indices of the flagged points sorted by size (then score), the order in which to join them."""
    idx = [i for i, f in enumerate(flags) if f]
    return sorted(idx, key=lambda i: (sizes[i], scores[i]))


def _finite(x) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


@dataclass(frozen=True)
class FrontierPoint:
    """One (variant, budget) point of the frontier.

    success is the mean of run-level success over seeds; ci_low/ci_high the run-level interval over
    seeds and ep_low/ep_high the Wilson interval over the pooled episodes, as mbq.stats.run_level_summary
    computes them (mbq.stats.intervals says which is which and why).
    """

    variant: str
    variant_hash: str
    family: str
    budget: str
    size_mib: float | None
    disk_bytes: int | None
    success: float
    ci_low: float
    ci_high: float
    n_seeds: int
    pareto: bool = False
    n_episodes: int = 0
    n_successes: int = 0
    ep_low: float = float("nan")
    ep_high: float = float("nan")
    seeds_agree: bool = False
    level: float = 0.95
    encoder_bits: int | None = None
    predictor_bits: int | None = None
    retention_pct: int | None = None
    retention_order: str | None = None

    def bar(self, interval: str = "episodes") -> tuple[float, float]:
        """The success interval a figure draws: "episodes" (Wilson) or "seeds" (t over seed means)."""
        if interval == "seeds" or not (math.isfinite(self.ep_low) and math.isfinite(self.ep_high)):
            return self.ci_low, self.ci_high
        return self.ep_low, self.ep_high

    @property
    def disk_mib(self) -> float | None:
        """Real artifact size in MiB, when the artifact was written."""
        return None if self.disk_bytes is None else self.disk_bytes / 2**20

    def to_dict(self) -> dict:
        d = asdict(self)
        d["disk_mib"] = self.disk_mib
        return d
