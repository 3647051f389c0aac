"""The sensitivity heat map: blocks (rows) x widths (columns) of one measured metric.

Takes the arrays of `mbq.quant.sensitivity.SensitivityResult.table`, never the database; returns the
Figure. Kept apart from figures.py so the report's main figures can change without touching it.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from mbq.report import palette

_SHORT = (("predictor.transformer.layers.", "pred "), ("encoder.blocks.", "enc "))


def _short(unit: str) -> str:
    for a, b in _SHORT:
        if unit.startswith(a):
            return b + unit[len(a):]
    return unit


def sensitivity_heatmap(units: Sequence[str], widths: Sequence[int], values: np.ndarray, metric: str,
                        ax: Axes | None = None) -> Figure:
    """Heat map of values (len(units) x len(widths)); each cell is annotated with its value.

    The colour scale is logarithmic where every value is positive (errors span decades), else linear.
    """
    v = np.asarray(values, dtype=float)
    if ax is None:
        fig, ax = palette.subplots(figsize=(min(7.0, 1.6 + 0.9 * len(widths)), 0.8 + 0.28 * len(units)))
    else:
        fig = ax.figure
    finite = v[np.isfinite(v)]
    norm = None
    if finite.size and np.all(finite > 0) and finite.max() / finite.min() > 100:
        from matplotlib.colors import LogNorm  # noqa: PLC0415

        norm = LogNorm(vmin=finite.min(), vmax=finite.max())
    im = ax.imshow(v, aspect="auto", cmap="viridis", norm=norm)
    ax.set_xticks(range(len(widths)), [f"int{w}" if w <= 8 else f"fp{w}" for w in widths])
    ax.set_yticks(range(len(units)), [_short(u) for u in units], fontsize=7)
    for i in range(v.shape[0]):
        for j in range(v.shape[1]):
            if np.isfinite(v[i, j]):
                ax.text(j, i, f"{v[i, j]:.2g}", ha="center", va="center", fontsize=6, color="w")
    ax.set_xlabel("width of this block (rest at full precision)")
    ax.set_title(f"sensitivity: {metric}", fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    return fig
