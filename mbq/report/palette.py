"""One palette for every figure: a family always has the same colour and marker.

Colours are the Okabe-Ito set, chosen because they stay distinguishable for the common forms of
colour blindness and in greyscale print.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import matplotlib
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mbq.records import FAMILIES


@dataclass(frozen=True)
class FamilyStyle:
    """How one variant family is drawn."""

    color: str
    marker: str
    label: str


FAMILY_STYLES: dict[str, FamilyStyle] = {
    "full": FamilyStyle("#000000", "s", "full precision"),
    "uniform": FamilyStyle("#0072B2", "o", "uniform"),
    "mixed": FamilyStyle("#D55E00", "^", "mixed (predictor only)"),
    "asymmetric": FamilyStyle("#009E73", "D", "asymmetric"),
    "retention": FamilyStyle("#CC79A7", "v", "encoder retention"),
    "custom": FamilyStyle("#E69F00", "P", "custom bit map"),
}
assert set(FAMILY_STYLES) == set(FAMILIES), "palette must cover mbq.records.FAMILIES exactly"

# Budgets and other secondary categories (bars, lines) cycle through these, in order of appearance.
SERIES_COLORS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")

# A ring around a Pareto point, drawn behind the point's own marker so it never hides it.
PARETO_RING = dict(marker="o", s=110, facecolor="none", edgecolor="#222222", linewidths=0.9, zorder=2.5)

# Readable at a single-column width in a paper (about 3.3 in) and on screen.
RC = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "legend.fontsize": 7.5,
    "figure.dpi": 100,
    "savefig.dpi": 300,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.25,
    "grid.linewidth": 0.6,
    "pdf.fonttype": 42,  # embed TrueType so the PDF text stays selectable and editable
    "ps.fonttype": 42,
}


def family_style(family: str) -> FamilyStyle:
    """Style of a family; unknown families draw as custom rather than failing a whole report."""
    return FAMILY_STYLES.get(family, FAMILY_STYLES["custom"])


def series_color(i: int) -> str:
    """The i-th colour of the secondary cycle."""
    return SERIES_COLORS[i % len(SERIES_COLORS)]


@contextmanager
def report_style():
    """Apply the report's matplotlib settings inside a block, restoring the caller's afterwards."""
    with matplotlib.rc_context(RC):
        yield


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] | None = None,
             layout: str | None = None, **kw: Any) -> tuple[Figure, Any]:
    """A new figure and its axes, as `pyplot.subplots` makes them, but outside pyplot.

    The figure draws on its own Agg canvas: mbq renders files on headless machines without switching
    matplotlib's backend for the whole process (a notebook keeps its own), and nothing is left in
    pyplot's list of open figures. kw: as `Figure.subplots` (sharey, squeeze, ...).
    """
    fig = Figure(figsize=figsize, layout=layout)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **kw)


def shade(color: str, k: int, n: int) -> str:
    """The k-th of n shades of a colour (k = 0 is the colour itself, later ones are lighter).

    Used where several variants of one family share a plot (bars, forest rows): they keep the family's
    hue, so the family reading stays consistent across figures, and differ in lightness.
    """
    from matplotlib.colors import to_hex, to_rgb

    if n <= 1 or k <= 0:
        return color
    t = 0.6 * k / (n - 1)  # never lighter than 60 % towards white, so the shade stays visible
    r, g, b = to_rgb(color)
    return to_hex((r + (1 - r) * t, g + (1 - g) * t, b + (1 - b) * t))


def variant_colors(variants: list[tuple[str, str]]) -> dict[str, str]:
    """Colours for named variants: (name, family) pairs in display order -> name -> colour."""
    by_family: dict[str, list[str]] = {}
    for name, fam in variants:
        by_family.setdefault(fam, [])
        if name not in by_family[fam]:
            by_family[fam].append(name)
    out = {}
    for fam, names in by_family.items():
        base = family_style(fam).color
        for k, name in enumerate(names):
            out[name] = shade(base, k, len(names))
    return out
