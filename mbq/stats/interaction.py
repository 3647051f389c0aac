"""Does a variant's success drop differ between two planners? A paired difference of paired differences.

Definitions: on the units u (start-goal pairs: (seed, episode)) planned by all four cells, the drop under
planner P is y_base,P(u) - y_var,P(u) in {-1, 0, 1}; the interaction of planners A and B is
d_u = drop_B(u) - drop_A(u) in {-2, ..., 2}, and its estimate is mean(d) = drop_B - drop_A (positive:
the variant loses more success under B than under A). Interval: percentile bootstrap over units
(`mbq.stats.paired.bootstrap_mean_ci`, reproducible from the seed); all-zero d gives [0, 0], so the
report shows the number of units with d != 0 beside it. tests/test_planner_axis.py checks its coverage
by simulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbq.errors import InputError
from mbq.stats._result import Result
from mbq.stats.paired import DEFAULT_LEVEL, DEFAULT_RESAMPLES, DEFAULT_SEED, bootstrap_mean_ci


@dataclass(frozen=True)
class InteractionResult(Result):
    """drop_a, drop_b: mean success drops (baseline - variant) under planners A and B on the shared units;
    diff = drop_b - drop_a with its bootstrap interval; n_units: shared units; n_nonzero: units with d != 0."""

    n_units: int
    drop_a: float | None
    drop_b: float | None
    diff: float | None
    ci_low: float | None
    ci_high: float | None
    n_nonzero: int
    level: float
    method: str = "percentile bootstrap over units"


def drop_interaction(
    base_a: np.ndarray,
    var_a: np.ndarray,
    base_b: np.ndarray,
    var_b: np.ndarray,
    *,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> InteractionResult:
    """The interaction of four aligned 0/1 outcome vectors (n,): unit u of each is the same start-goal pair.

    base_a, var_a: the baseline's and the variant's outcomes under planner A; base_b, var_b: under B.
    n = 0 gives None for the means and the interval.
    """
    arrs = [np.asarray(x).ravel() for x in (base_a, var_a, base_b, var_b)]
    if len({a.size for a in arrs}) != 1:
        raise InputError(f"interaction outcomes must have one length, got {[a.size for a in arrs]}")
    if arrs[0].size and not all(np.isin(a, (0, 1)).all() for a in arrs):
        raise InputError("interaction outcomes must be 0/1 (success)")
    ba, va, bb, vb = (a.astype(np.int64) for a in arrs)
    n = int(ba.size)
    if n == 0:
        return InteractionResult(0, None, None, None, None, None, 0, level)
    da, db = ba - va, bb - vb
    d = (db - da).astype(np.float64)
    lo, hi = bootstrap_mean_ci(d, seed=seed, n_resamples=n_resamples, level=level)
    return InteractionResult(n, float(da.mean()), float(db.mean()), float(d.mean()), lo, hi,
                             int(np.count_nonzero(d)), level)
