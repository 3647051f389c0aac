"""Label placement without overlaps: a small greedy repel step in display coordinates.

Each label tries a fixed ring of offsets around its point (nearest first) and takes the first whose
box overlaps neither an already placed label, nor a plotted marker, nor the axes border. Greedy is
enough for the handful of Pareto points a panel has; when no candidate fits, the least-overlapping
one is used and a thin leader line is drawn so the reader still finds the point.
"""

from __future__ import annotations

from typing import Sequence

from matplotlib.axes import Axes
from matplotlib.text import Annotation
from matplotlib.transforms import Bbox

# Offsets in points, nearest first; right-side candidates come first because labels read left to right.
_RING = [(dx, dy) for r in (8, 14, 22, 32, 44) for dx, dy in
         ((r, 0), (-r, 0), (0, r), (0, -r), (r * 0.8, r * 0.7), (r * 0.8, -r * 0.7), (-r * 0.8, r * 0.7),
          (-r * 0.8, -r * 0.7))]
_LEADER_PT = 12  # labels further than this from their point get a thin leader line


def place_labels(
    ax: Axes,
    xs: Sequence[float],
    ys: Sequence[float],
    texts: Sequence[str],
    *,
    avoid_xy: Sequence[tuple[float, float]] = (),
    avoid_bars: Sequence[tuple[float, float, float]] = (),
    fontsize: float = 7.0,
) -> list[Annotation]:
    """Annotate points (data coordinates) so that no two labels overlap.

    Args:
        ax: the axes; its limits must be final (call after plotting and setting limits).
        xs, ys: (N,) point positions in data coordinates.
        texts: (N,) label strings.
        avoid_xy: further data points (e.g. all markers of the panel) that labels should not cover.
        avoid_bars: vertical error bars (x, y_low, y_high) in data coordinates, also kept clear.

    Returns:
        The N annotations, in input order.
    """
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    to_disp = ax.transData.transform
    pt = fig.dpi / 72.0
    axes_box = ax.get_window_extent(renderer)
    marker_r = 4.0 * pt
    obstacles = [
        Bbox.from_bounds(px - marker_r, py - marker_r, 2 * marker_r, 2 * marker_r)
        for px, py in (to_disp((x, y)) for x, y in list(zip(xs, ys)) + list(avoid_xy))
    ]
    for x, lo, hi in avoid_bars:
        (px, plo), (_, phi) = to_disp((x, lo)), to_disp((x, hi))
        obstacles.append(Bbox.from_extents(px - 2 * pt, min(plo, phi), px + 2 * pt, max(plo, phi)))
    placed: list[Bbox] = []
    out: list[Annotation] = []
    # Place from left to right so neighbouring labels see each other in a stable order.
    for i in sorted(range(len(texts)), key=lambda k: (xs[k], ys[k])):
        best, best_cost = None, None
        for dx, dy in _RING:
            ann = ax.annotate(
                texts[i], (xs[i], ys[i]), xytext=(dx, dy), textcoords="offset points", fontsize=fontsize,
                ha="left" if dx > 0 else ("right" if dx < 0 else "center"),
                va="bottom" if dy > 0 else ("top" if dy < 0 else "center"),
            )
            # labels must not make constrained layout shrink the axes after they were placed
            ann.set_in_layout(False)
            box = ann.get_window_extent(renderer).expanded(1.06, 1.15)
            cost = sum(_overlap(box, b) for b in placed) * 4 + sum(_overlap(box, b) for b in obstacles)
            cost += _outside(box, axes_box) * 8
            if best_cost is None or cost < best_cost:
                if best is not None:
                    best[0].remove()
                best, best_cost = (ann, box, dx, dy), cost
            else:
                ann.remove()
            if cost == 0:
                break
        ann, box, dx, dy = best
        if (dx * dx + dy * dy) ** 0.5 > _LEADER_PT:
            ann.remove()
            ann = ax.annotate(
                texts[i], (xs[i], ys[i]), xytext=(dx, dy), textcoords="offset points", fontsize=fontsize,
                ha=ann.get_ha(), va=ann.get_va(),
                arrowprops=dict(arrowstyle="-", lw=0.5, color="#666666", shrinkA=0, shrinkB=3),
            )
            ann.set_in_layout(False)
            box = ann.get_window_extent(renderer).expanded(1.06, 1.15)
        placed.append(box)
        out.append((i, ann))
    return [a for _, a in sorted(out, key=lambda t: t[0])]


def _overlap(a: Bbox, b: Bbox) -> float:
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return w * h if w > 0 and h > 0 else 0.0


def _outside(box: Bbox, frame: Bbox) -> float:
    inner = _overlap(box, frame)
    return box.width * box.height - inner


def labels_overlap(annotations: Sequence[Annotation]) -> bool:
    """True when any two annotation texts overlap on the canvas (used by tests and a self-check)."""
    if not annotations:
        return False
    renderer = annotations[0].figure.canvas.get_renderer()
    boxes = [a.get_window_extent(renderer) for a in annotations]
    return any(_overlap(boxes[i], boxes[j]) > 0 for i in range(len(boxes)) for j in range(i + 1, len(boxes)))
