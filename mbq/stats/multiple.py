"""Multiple-comparison adjustment."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mbq.errors import InputError


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm step-down adjusted p values, in the input order.

    With p sorted ascending p_(1) <= ... <= p_(m): adj_(i) = max_{j <= i} min(1, (m - j + 1) p_(j)).
    Ties keep their input order (the adjustment does not depend on how ties are broken).
    """
    p = np.asarray(list(p_values), dtype=np.float64)
    if p.size == 0:
        return []
    if not np.all(np.isfinite(p)) or np.any(p < 0) or np.any(p > 1):
        raise InputError("p values must lie in [0, 1]")
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adj_sorted = np.maximum.accumulate(scaled)
    out = np.empty(m)
    out[order] = adj_sorted
    return [float(v) for v in out]
