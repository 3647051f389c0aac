"""Property tests of the Wall dynamics (hypothesis).

Two independent oracles:
- `reference_step`, the rules of dino-wm.md section 1 written out again as plain scalar Python, one
  if after the other, against which the vectorised `step_batch` must agree exactly;
- pymunk segment queries against the wall's two solid blocks, shrunk by 1e-7 so that moves passing
  exactly through a door corner do not count: no step may carry the dot through the wall.

Moves in the geometric properties are bounded to 6.4 px (|a_i| <= 2.25): longer moves out of the
door passage can leave the arena in the original's rules (see mbq/env/wall.py and
test_env_wall.py::test_original_quirks_for_long_moves_are_kept). The agreement test has no bound.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mbq.env import Layout, step_batch

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _sign(v: float) -> float:
    return (v > 0) - (v < 0)


def reference_step(p1, a, w, d):
    """One step by the rules, scalar and literal (the door-edge test counts touching, as documented)."""
    x1, y1 = float(p1[0]), float(p1[1])
    x2, y2 = x1 + 2.0 * float(a[0]), y1 + 2.0 * float(a[1])
    dx, dy = x2 - x1, y2 - y1
    xl, xr, lo, hi = w - 3, w + 3, d - 4, d + 4

    def crosses(u1, u2, line):
        return _sign(u1 - line) * _sign(u2 - line) <= 0.1

    def x_on(line_y):
        return x1 if dy == 0 else x1 + (line_y - y1) / dy * dx

    def y_on(line_x):
        return y1 if dx == 0 else y1 + (line_x - x1) / dx * dy

    # 1. door edges
    if dy > 0 and crosses(y1, y2, hi):
        x = x_on(hi)
        if xl <= x <= xr:
            return (x + 0.5, hi - 0.5)
    if dy < 0 and crosses(y1, y2, lo):
        x = x_on(lo)
        if xl <= x <= xr:
            return (x + 0.5, lo + 0.5)
    # 2. vertical lines
    if w > x1:
        left, left_hole, right, right_hole = 4.0, False, float(xl), True
    else:
        left, left_hole, right, right_hole = float(xr), True, 60.0, False
    vert = None
    for line, hole in ((left, left_hole), (right, right_hole)):
        if crosses(x1, x2, line):
            y = y_on(line)
            if not (hole and lo <= y <= hi):
                vert = (line, y)
                break
    # 3. horizontal lines
    horiz = None
    for line in (4.0, 60.0):
        if crosses(y1, y2, line):
            horiz = (x_on(line), line)
            break
    if vert is None and horiz is None:
        return (x2, y2)
    # 4. nearest hit, push-back
    def d2(q):
        return (x1 - q[0]) ** 2 + (y1 - q[1]) ** 2

    if vert is not None and (horiz is None or d2(vert) < d2(horiz)):
        px, py = vert[0] + 0.5 * _sign(x1 - vert[0]), vert[1] + 0.5
    else:
        px, py = horiz[0] + 0.5, horiz[1] + 0.5 * _sign(y1 - horiz[1])
    # 5. clamp and inset
    px, py = min(max(px, left), right), min(max(py, 4.0), 60.0)
    if px <= left:
        px = left + 0.3
    if px >= right:
        px = right - 0.3
    if py <= 4.0:
        py = 4.3
    if py >= 60.0:
        py = 59.7
    return (px, py)


layouts = st.one_of(st.just(Layout()), st.builds(Layout, st.integers(20, 44), st.integers(10, 54)))


@st.composite
def free_states(draw, layout):
    """Anywhere in the free arena, with extra weight on the lines and corners where rules meet."""
    lay = layout
    special_x = [4.5, lay.wall_x_min - 0.5, lay.wall_x_min, lay.wall_x, lay.wall_x_max, lay.wall_x_max + 0.5, 59.5]
    special_y = [4.3, lay.door_y_min, lay.door_y_min + 0.5, lay.door_y, lay.door_y_max, lay.door_y_max - 0.5, 59.7]
    x = draw(st.one_of(st.floats(4.01, 59.99), st.sampled_from(special_x)))
    if lay.wall_x_min <= x <= lay.wall_x_max:
        y = draw(st.one_of(st.floats(lay.door_y_min, lay.door_y_max), st.sampled_from(special_y[1:6])))
    else:
        y = draw(st.one_of(st.floats(4.01, 59.99), st.sampled_from(special_y)))
    return (x, y)


def action_component(bound):
    return st.one_of(st.floats(-bound, bound), st.sampled_from([0.0, 0.5, -0.5, 1.0, -1.0, 2.0, -2.0, 0.25]))


@st.composite
def cases(draw, bound=2.25, n_max=12):
    lay = draw(layouts)
    n = draw(st.integers(1, n_max))
    states = [draw(free_states(lay)) for _ in range(n)]
    acts = [(draw(action_component(bound)), draw(action_component(bound))) for _ in range(n)]
    return lay, np.array(states, float), np.array(acts, float)


@SETTINGS
@given(cases(bound=40.0))
def test_batch_equals_the_scalar_reference(case):
    lay, s, a = case
    got = step_batch(s, a, lay.wall_x, lay.door_y)
    want = np.array([reference_step(p, q, lay.wall_x, lay.door_y) for p, q in zip(s, a)])
    np.testing.assert_array_equal(got, want)


@SETTINGS
@given(cases(), st.integers(1, 5))
def test_batch_equals_single_steps_with_mixed_layouts(case, k):
    _, s, a = case
    rng = np.random.default_rng(k)
    w = rng.integers(20, 45, size=len(s))
    d = rng.integers(10, 55, size=len(s))
    got = step_batch(s, a, w, d)
    for i in range(len(s)):
        np.testing.assert_array_equal(got[i], step_batch(s[i : i + 1], a[i : i + 1], int(w[i]), int(d[i]))[0])


def _wall_space(lay: Layout, eps: float = 1e-7) -> pymunk.Space:
    space = pymunk.Space()
    x0, x1 = lay.wall_x_min + eps, lay.wall_x_max - eps
    for y0, y1 in ((-10.0, lay.door_y_min - eps), (lay.door_y_max + eps, 75.0)):
        space.add(pymunk.Poly(space.static_body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]))
    return space


def _room(x: float, lay: Layout) -> str:
    return "left" if x < lay.wall_x_min else "right" if x > lay.wall_x_max else "door"


@SETTINGS
@given(cases(), st.integers(1, 6))
def test_the_dot_stays_in_the_free_arena_and_never_crosses_the_wall(case, n_steps):
    lay, s, a = case
    space = _wall_space(lay)
    p = s
    for _ in range(n_steps):
        q = step_batch(p, a, lay.wall_x, lay.door_y)
        x, y = q[:, 0], q[:, 1]
        assert np.all((x > 4) & (x < 60) & (y > 4) & (y < 60)), "beyond a border"
        in_wall = (x >= lay.wall_x_min) & (x <= lay.wall_x_max) & ((y < lay.door_y_min) | (y > lay.door_y_max))
        assert not in_wall.any(), f"inside the wall: {q[in_wall]}"
        for p0, p1 in zip(p, q):
            hit = space.segment_query_first(tuple(p0), tuple(p1), 0.0, pymunk.ShapeFilter())
            assert hit is None, f"the step {p0} -> {p1} passes through the wall at {hit.point}"
            if {_room(p0[0], lay), _room(p1[0], lay)} == {"left", "right"}:
                # a room change in one step: the path must cross both faces inside the door rows
                for face in (lay.wall_x_min, lay.wall_x_max):
                    t = (face - p0[0]) / (p1[0] - p0[0])
                    yc = p0[1] + t * (p1[1] - p0[1])
                    assert lay.door_y_min <= yc <= lay.door_y_max
        p = q


@SETTINGS
@given(cases(bound=2.25, n_max=4))
def test_no_hit_means_the_move_is_taken(case):
    """Where the proposal is free of every line (checked with pymunk against walls and borders)."""
    lay, s, a = case
    space = _wall_space(lay, eps=-1e-7)  # grown a little: the proposal must clear the wall
    lo, hi = 4.0 + 1e-7, 60.0 - 1e-7
    out = step_batch(s, a, lay.wall_x, lay.door_y)
    for p0, q, got in zip(s, a, out):
        p2 = p0 + 2 * q
        clear = space.segment_query_first(tuple(p0), tuple(p2), 0.0, pymunk.ShapeFilter()) is None
        inside = lo < p2[0] < hi and lo < p2[1] < hi
        if clear and inside:
            assert math.isclose(got[0], p2[0]) and math.isclose(got[1], p2[1]), (p0, p2, got)
