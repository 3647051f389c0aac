"""The Wall world: DINO-WM's DotWall, rule by rule (../shared/reference/dino-wm.md section 1).

Geometry (65 x 65 canvas, x = column, y = row, origin top-left):
    border lines at x = 4, x = 60, y = 4, y = 60; a vertical wall over columns W-3 .. W+3 with a door
    over rows D-4 .. D+4 (default W = 32, D = 30). State = the dot's (x, y) in canvas pixels.

Transition: p2 = p1 + 2 a, then the collision rules of the original, in this order:
    1. Door edges. Moving down (dy > 0) across y = D+4 at an x in [W-3, W+3] stops at
       (x + 0.5, D+4 - 0.5); moving up (dy < 0) across y = D-4 stops at (x + 0.5, D-4 + 0.5).
       Returned at once, without clamping.
    2. Vertical lines. Left x = 4 and right x = 60, without holes; the wall replaces one of them: if
       W > p1.x the right line is x = W-3 (with the door hole), else the left line is x = W+3 (with the
       hole). The left line is tested first, the right one only if the left one is not hit. A segment
       crosses a line L when sign(p1.x - L) * sign(p2.x - L) <= 0.1 (touching counts); it is a hit unless
       the line has the hole and the crossing y lies in [D-4, D+4].
    3. Horizontal lines y = 4 (tested first) and y = 60, without holes, the same way.
    4. Push-back: a vertical hit goes to (x_hit + 0.5 sign(p1.x - x_hit), y_hit + 0.5), a horizontal
       hit to (x_hit + 0.5, y_hit + 0.5 sign(p1.y - y_hit)); when both kinds hit, the one nearer p1 wins.
    5. Clamp x to the room's [left line, right line] and y to [4, 60]; a value on a bound moves 0.3 inside.
    With no hit, p' = p2.

Deliberate, documented differences from the original code (all on sets of measure zero):
    * Degenerate moves. The original finds crossings through the slope dy/dx, which divides by zero for a
      purely vertical move (dx = 0) and makes the hit point NaN. Here crossings are computed in the
      parametric form p1 + t (p2 - p1), t = (L - p1.x) / dx, which is algebraically the original's
      slope-intercept formula; a move parallel to a line meets it only when it runs along it, and then
      the crossing point is p1 itself (dx = 0: y = p1.y; dy = 0: x = p1.x).
    * Door edges use the same "touching counts" crossing test as the other lines (rule 2), with the
      direction condition. The original requires p1.y < D+4 < p2.y strictly, so a dot that lands exactly
      on a door-edge line inside the passage (for example after a push-back to y = 25.5 + 0.5 = 26 and a
      move into the passage) could step straight into the wall on its next move.

Faithfully kept quirks of the original (documented because property tests must bound move lengths):
    * a dot inside the door passage is tested only against the line behind it (rule 2 picks the room by
      W > p1.x), so a long move out of the passage is not stopped by the far border (about 16 px or
      more), and a border hit after leaving the passage is clamped back to the side the dot came from,
      through the wall (7 px or more when the door is next to a border, D = 10; 32 px for D = 30);
    * the door edges are tested first and return at once, so a move of 8 px or more that clips a wall
      corner on its way into the passage stops at the door edge instead of at the wall face.
    None of this happens for moves shorter than 7 px (|a| < 3.5); the data generator's moves are at most
    3.6 px. tests/test_env_wall.py pins the first two behaviours.

Rendering follows the original's drawing rules on the 65 x 65 canvas (white; wall and border pixels
black; a red max-normalised Gaussian dot, sigma 1.7, never drawn over the wall) and then resizes to
`img_size` with a bilinear (triangle) filter whose support widens by the downscale factor
(antialiasing; the weights of PIL's BILINEAR resize and of torch's interpolate(antialias=True)).
Without antialiasing a 65 -> 32 bilinear resize samples only about every other canvas pixel, so the
one-pixel border lines and the dot's peak would flicker between frames; averaging keeps every canvas
pixel's contribution. The original instead upsamples 65 -> 224; img_size = 65 returns the canvas itself.

Everything here is numpy; all randomness comes from an explicit `numpy.random.Generator`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mbq.errors import InputError

CANVAS = 65  # canvas side in pixels
BORDER_MIN = 4.0  # border lines x = 4, y = 4 ...
BORDER_MAX = 60.0  # ... and x = 60, y = 60
WALL_HALF = 3  # the wall covers columns W-3 .. W+3
DOOR_HALF = 4  # the door opens rows D-4 .. D+4
DEFAULT_WALL_X = 32
DEFAULT_DOOR_Y = 30
DOT_SIGMA = 1.7
SUCCESS_RADIUS = 4.5  # success = |goal - final| < 4.5 canvas pixels
ACTION_SCALE = 2.0  # p2 = p1 + 2 a
PUSH_BACK = 0.5
INSET = 0.3
PAD = 2 * DOT_SIGMA  # 3.4: start/goal margin from walls
BORDER_PAD = BORDER_MIN + PAD  # 7.4: start/goal margin from the borders
RANDOM_WALL_X = (20, 45)  # randomised layouts: W from [20, 45), D from [10, 55) (integers)
RANDOM_DOOR_Y = (10, 55)
# Layouts that keep both sampler ranges non-empty and the door strictly inside the arena.
VALID_WALL_X = (14, 50)  # inclusive
VALID_DOOR_Y = (9, 55)  # inclusive
DEFAULT_IMG_SIZE = 32


@dataclass(frozen=True)
class Layout:
    """Where the wall and its door are: wall centre column `wall_x` (W) and door centre row `door_y` (D)."""

    wall_x: int = DEFAULT_WALL_X
    door_y: int = DEFAULT_DOOR_Y

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("wall_x", VALID_WALL_X), ("door_y", VALID_DOOR_Y)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                if isinstance(v, (float, np.floating)) and np.isfinite(v) and float(v).is_integer():
                    v = int(v)
                else:
                    raise InputError(f"layout {name} must be an integer, got {v!r}")
            v = int(v)
            if not lo <= v <= hi:
                raise InputError(
                    f"layout {name} = {v} is out of range [{lo}, {hi}] (W must leave room for starts and "
                    "goals on both sides; the door must lie inside the arena)"
                )
            object.__setattr__(self, name, v)

    @property
    def wall_x_min(self) -> int:
        """Left face of the wall, W - 3."""
        return self.wall_x - WALL_HALF

    @property
    def wall_x_max(self) -> int:
        """Right face of the wall, W + 3."""
        return self.wall_x + WALL_HALF

    @property
    def door_y_min(self) -> int:
        """Upper edge of the door (smaller row), D - 4."""
        return self.door_y - DOOR_HALF

    @property
    def door_y_max(self) -> int:
        """Lower edge of the door (larger row), D + 4."""
        return self.door_y + DOOR_HALF

    def as_dict(self) -> dict[str, int]:
        """{"W": wall_x, "D": door_y}, the form stored with goal sets."""
        return {"W": self.wall_x, "D": self.door_y}

    @classmethod
    def parse(cls, value: Any) -> "Layout":
        """A Layout from a Layout, None (the default), a (W, D) pair, a "W,D" string or a dict."""
        if value is None:
            return DEFAULT_LAYOUT
        if isinstance(value, Layout):
            return value
        if isinstance(value, dict):
            keys = {k.lower() for k in value}
            if keys == {"w", "d"}:
                v = {k.lower(): x for k, x in value.items()}
                return cls(v["w"], v["d"])
            if keys == {"wall_x", "door_y"}:
                v = {k.lower(): x for k, x in value.items()}
                return cls(v["wall_x"], v["door_y"])
            raise InputError(f"a layout dict needs the keys W and D (or wall_x and door_y), got {sorted(value)}")
        if isinstance(value, str):
            parts = value.replace(" ", "").split(",")
            try:
                nums = [int(p) for p in parts]
            except ValueError:
                nums = []
            if len(nums) != 2:
                raise InputError(f"a layout is two integers W,D (e.g. 32,30), got {value!r}")
            return cls(*nums)
        try:
            w, d = value
        except (TypeError, ValueError):
            raise InputError(f"a layout is a pair (W, D), got {value!r}") from None
        return cls(w, d)


DEFAULT_LAYOUT = Layout()


def sample_layout(rng: np.random.Generator) -> Layout:
    """A randomised layout as in the original: W from [20, 45), D from [10, 55), integers."""
    return Layout(int(rng.integers(*RANDOM_WALL_X)), int(rng.integers(*RANDOM_DOOR_Y)))


def sample_start_goal(rng: np.random.Generator, layout: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """The original's paired start/goal sampler (`random_state` goals, the Wall default).

    start_x ~ U[7.4, (W-3) - 3.4], goal_x ~ U[(W+3) + 3.4, 64 - 7.4], start_y, goal_y ~ U[7.4, 56.6],
    drawn in that order from `rng`; then with probability 0.5 the x coordinates swap (as in the
    original; the y draws are exchangeable, so this is the same as swapping start and goal). Start and
    goal therefore always lie in opposite rooms. Ranges follow W for any layout.

    Returns (start, goal): two float64 arrays of shape (2,), (x, y) in canvas pixels.
    """
    lay = Layout.parse(layout)
    lo_y, hi_y = BORDER_PAD, (CANVAS - 1) - BORDER_PAD
    start_x = rng.uniform(BORDER_PAD, lay.wall_x_min - PAD)
    goal_x = rng.uniform(lay.wall_x_max + PAD, (CANVAS - 1) - BORDER_PAD)
    start_y = rng.uniform(lo_y, hi_y)
    goal_y = rng.uniform(lo_y, hi_y)
    if rng.uniform(0.0, 1.0) < 0.5:
        start_x, goal_x = goal_x, start_x
    return np.array([start_x, start_y]), np.array([goal_x, goal_y])


def distance(a: Any, b: Any) -> np.ndarray:
    """Euclidean distance in canvas pixels between (..., 2) arrays of states."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return np.sqrt(np.sum(d * d, axis=-1))


def is_success(state: Any, goal: Any) -> np.ndarray:
    """success = distance < 4.5 canvas pixels, per (..., 2) state."""
    return distance(state, goal) < SUCCESS_RADIUS


def _layout_arrays(wall_x: Any, door_y: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-element W and D as float64 (n,) arrays from scalars or (n,) arrays, validated."""
    out = []
    for name, v, (lo, hi) in (("wall_x", wall_x, VALID_WALL_X), ("door_y", door_y, VALID_DOOR_Y)):
        a = np.asarray(v)
        if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise InputError(f"{name} must be integers, got dtype {a.dtype}")
        a = a.astype(np.float64).reshape(-1) if a.ndim else np.full(n, float(a))
        if a.shape != (n,):
            raise InputError(f"{name} must be a scalar or have one entry per state ({n}), got shape {a.shape}")
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)) or np.any((a < lo) | (a > hi)):
            raise InputError(f"{name} must be integers in [{lo}, {hi}], got {np.unique(a)[:5]}")
        out.append(a)
    return out[0], out[1]


def _as_points(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise InputError(f"{name} must have shape (..., 2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be finite numbers (found NaN or infinity)")
    return a


def check_states(states: Any, layout: Any = None) -> np.ndarray:
    """Validate user-given states: finite, strictly inside the border lines, not inside the wall.

    Returns the states as a float64 (..., 2) array; raises InputError naming the first bad state.
    """
    lay = Layout.parse(layout)
    s = _as_points(states, "a state")
    flat = s.reshape(-1, 2)
    x, y = flat[:, 0], flat[:, 1]
    outside = (x <= BORDER_MIN) | (x >= BORDER_MAX) | (y <= BORDER_MIN) | (y >= BORDER_MAX)
    in_wall = (
        (x >= lay.wall_x_min) & (x <= lay.wall_x_max) & ((y < lay.door_y_min) | (y > lay.door_y_max))
    )
    if outside.any():
        i = int(np.argmax(outside))
        raise InputError(
            f"state ({x[i]:g}, {y[i]:g}) is outside the arena: x and y must lie strictly between the border "
            f"lines {BORDER_MIN:g} and {BORDER_MAX:g}"
        )
    if in_wall.any():
        i = int(np.argmax(in_wall))
        raise InputError(
            f"state ({x[i]:g}, {y[i]:g}) is inside the wall (columns {lay.wall_x_min}..{lay.wall_x_max} outside "
            f"the door rows {lay.door_y_min}..{lay.door_y_max})"
        )
    return s


def _crosses(a1: np.ndarray, a2: np.ndarray, line: Any) -> np.ndarray:
    """The original's test: sign(a1 - L) * sign(a2 - L) <= 0.1 (crossing or touching the line)."""
    return np.sign(a1 - line) * np.sign(a2 - line) <= 0.1


def _resolve(p1: np.ndarray, p2: np.ndarray, w: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The collision rules for (N, 2) current states p1 and proposals p2 under per-element W, D.

    Every rule is evaluated for every lane and the results are selected with masks, so lanes a rule
    does not apply to may divide by zero; call it under np.errstate(all="ignore").
    """
    x1, y1 = p1[:, 0], p1[:, 1]
    x2, y2 = p2[:, 0], p2[:, 1]
    dx, dy = x2 - x1, y2 - y1
    xl, xr = w - WALL_HALF, w + WALL_HALF
    d_lo, d_hi = d - DOOR_HALF, d + DOOR_HALF

    def x_at(line_y: Any) -> np.ndarray:  # where the segment meets y = line_y
        return np.where(dy == 0, x1, x1 + (line_y - y1) / dy * dx)

    def y_at(line_x: Any) -> np.ndarray:  # where the segment meets x = line_x
        return np.where(dx == 0, y1, y1 + (line_x - x1) / dx * dy)

    # 1. door edges: returned at once, without clamping
    x_hi = x_at(d_hi)
    down = (dy > 0) & _crosses(y1, y2, d_hi) & (xl <= x_hi) & (x_hi <= xr)
    x_lo = x_at(d_lo)
    up = (dy < 0) & _crosses(y1, y2, d_lo) & (xl <= x_lo) & (x_lo <= xr)
    door = np.where(
        down[:, None],
        np.stack([x_hi + PUSH_BACK, d_hi - PUSH_BACK], axis=1),
        np.stack([x_lo + PUSH_BACK, d_lo + PUSH_BACK], axis=1),
    )

    # 2. vertical lines: the wall replaces the line on the far side of the room p1 is in
    in_left_room = w > x1
    left_line = np.where(in_left_room, BORDER_MIN, xr)
    right_line = np.where(in_left_room, xl, BORDER_MAX)

    def vertical(line_x: np.ndarray, has_hole: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = y_at(line_x)
        in_hole = has_hole & (y >= d_lo) & (y <= d_hi)
        return _crosses(x1, x2, line_x) & ~in_hole, y

    hit_l, y_l = vertical(left_line, ~in_left_room)
    hit_r, y_r = vertical(right_line, in_left_room)
    v_hit = hit_l | hit_r
    vx = np.where(hit_l, left_line, right_line)
    vy = np.where(hit_l, y_l, y_r)

    # 3. horizontal border lines, top first
    hit_t = _crosses(y1, y2, BORDER_MIN)
    hit_b = _crosses(y1, y2, BORDER_MAX)
    h_hit = hit_t | hit_b
    hy = np.where(hit_t, BORDER_MIN, BORDER_MAX)
    hx = np.where(hit_t, x_at(BORDER_MIN), x_at(BORDER_MAX))

    # 4. the nearer hit wins (the vertical one only when strictly nearer), then push back
    dv = (x1 - vx) ** 2 + (y1 - vy) ** 2
    dh = (x1 - hx) ** 2 + (y1 - hy) ** 2
    use_v = v_hit & (~h_hit | (dv < dh))
    px = np.where(use_v, vx + PUSH_BACK * np.sign(x1 - vx), hx + PUSH_BACK)
    py = np.where(use_v, vy + PUSH_BACK, hy + PUSH_BACK * np.sign(y1 - hy))

    # 5. clamp into the room, then move values on a bound 0.3 inside
    px = np.clip(px, left_line, right_line)
    py = np.clip(py, BORDER_MIN, BORDER_MAX)
    px = np.where(px <= left_line, left_line + INSET, px)
    px = np.where(px >= right_line, right_line - INSET, px)
    py = np.where(py <= BORDER_MIN, BORDER_MIN + INSET, py)
    py = np.where(py >= BORDER_MAX, BORDER_MAX - INSET, py)

    hit = (v_hit | h_hit)[:, None]
    out = np.where(hit, np.stack([px, py], axis=1), p2)
    return np.where((down | up)[:, None], door, out)


def step_batch(states: Any, actions: Any, wall_x: Any = DEFAULT_WALL_X, door_y: Any = DEFAULT_DOOR_Y) -> np.ndarray:
    """One environment step for many states at once.

    states, actions: (..., 2) array-likes (numpy, lists, CPU tensors); actions are raw env actions
    (the move proposed is 2 * action). wall_x, door_y: the layout, scalars or one integer per state
    (shape (N,) for N = the number of states). Returns the next states, float64 with the shape of
    `states`. WallEnv.step calls this same function, so single and batched steps agree by construction.
    """
    s = _as_points(states, "states")
    a = _as_points(actions, "actions")
    if a.shape != s.shape:
        raise InputError(f"states {s.shape} and actions {a.shape} must have the same shape")
    p1 = s.reshape(-1, 2)
    w, d = _layout_arrays(wall_x, door_y, p1.shape[0])
    with np.errstate(over="ignore"):
        p2 = p1 + ACTION_SCALE * a.reshape(-1, 2)
    if not np.all(np.isfinite(p2)):
        raise InputError("actions are too large: the proposed positions overflow")
    with np.errstate(all="ignore"):  # lanes a rule does not apply to may hold inf or NaN; never selected
        return _resolve(p1, p2, w, d).reshape(s.shape)


def rollout_batch(
    states: Any, actions: Any, wall_x: Any = DEFAULT_WALL_X, door_y: Any = DEFAULT_DOOR_Y
) -> np.ndarray:
    """Execute T actions from N states: states (N, 2), actions (N, T, 2) -> trajectory (N, T + 1, 2)."""
    s = _as_points(states, "states").reshape(-1, 2)
    a = _as_points(actions, "actions")
    if a.ndim != 3 or a.shape[0] != s.shape[0]:
        raise InputError(f"actions must have shape (N, T, 2) with N = {s.shape[0]}, got {a.shape}")
    traj = np.empty((s.shape[0], a.shape[1] + 1, 2))
    traj[:, 0] = s
    for t in range(a.shape[1]):
        traj[:, t + 1] = step_batch(traj[:, t], a[:, t], wall_x, door_y)
    return traj


# ---------------------------------------------------------------------------------------------- rendering

_PIX = np.arange(CANVAS, dtype=np.float64)
_RESIZE_CACHE: dict[tuple[int, int], np.ndarray] = {}


def _resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of a bilinear (triangle) resize, antialiased when shrinking.

    Pixel centres at i + 0.5; the triangle's support is max(n_in / n_out, 1) input pixels on either
    side of an output centre; rows sum to 1 (PIL's BILINEAR, torch's antialias=True).
    """
    key = (n_in, n_out)
    if key not in _RESIZE_CACHE:
        scale = n_in / n_out
        support = max(scale, 1.0)
        centres = (np.arange(n_out) + 0.5) * scale
        w = np.maximum(0.0, 1.0 - np.abs((np.arange(n_in) + 0.5)[None, :] - centres[:, None]) / support)
        w /= w.sum(axis=1, keepdims=True)
        _RESIZE_CACHE[key] = w.astype(np.float32)
    return _RESIZE_CACHE[key]


def wall_mask(wall_x: Any = DEFAULT_WALL_X, door_y: Any = DEFAULT_DOOR_Y) -> np.ndarray:
    """(65, 65) bool mask (or (N, 65, 65) for per-element layouts) of the black wall and border pixels."""
    scalar = np.ndim(wall_x) == 0 and np.ndim(door_y) == 0
    n = 1 if scalar else int(np.broadcast(np.asarray(wall_x), np.asarray(door_y)).size)
    w, d = _layout_arrays(wall_x, door_y, n)
    cols = _PIX[None, None, :]
    rows = _PIX[None, :, None]
    w, d = w[:, None, None], d[:, None, None]
    wall = (cols >= w - WALL_HALF) & (cols <= w + WALL_HALF) & ~((rows >= d - DOOR_HALF) & (rows <= d + DOOR_HALF))
    border = (cols == BORDER_MIN) | (cols == BORDER_MAX) | (rows == BORDER_MIN) | (rows == BORDER_MAX)
    m = wall | border
    return m[0] if scalar else m


_WIN = 15  # the dot's window: beyond 6.5 px from its nearest pixel 255 g < 0.2, so uint8(255 g) = 0
_WIN_OFFSETS = np.arange(_WIN) - _WIN // 2


def _dot_green(states: np.ndarray) -> np.ndarray:
    """(N, 65, 65) uint8 green/blue value 255 - uint8(255 g) of the max-normalised Gaussian dot.

    g = exp(-|c - p|^2 / (2 sigma^2)) divided by its maximum over the canvas. The Gaussian is separable
    and so is its maximum, which sits at the pixel nearest p: g = gy (x) gx with each factor written as
    exp(-k ((c - p)^2 - (c* - p)^2)), c* the nearest pixel (stable even for a dot far off the canvas).
    Only a 15 x 15 window around c* can have uint8(255 g) > 0; the rest of the canvas is 255.
    """
    n = states.shape[0]
    k = 1.0 / (2.0 * DOT_SIGMA * DOT_SIGMA)
    near = np.clip(np.rint(states), 0, CANVAS - 1)  # (N, 2) nearest pixel (x, y)
    centre = np.clip(near, _WIN // 2, CANVAS - 1 - _WIN // 2)  # keep the window on the canvas
    idx = (centre[:, :, None] + _WIN_OFFSETS[None, None, :]).astype(np.intp)  # (N, 2, WIN)
    d2 = (idx - states[:, :, None]) ** 2 - ((near - states) ** 2)[:, :, None]
    g = np.exp(-k * d2)  # (N, 2, WIN): [:, 0] over columns, [:, 1] over rows
    win = 255 - ((g[:, 1] * 255.0)[:, :, None] * g[:, 0][:, None, :]).astype(np.uint8)
    out = np.full((n, CANVAS, CANVAS), 255, dtype=np.uint8)
    out[np.arange(n)[:, None, None], idx[:, 1][:, :, None], idx[:, 0][:, None, :]] = win
    return out


def _resize(frames: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(N, 65, 65) float32 -> (N, S, S) uint8 as r @ frame @ r.T, done as two large matrix products."""
    n, s = frames.shape[0], r.shape[0]
    cols = (frames.reshape(-1, CANVAS) @ r.T).reshape(n, CANVAS, s)  # resize along x
    both = (cols.transpose(0, 2, 1).reshape(-1, CANVAS) @ r.T).reshape(n, s, s)  # along y, transposed
    return np.rint(both.transpose(0, 2, 1)).clip(0, 255).astype(np.uint8)


def _check_img_size(img_size: Any) -> None:
    if isinstance(img_size, bool) or not isinstance(img_size, (int, np.integer)) or not 8 <= img_size <= 512:
        raise InputError(f"img_size must be an integer in [8, 512], got {img_size!r}")


def render_batch(
    states: Any,
    img_size: int = DEFAULT_IMG_SIZE,
    wall_x: Any = DEFAULT_WALL_X,
    door_y: Any = DEFAULT_DOOR_Y,
    chunk: int = 2048,
) -> np.ndarray:
    """Render observations: states (N, 2) -> uint8 images (N, img_size, img_size, 3).

    Drawn on the 65 x 65 canvas exactly as in the original, then resized (antialiased bilinear) to
    img_size; img_size = 65 gives the canvas itself. wall_x, door_y: scalars or one per state.
    Works in chunks of `chunk` frames so memory stays bounded for whole datasets.
    """
    s = _as_points(states, "states").reshape(-1, 2)
    _check_img_size(img_size)
    n = s.shape[0]
    w, d = _layout_arrays(wall_x, door_y, n)
    out = np.empty((n, img_size, img_size, 3), dtype=np.uint8)
    if n == 0:
        return out
    layouts, inverse = np.unique(np.stack([w, d], axis=1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    # 255 off the wall, 0 on it: the red channel, and the cap that keeps the dot off the wall pixels
    open_ = np.where(wall_mask(layouts[:, 0], layouts[:, 1]), 0, 255).astype(np.uint8)  # (L, 65, 65)
    resize = img_size != CANVAS
    r = _resize_matrix(CANVAS, img_size) if resize else None
    red = _resize(open_.astype(np.float32), r) if resize else open_
    single = layouts.shape[0] == 1  # broadcast instead of gathering per frame
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        idx = slice(0, 1) if single else inverse[lo:hi]
        green = np.minimum(_dot_green(s[lo:hi]), open_[idx])
        if resize:
            green = _resize(green.astype(np.float32), r)
        out[lo:hi, :, :, 0] = red[idx]
        out[lo:hi, :, :, 1] = green
        out[lo:hi, :, :, 2] = green
    return out


# ---- Gymnasium


class WallEnv(gym.Env):
    """Gymnasium environment of the Wall world (registered as "mbq/Wall-v0").

    Observation: {"visual": uint8 (img_size, img_size, 3), "proprio": float32 (2,) = (x, y)}.
    Action: float32 (2,), unbounded as in the original; the dot moves by 2 * action before collisions.
    reset(seed=..., options={"start": (x, y), "goal": (x, y), "layout": (W, D)}): anything not given is
    drawn from self.np_random (the paired sampler; a random layout when random_layout=True).
    Reward: 1.0 on the step that reaches the goal, else 0.0 (the original returns 0; planning uses none).
    terminated: distance to the goal < 4.5. info: state (float64), goal, distance, success, layout.
    render(): the current observation image ("rgb_array").
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        render_mode: str | None = None,
        img_size: int = DEFAULT_IMG_SIZE,
        layout: Any = None,
        random_layout: bool = False,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InputError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        _check_img_size(img_size)
        self.render_mode = render_mode
        self.img_size = int(img_size)
        self.layout = Layout.parse(layout)
        self.random_layout = bool(random_layout)
        self.observation_space = spaces.Dict(
            {
                "visual": spaces.Box(0, 255, (self.img_size, self.img_size, 3), np.uint8),
                # a long move out of the door passage can leave the canvas (see the module docstring)
                "proprio": spaces.Box(-np.inf, np.inf, (2,), np.float32),
            }
        )
        self.action_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self._state = np.zeros(2)
        self._goal = np.zeros(2)
        self._visual: np.ndarray | None = None

    def _obs(self) -> dict[str, np.ndarray]:
        lay = self.layout
        self._visual = render_batch(self._state[None], self.img_size, lay.wall_x, lay.door_y)[0]
        return {"visual": self._visual, "proprio": self._state.astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        dist = float(distance(self._state, self._goal))
        return {
            "state": self._state.copy(),
            "goal": self._goal.copy(),
            "distance": dist,
            "success": dist < SUCCESS_RADIUS,
            "layout": self.layout,
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"start", "goal", "layout"}
        if unknown:
            raise InputError(f"unknown reset options {sorted(unknown)}; valid: start, goal, layout")
        if options.get("layout") is not None:
            self.layout = Layout.parse(options["layout"])
        elif self.random_layout:
            self.layout = sample_layout(self.np_random)
        start, goal = sample_start_goal(self.np_random, self.layout)
        if options.get("start") is not None:
            start = np.asarray(options["start"], dtype=np.float64).reshape(-1)
        if options.get("goal") is not None:
            goal = np.asarray(options["goal"], dtype=np.float64).reshape(-1)
        for name, v in (("start", start), ("goal", goal)):
            if v.shape != (2,):
                raise InputError(f"{name} must be two numbers (x, y), got shape {v.shape}")
        self._state = check_states(start, self.layout).copy()
        self._goal = check_states(goal, self.layout).copy()
        return self._obs(), self._info()

    def step(self, action: Any):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise InputError(f"an action is two numbers, got shape {a.shape}")
        lay = self.layout
        self._state = step_batch(self._state[None], a[None], lay.wall_x, lay.door_y)[0]
        info = self._info()
        terminated = bool(info["success"])
        return self._obs(), float(terminated), terminated, False, info

    def render(self):
        if self.render_mode == "rgb_array":
            return self._visual.copy() if self._visual is not None else self._obs()["visual"].copy()
        return None


# ---- the Wall as a Task (mbq.env.base): the functions above, unchanged, behind the protocol


class _WallSim:
    """A BatchSim over step_batch: the Wall's state is the dot's position, nothing else carries over."""

    def __init__(self, starts: np.ndarray, wall_x: np.ndarray, door_y: np.ndarray):
        self._s = starts.astype(np.float64, copy=True)
        self._w, self._d = wall_x, door_y

    @property
    def states(self) -> np.ndarray:
        return self._s.copy()

    def step(self, actions: Any, mask: Any = None) -> np.ndarray:
        live = np.arange(len(self._s)) if mask is None else np.flatnonzero(np.asarray(mask, dtype=bool))
        a = _as_points(actions, "actions")
        if a.shape != self._s.shape:
            raise InputError(f"actions must have shape {self._s.shape}, got {a.shape}")
        if live.size:
            self._s[live] = step_batch(self._s[live], a[live], self._w[live], self._d[live])
        return self.states


class WallTask:
    """The Wall world behind mbq.env.base.Task. Task parameters: a `Layout` (or anything Layout.parse
    takes) per episode or one for all. State = proprio = the dot's (x, y)."""

    name = "wall"
    goal_sampler = "mbq.env.sample_start_goal(numpy.random.default_rng([seed, episode]), layout)"
    state_names = ("x", "y")
    proprio_index = (0, 1)
    action_dim = 2
    default_img_size = DEFAULT_IMG_SIZE

    @staticmethod
    def _layouts(params: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
        from mbq.env.base import per_episode

        lays = [Layout.parse(p) for p in per_episode(params, n)]
        return (np.array([l.wall_x for l in lays], dtype=np.int64), np.array([l.door_y for l in lays], dtype=np.int64))

    def default_params(self) -> Layout:
        return DEFAULT_LAYOUT

    def sample_params(self, rng: np.random.Generator) -> Layout:
        return sample_layout(rng)

    def parse_params(self, value: Any) -> Layout:
        return Layout.parse(None if isinstance(value, dict) and not value else value)

    def params_json(self, params: Any) -> dict:
        return self.parse_params(params).as_dict()

    def sample_start_goal(self, rng: np.random.Generator, params: Any = None) -> tuple[np.ndarray, np.ndarray]:
        return sample_start_goal(rng, params)

    def check_states(self, states: Any, params: Any = None) -> np.ndarray:
        s = _as_points(states, "a state")
        if isinstance(params, list):
            flat = s.reshape(-1, 2)
            w, d = self._layouts(params, flat.shape[0])
            for i in range(flat.shape[0]):
                check_states(flat[i], (int(w[i]), int(d[i])))
            return s
        return check_states(s, params)

    def simulate(self, starts: Any, params: Any = None) -> _WallSim:
        s = _as_points(starts, "states").reshape(-1, 2)
        w, d = self._layouts(params, s.shape[0])
        return _WallSim(s, w, d)

    def step_batch(self, states: Any, actions: Any, params: Any = None) -> np.ndarray:
        s = _as_points(states, "states")
        w, d = self._layouts(params, s.reshape(-1, 2).shape[0])
        return step_batch(s, actions, w, d)

    def render_batch(self, states: Any, img_size: int = DEFAULT_IMG_SIZE, params: Any = None) -> np.ndarray:
        s = _as_points(states, "states").reshape(-1, 2)
        w, d = self._layouts(params, s.shape[0])
        return render_batch(s, img_size, w, d)

    # The planner's own arithmetic (np.linalg.norm), so planning through the Task is bit for bit what it
    # was before Tasks; `distance` / `is_success` above agree to the last bit or so.
    def is_success(self, states: Any, goals: Any) -> np.ndarray:
        return self.distance(states, goals) < SUCCESS_RADIUS

    def distance(self, states: Any, goals: Any) -> np.ndarray:
        return np.linalg.norm(np.asarray(states, np.float64) - np.asarray(goals, np.float64), axis=-1)

    def proprio(self, states: Any) -> np.ndarray:
        return np.asarray(states)[..., list(self.proprio_index)]
