"""Label placement without overlaps: a small greedy repel step in display coordinates.

Each label tries a fixed ring of offsets around its point (nearest first) and takes the first whose
box overlaps neither an already placed label, nor a plotted marker, nor the axes border. Greedy is
enough for the handful of Pareto points a panel has; when no candidate fits, the least-overlapping
one is used and a thin leader line is drawn so the reader still finds the point.
"""

from __future__ import annotations

import math
from typing import Sequence

from matplotlib.axes import Axes
from matplotlib.text import Annotation, Text
from matplotlib.transforms import Bbox

# Offsets in points, nearest first; at each radius right-side candidates come first because labels read left
# to right, then left, above, below and the diagonals between.
_ANGLES = (0, 180, 90, 270, 35, -35, 145, 215, 60, -60, 120, 240, 15, -15, 165, 195)
_RING = [(r * math.cos(math.radians(a)), r * math.sin(math.radians(a)))
         for r in (5, 8, 11, 14, 18, 24, 32, 44, 58) for a in _ANGLES]
_LEADER_PT = 12  # labels whose text lies further than this from their point get a thin leader line
_NEAR_PT = 16  # a label should lie within this distance of its point
_SAME_PX = 2.0  # markers closer than this (display pixels) coincide and share one label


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
    """Annotate points (data coordinates) so that each label is nearest its own point and none overlap.

    A label's text box must lie closer to its own point than to any other marker (so a reader never
    pairs it with a neighbour) and, where room allows, within _NEAR_PT points of it; among the
    candidates that do, the first that overlaps nothing wins. Points that coincide on the canvas share
    one label ("a / b"), which is returned for each of them.

    Args:
        ax: the axes; its limits must be final (call after plotting and setting limits).
        xs, ys: (N,) point positions in data coordinates.
        texts: (N,) label strings.
        avoid_xy: further data points (e.g. all markers of the panel) that labels should not cover.
        avoid_bars: vertical error bars (x, y_low, y_high) in data coordinates, also kept clear.

    Returns:
        The N annotations, in input order (coinciding points share one).
    """
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    to_disp = ax.transData.transform
    pt = fig.dpi / 72.0
    axes_box = ax.get_window_extent(renderer)
    marker_r = 4.0 * pt
    all_markers = [tuple(to_disp((x, y))) for x, y in list(zip(xs, ys)) + list(avoid_xy)]
    obstacles = [Bbox.from_bounds(px - marker_r, py - marker_r, 2 * marker_r, 2 * marker_r)
                 for px, py in all_markers]
    for x, lo, hi in avoid_bars:
        (px, plo), (_, phi) = to_disp((x, lo)), to_disp((x, hi))
        obstacles.append(Bbox.from_extents(px - 2 * pt, min(plo, phi), px + 2 * pt, max(plo, phi)))
    n_markers = len(all_markers)
    anchors = all_markers[:len(texts)]
    # points that coincide on the canvas: one label for the group, placed for its first member
    group_of = list(range(len(texts)))
    for i in range(len(texts)):
        for j in range(i):
            if group_of[j] == j and _dist(anchors[i], anchors[j]) < _SAME_PX:
                group_of[i] = j
                break
    label_text = {g: " / ".join(texts[k] for k in range(len(texts)) if group_of[k] == g) for g in set(group_of)}
    placed: list[Bbox] = []
    leaders: list[tuple[tuple[float, float], tuple[float, float]]] = []
    out: dict[int, Annotation] = {}
    # Place from left to right so neighbouring labels see each other in a stable order.
    for i in sorted(set(group_of), key=lambda k: (xs[k], ys[k])):
        anchor = anchors[i]
        others = [m for k, m in enumerate(all_markers) if _dist(m, anchor) >= _SAME_PX]
        best, best_cost = None, None
        for dx, dy in _RING:
            ann = _annotate(ax, label_text[i], (xs[i], ys[i]), dx, dy, fontsize)
            box = _text_box(ann, renderer).expanded(1.06, 1.15)
            penalty = box.width * box.height
            own = _dist_to_box(box, anchor)
            hits = sum(_overlap(box, b) for b in placed)
            cost = hits * 4 + penalty * 100 * (hits > 0) + sum(_overlap(box, b) for b in obstacles)
            cost += _outside(box, axes_box) * 8
            # the reader pairs a label with the marker nearest to it: that must be its own
            # (with a margin: a label halfway between two markers reads as either's)
            cost += penalty * 50 * sum(_dist_to_box(box, m) < 1.5 * own + 2 * pt for m in others)
            cost += penalty * 5 * max(0.0, own / pt - _NEAR_PT) / _NEAR_PT
            # a leader (drawn when the label sits far away) must cross neither labels nor other leaders,
            # nor another point's marker (it would read as pointing at that point)
            if own > _LEADER_PT * pt:
                seg = (tuple(anchor), _nearest_on_box(box, anchor))
                cost += penalty * sum(_seg_hits_box(seg, b) for b in placed)
                cost += penalty * sum(_segs_cross(seg, other) for other in leaders)
                cost += penalty * sum(_seg_hits_box(seg, b) for b in obstacles[:n_markers] if not b.contains(*anchor))
            cost += penalty * sum(_seg_hits_box(other, box) for other in leaders)
            if best_cost is None or cost < best_cost:
                if best is not None:
                    best[0].remove()
                best, best_cost = (ann, box, dx, dy, own), cost
            else:
                ann.remove()
            if cost == 0:
                break
        ann, box, dx, dy, own = best
        if own > _LEADER_PT * pt:
            leaders.append((tuple(anchor), _nearest_on_box(box, anchor)))
            ann.remove()
            ann = _annotate(ax, label_text[i], (xs[i], ys[i]), dx, dy, fontsize, leader=True)
            box = _text_box(ann, renderer).expanded(1.06, 1.15)
        placed.append(box)
        out[i] = ann
    return [out[group_of[k]] for k in range(len(texts))]


def _annotate(ax: Axes, text: str, xy, dx: float, dy: float, fontsize: float, *, leader: bool = False) -> Annotation:
    r = math.hypot(dx, dy)
    ha = "center" if abs(dx) < 0.3 * r else ("left" if dx > 0 else "right")
    va = "center" if abs(dy) < 0.3 * r else ("bottom" if dy > 0 else "top")
    kw = {}
    if leader:
        kw["arrowprops"] = dict(arrowstyle="-", lw=0.6, color="#555555", shrinkA=0, shrinkB=2)
    ann = ax.annotate(text, xy, xytext=(dx, dy), textcoords="offset points", fontsize=fontsize, ha=ha, va=va, **kw)
    # labels must not make constrained layout shrink the axes after they were placed
    ann.set_in_layout(False)
    return ann


def _dist(p, q) -> float:
    return math.hypot(p[0] - q[0], p[1] - q[1])


def _dist_to_box(box: Bbox, p) -> float:
    q = _nearest_on_box(box, p)
    return ((q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2) ** 0.5


def _nearest_on_box(box: Bbox, p) -> tuple[float, float]:
    return (min(max(p[0], box.x0), box.x1), min(max(p[1], box.y0), box.y1))


def _segs_cross(s1, s2) -> bool:
    """Proper intersection of two segments (touching end points do not count)."""

    def orient(a, b, c):
        v = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        return 0 if abs(v) < 1e-9 else (1 if v > 0 else -1)

    (p1, p2), (q1, q2) = s1, s2
    return orient(p1, p2, q1) * orient(p1, p2, q2) < 0 and orient(q1, q2, p1) * orient(q1, q2, p2) < 0


def _seg_hits_box(seg, box: Bbox) -> bool:
    """Whether a segment passes through the inside of a box (end points on its border do not count)."""
    (x0, y0), (x1, y1) = seg
    b = box.shrunk(0.98, 0.9)
    if max(x0, x1) < b.x0 or min(x0, x1) > b.x1 or max(y0, y1) < b.y0 or min(y0, y1) > b.y1:
        return False
    if b.contains(x0, y0) or b.contains(x1, y1):
        return True
    corners = [(b.x0, b.y0), (b.x1, b.y0), (b.x1, b.y1), (b.x0, b.y1)]
    return any(_segs_cross(seg, (corners[k], corners[(k + 1) % 4])) for k in range(4))


def _text_box(ann: Annotation, renderer) -> Bbox:
    # Annotation's own extent includes its leader line, which may cross other boxes harmlessly
    ann.update_positions(renderer)
    return Text.get_window_extent(ann, renderer)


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
    boxes = [_text_box(a, renderer) for a in annotations]
    return any(_overlap(boxes[i], boxes[j]) > 0 for i in range(len(boxes)) for j in range(i + 1, len(boxes)))


def _visible_texts(fig) -> list[Text]:
    """Every drawn, non-empty text of a figure: titles, axis and tick labels, legends, annotations."""
    undrawn = set()
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            eps = 1e-9 * max(1.0, abs(hi - lo))
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                if not lo - eps <= tick.get_loc() <= hi + eps:  # matplotlib does not draw these
                    undrawn.update((id(tick.label1), id(tick.label2)))
    return [t for t in fig.findobj(Text)
            if t.get_visible() and t.get_text().strip() and id(t) not in undrawn]


def text_problems(fig, *, tolerance_px: float = 0.5) -> list[str]:
    """What a reader would see wrong with a figure's text, measured with the renderer's extents.

    Draws the figure, then reports every text whose box leaves the canvas and every pair of texts whose
    boxes overlap by more than `tolerance_px` in both directions (the box of an annotation is its text,
    without its leader line). Returns human-readable lines; an empty list means none.
    """
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    canvas = fig.bbox
    texts = _visible_texts(fig)
    boxes = [Text.get_window_extent(t, renderer) for t in texts]
    problems = []
    for t, b in zip(texts, boxes):
        if b.x0 < canvas.x0 - tolerance_px or b.x1 > canvas.x1 + tolerance_px or b.y0 < canvas.y0 - tolerance_px \
                or b.y1 > canvas.y1 + tolerance_px:
            problems.append(f"off the canvas: {t.get_text()!r}")
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            w = min(a.x1, b.x1) - max(a.x0, b.x0)
            h = min(a.y1, b.y1) - max(a.y0, b.y0)
            if w > tolerance_px and h > tolerance_px:
                problems.append(f"overlap: {texts[i].get_text()!r} and {texts[j].get_text()!r}")
    return problems
