"""The PushT world: DINO-WM's second environment, rule by rule, on pymunk 7.

Reference: ../shared/reference/pusht.md (the facts below cite its sections). Units: pixels of a
512 x 512 world, y pointing down, radians.

World (section 1). Every world is a fresh pymunk Space: gravity (0, 0), damping 0, 10 solver
iterations; four static wall segments of radius 2 joining (5, 5), (506, 5), (506, 506), (5, 506).
Physics runs at 100 Hz (dt = 0.01 s); one control step is 10 physics steps; applying a state adds one.
Every shape has friction 0 and elasticity 0 (the original sets friction = 1 on the bodies, which
pymunk ignores, so the shapes keep pymunk's default 0).

Agent (section 2): a kinematic circle of radius 15. The action is relative, in units of 100 px: the
target is p + 100 a, fixed from the position at the start of the step, computed in float64, never
clipped. Each substep applies the PD law v <- v + dt (k_p (target - p) + k_v (0 - v)), k_p = 100,
k_v = 20, in the original's order of float operations, then steps the space by dt. Kinematic bodies
ignore damping, so the agent's velocity persists between steps; it passes through the walls (static and
kinematic bodies do not collide).

T block (section 3): a dynamic body of mass 1 with two Poly shapes in body coordinates, the bar
x in [-60, 60], y in [0, 30] and the stem x in [-15, 15], y in [30, 120] (area 6300); its moment is
3000, twice pymunk's moment of the bar about the body origin (the original adds the bar's moment to
itself); its centre of gravity is (0, 45), the plain mean of the two centroids. Damping 0 removes the
block's velocity every physics step, so it moves only while pushed (quasi-static).

State (section 4): 7 numbers, float32: [agent x, agent y, block x, block y, block angle mod 2 pi,
agent vx, agent vy]; the block position is the body origin (the middle of the bar's top edge).
Applying a state builds a fresh world as the original's reset does (shapes added at the original's
default poses), sets the agent's position and velocity, the block's angle and then its position (so the
origin lands exactly on the requested point), and steps one substep. Proprio = state[[0, 1, 5, 6]].

Success (section 5): |(g - c)[0:4]|_2 < 20 and min(d, 2 pi - d) < pi / 9 with d = |g_4 - c_4|, both
strict, kept with the original's quirk (a raw goal angle outside [0, 2 pi) can make 2 pi - d negative,
and then the angle test passes). Coverage = area(goal T at (256, 256, pi/4) intersect block T) / 6300,
computed exactly as a sum of convex polygon intersections; reward = clip(coverage / 0.95, 0, 1).

Rendering (section 4). The original draws with pygame on a 512 x 512 canvas and resizes it to 224 px
with cv2 (bilinear). mbq rasterises the same scene with numpy directly at the requested size: every
output pixel averages a K x K grid of samples of the 512-px scene (K = ceil(256 / size), at least 2), so
the pixel values differ slightly from cv2's along edges while the colours, shapes, sizes and drawing
order are the original's: white background; the goal T filled LightGreen at the fixed pose
(256, 256, pi / 4) in every frame; walls LightGray as 4-px-thick capsules; the agent a RoyalBlue disk of
radius 15 holding a radius-11 disk of (78, 126, 255); then the block, each of its two polygons filled
(143, 163, 184) with a 4-px LightSlateGray inner border (the polygons are drawn one after the other, so
the shared edge shows as a border line too). Not drawn: the red contact lines of pymunk's debug draw.

Determinism: a world is rebuilt from the state in the same order of pymunk calls every time, and
pymunk (Munk2D) is deterministic for the same sequence of calls, so the same states and actions give
bit-identical trajectories in any process (tests/test_env_pusht.py checks it in a subprocess). Whole
trajectories depend on the pymunk version (reference section 8): the pinned ones record it.

Everything here is numpy and pymunk; no randomness but the explicit RandomState the original uses.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from mbq.errors import InputError

WORLD = 512  # canvas side in pixels
SIM_HZ = 100
CONTROL_HZ = 10
DT = 1.0 / SIM_HZ
SUBSTEPS = SIM_HZ // CONTROL_HZ  # 10 physics steps per control step
K_P, K_V = 100.0, 20.0
ACTION_SCALE = 100.0  # target = p + 100 a
AGENT_RADIUS = 15.0
AGENT_INNER_RADIUS = 11.0
WALL_RADIUS = 2.0
WALL_LO, WALL_HI = 5.0, 506.0
WALLS = (((5.0, 506.0), (5.0, 5.0)), ((5.0, 5.0), (506.0, 5.0)), ((506.0, 5.0), (506.0, 506.0)), ((5.0, 506.0), (506.0, 506.0)))
BLOCK_MASS = 1.0
SCALE = 30.0
LENGTH = 4.0
# Body coordinates of the two polygons, in the original's vertex order.
BAR = ((-LENGTH * SCALE / 2, SCALE), (LENGTH * SCALE / 2, SCALE), (LENGTH * SCALE / 2, 0.0), (-LENGTH * SCALE / 2, 0.0))
STEM = ((-SCALE / 2, SCALE), (-SCALE / 2, LENGTH * SCALE), (SCALE / 2, LENGTH * SCALE), (SCALE / 2, SCALE))
BLOCK_AREA = 6300.0
GOAL_POSE = (256.0, 256.0, math.pi / 4)
AGENT_DEFAULT = (256.0, 400.0)  # where the original's reset first puts the agent and the block
BLOCK_DEFAULT = (256.0, 300.0)
STATE_DIM = 7
PROPRIO_INDEX = (0, 1, 5, 6)
STATE_NAMES = ("agent_x", "agent_y", "block_x", "block_y", "block_angle", "agent_vx", "agent_vy")
PROPRIO_NAMES = ("agent_x", "agent_y", "agent_vx", "agent_vy")
SUCCESS_POS = 20.0  # |(g - c)[0:4]| < 20
SUCCESS_ANGLE = math.pi / 9
DEFAULT_IMG_SIZE = 64
MAX_EPISODE_STEPS = 300  # what the original's gym id declares (planning bypasses it)
TWO_PI = 2.0 * math.pi
# The original's fixed normalisation statistics (reference section 7): actions are divided by 100
# (the env's units) and then z-scored with these; proprio and state likewise (in pixels, px/s).
ORIGINAL_ACTION_MEAN = (-0.0087, 0.0068)
ORIGINAL_ACTION_STD = (0.2019, 0.2002)
ORIGINAL_PROPRIO_MEAN = (236.6155, 264.5674, -2.9303, 2.5431)
ORIGINAL_PROPRIO_STD = (101.1202, 87.0112, 74.8456, 74.1401)
ORIGINAL_STATE_MEAN = (236.6155, 264.5674, 255.1307, 266.3721, 1.9584, -2.9303, 2.5431)
ORIGINAL_STATE_STD = (101.1202, 87.0112, 52.7054, 57.4971, 1.7556, 74.8456, 74.1401)
_F32_BELOW_TWO_PI = np.nextafter(np.float32(TWO_PI), np.float32(0.0))
_F32_TWO_PI_ROUNDS_UP = float(np.float32(TWO_PI)) > TWO_PI

# Colours (RGB)
WHITE = (255, 255, 255)
GOAL_GREEN = (144, 238, 144)  # LightGreen
WALL_GRAY = (211, 211, 211)  # LightGray
BLOCK_FILL = (143, 163, 184)
BLOCK_EDGE = (119, 136, 153)  # LightSlateGray
AGENT_OUTER = (65, 105, 225)  # RoyalBlue
AGENT_INNER = (78, 126, 255)
EDGE_PX = 4.0


# ------------------------------------------------------------------------------------------ input checks


def check_states(states: Any, arena: bool = True) -> np.ndarray:
    """Validate user-given PushT states: shape (..., 7), finite, agent and block inside the arena.

    The agent's position must lie in the 512 x 512 world [0, 512]; the block's origin strictly inside
    the walls (5, 506) on both axes. The angle may be any finite number (the original's random draws
    are unwrapped); velocities any finite numbers. Returns a float64 (..., 7) array.
    arena=False checks shape and finiteness only: for states the dynamics reached (the agent is never
    clipped and passes through the walls, and a block squeezed against a wall can poke its origin past
    it for a moment), which the planner hands back to fresh worlds.
    """
    try:
        s = np.asarray(states, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"a PushT state must be 7 numbers, got {states!r:.80}") from None
    if s.ndim == 0 or s.shape[-1] != STATE_DIM:
        raise InputError(
            f"a PushT state is 7 numbers {list(STATE_NAMES)}, got shape {s.shape}"
        )
    if not np.all(np.isfinite(s)):
        raise InputError("a PushT state must be finite numbers (found NaN or infinity)")
    if not arena:
        return s
    flat = s.reshape(-1, STATE_DIM)
    agent_out = np.any((flat[:, 0:2] < 0) | (flat[:, 0:2] > WORLD), axis=1)
    block_out = np.any((flat[:, 2:4] <= WALL_LO) | (flat[:, 2:4] >= WALL_HI), axis=1)
    if agent_out.any():
        i = int(np.argmax(agent_out))
        raise InputError(
            f"PushT state {i}: the agent at ({flat[i, 0]:g}, {flat[i, 1]:g}) is outside the {WORLD} x {WORLD} world"
        )
    if block_out.any():
        i = int(np.argmax(block_out))
        raise InputError(
            f"PushT state {i}: the block at ({flat[i, 2]:g}, {flat[i, 3]:g}) is outside the walls: its position must "
            f"lie strictly between {WALL_LO:g} and {WALL_HI:g} on both axes"
        )
    return s


def _check_actions(actions: Any, n: int, name: str = "actions") -> np.ndarray:
    try:
        a = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"PushT {name} must be numbers, got {actions!r:.80}") from None
    if a.shape != (n, 2):
        raise InputError(f"PushT {name} must have shape ({n}, 2) (one relative action per world), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"PushT {name} must be finite numbers (found NaN or infinity)")
    if np.any(np.abs(a) > 1e6):
        raise InputError(f"PushT {name} are too large (|a| > 1e6, i.e. targets beyond 1e8 px)")
    return a


def _check_img_size(img_size: Any) -> None:
    if isinstance(img_size, bool) or not isinstance(img_size, (int, np.integer)) or not 8 <= img_size <= 512:
        raise InputError(f"img_size must be an integer in [8, 512], got {img_size!r}")


# --------------------------------------------------------------------------------------------- physics


def _build_space() -> tuple[pymunk.Space, pymunk.Body, pymunk.Body]:
    """A fresh world in the original's order of calls: walls, agent, block (at its default poses)."""
    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    space.damping = 0.0
    walls = [pymunk.Segment(space.static_body, a, b, WALL_RADIUS) for a, b in WALLS]
    space.add(*walls)
    agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    agent.position = AGENT_DEFAULT
    circle = pymunk.Circle(agent, AGENT_RADIUS)
    space.add(agent, circle)
    moment_bar = pymunk.moment_for_poly(BLOCK_MASS, vertices=BAR)
    # The original computes the stem's moment from the bar's vertices too: moment = 2 x 1500.
    block = pymunk.Body(BLOCK_MASS, moment_bar + pymunk.moment_for_poly(BLOCK_MASS, vertices=BAR))
    bar = pymunk.Poly(block, BAR)
    stem = pymunk.Poly(block, STEM)
    block.center_of_gravity = (bar.center_of_gravity + stem.center_of_gravity) / 2
    block.position = BLOCK_DEFAULT
    block.angle = 0.0
    space.add(block, bar, stem)
    return space, agent, block


class PushTWorlds:
    """N independent PushT worlds (one pymunk Space each), stepped together.

    PushTWorlds(states): states (N, 7) (checked by `check_states`) are applied as the original's
    reset-to-state does: a fresh world per state, then one substep (arena=False: states the dynamics
    reached, checked for shape and finiteness only; see `check_states`). `states` then holds the N states
    after that substep. `step(actions)` executes one control step (10 substeps) per world from
    relative actions (N, 2) in the original's units (target = p + 100 a) and returns the new states.
    The worlds keep pymunk's contact cache between steps, as one original env does.
    """

    def __init__(self, states: Any, arena: bool = True):
        s = check_states(states, arena)
        if s.ndim != 2:
            raise InputError(f"PushTWorlds takes states of shape (N, 7), got {s.shape}")
        self._worlds = []
        for row in s.tolist():
            space, agent, block = _build_space()
            agent.position = (row[0], row[1])
            agent.velocity = (row[5], row[6])
            block.angle = row[4]
            block.position = (row[2], row[3])
            space.step(DT)
            self._worlds.append((space, agent, block))

    def __len__(self) -> int:
        return len(self._worlds)

    @property
    def states(self) -> np.ndarray:
        """(N, 7) float32 states in the original's layout (angle mod 2 pi, in [0, 2 pi))."""
        out = np.empty((len(self._worlds), STATE_DIM), dtype=np.float64)
        for i, (_, agent, block) in enumerate(self._worlds):
            ap, bp, av = agent.position, block.position, agent.velocity
            out[i] = (ap.x, ap.y, bp.x, bp.y, block.angle % TWO_PI, av.x, av.y)
        return _to_state32(out)

    def step(self, actions: Any, mask: Any = None) -> np.ndarray:
        """One control step per world. actions: (N, 2) relative, units of 100 px. mask: optional (N,)
        bool, worlds to step (the others are left untouched). Returns the (N, 7) float32 states."""
        a = _check_actions(actions, len(self._worlds))
        live = np.ones(len(self._worlds), dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        if live.shape != (len(self._worlds),):
            raise InputError(f"mask must have one entry per world ({len(self._worlds)}), got shape {live.shape}")
        for i in np.flatnonzero(live):
            space, agent, _ = self._worlds[i]
            p = agent.position
            tx = p.x + ACTION_SCALE * float(a[i, 0])
            ty = p.y + ACTION_SCALE * float(a[i, 1])
            for _ in range(SUBSTEPS):
                p, v = agent.position, agent.velocity
                # the original's Vec2d arithmetic: k_p (target - p) + k_v (0 - v), then v + acc dt
                ax = K_P * (tx - p.x) + K_V * (0.0 - v.x)
                ay = K_P * (ty - p.y) + K_V * (0.0 - v.y)
                agent.velocity = (v.x + ax * DT, v.y + ay * DT)
                space.step(DT)
        return self.states

    def block_velocities(self) -> np.ndarray:
        """(N, 3) the blocks' (vx, vy, angular velocity): not part of the state; 0 once contact ends."""
        return np.array([(b.velocity.x, b.velocity.y, b.angular_velocity) for _, _, b in self._worlds])


def _to_state32(s: np.ndarray) -> np.ndarray:
    out = s.astype(np.float32)
    if _F32_TWO_PI_ROUNDS_UP:  # an angle just below 2 pi must not round up to float32(2 pi)
        ang = out[:, 4]
        ang[ang >= np.float32(TWO_PI)] = _F32_BELOW_TWO_PI
    return out


def apply_states(states: Any) -> np.ndarray:
    """The states the original reports after applying `states` (..., 7): one substep later, float32."""
    s = check_states(states)
    return PushTWorlds(s.reshape(-1, STATE_DIM)).states.reshape(s.shape)


def rollout_batch(states: Any, actions: Any) -> np.ndarray:
    """Execute T actions from N states: states (N, 7), actions (N, T, 2) -> trajectory (N, T + 1, 7).

    The first frame is the state after applying the start (one substep, as the original's reset does),
    then one frame per control step, all in one world per episode. float32, like the original's states.
    """
    s = check_states(states)
    if s.ndim != 2:
        raise InputError(f"states must have shape (N, 7), got {s.shape}")
    try:
        a = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("PushT actions must be numbers") from None
    if a.ndim != 3 or a.shape[0] != s.shape[0] or a.shape[2] != 2:
        raise InputError(f"actions must have shape (N, T, 2) with N = {s.shape[0]}, got {a.shape}")
    worlds = PushTWorlds(s)
    traj = np.empty((s.shape[0], a.shape[1] + 1, STATE_DIM), dtype=np.float32)
    traj[:, 0] = worlds.states
    for t in range(a.shape[1]):
        traj[:, t + 1] = worlds.step(a[:, t])
    return traj


def step_batch(states: Any, actions: Any) -> np.ndarray:
    """One control step from each of N states (N, 7) under actions (N, 2) -> (N, 7) float32.

    Each world is built from its state (which adds the original's one substep) and then stepped; to
    continue a trajectory faithfully keep a `PushTWorlds` (its contact cache and no extra substep).
    """
    a = np.asarray(actions, dtype=np.float64)
    return rollout_batch(states, a[:, None] if a.ndim == 2 else a)[:, -1]


def denormalize_actions(actions: Any, mean: Any = ORIGINAL_ACTION_MEAN, std: Any = ORIGINAL_ACTION_STD) -> np.ndarray:
    """Normalised actions (..., 2) -> env actions a_n std + mean (units of 100 px: the target offset is
    100 (a_n std + mean) pixels). Defaults: the original's fixed statistics."""
    return np.asarray(actions, dtype=np.float64) * np.asarray(std, np.float64) + np.asarray(mean, np.float64)


def proprio(states: Any) -> np.ndarray:
    """Proprio = state[..., [0, 1, 5, 6]] = (agent x, agent y, agent vx, agent vy)."""
    return np.asarray(states)[..., list(PROPRIO_INDEX)]


# ------------------------------------------------------------------------------------ success, coverage


def is_success(state: Any, goal: Any) -> np.ndarray:
    """DINO-WM's PushT success per (..., 7) state against (..., 7) goals (both tests strict).

    |(g - c)[0:4]|_2 < 20 and min(d, 2 pi - d) < pi / 9 with d = |g_4 - c_4| (the original's wrap,
    which assumes angles in [0, 2 pi), kept as is).
    """
    c = np.asarray(state, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    pos = np.linalg.norm((g - c)[..., 0:4], axis=-1)
    d = np.abs(g[..., 4] - c[..., 4])
    ang = np.minimum(d, TWO_PI - d)
    return (pos < SUCCESS_POS) & (ang < SUCCESS_ANGLE)


def state_dist(state: Any, goal: Any) -> np.ndarray:
    """|g - c|_2 over all 7 numbers (the original's logged state_dist)."""
    return np.linalg.norm(np.asarray(goal, np.float64) - np.asarray(state, np.float64), axis=-1)


def block_polygons(x: float, y: float, angle: float) -> list[np.ndarray]:
    """The block's two polygons (bar, stem) in world coordinates: two (4, 2) float64 arrays."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return [np.asarray(p) @ rot.T + np.array([x, y]) for p in (BAR, STEM)]


def _clip(subject: list, clipper: np.ndarray) -> list:
    """Sutherland-Hodgman: the convex polygon `subject` clipped by the convex polygon `clipper`."""
    out = subject
    area2 = 0.0
    n = len(clipper)
    for i in range(n):
        area2 += clipper[i][0] * clipper[(i + 1) % n][1] - clipper[(i + 1) % n][0] * clipper[i][1]
    sign = 1.0 if area2 > 0 else -1.0
    for i in range(n):
        a, b = clipper[i], clipper[(i + 1) % n]
        if not out:
            break
        inp, out = out, []

        def side(p, a=a, b=b):
            return sign * ((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]))

        for j in range(len(inp)):
            p, q = inp[j], inp[(j + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _area(poly: list) -> float:
    n = len(poly)
    return abs(sum(poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1] for i in range(n))) / 2.0


def coverage(state: Any) -> np.ndarray:
    """area(goal T at (256, 256, pi/4) intersect the block's T) / area(goal T), per (..., 7) state."""
    s = np.asarray(state, dtype=np.float64)
    flat = s.reshape(-1, s.shape[-1])
    goal = block_polygons(*GOAL_POSE)
    out = np.empty(flat.shape[0])
    for k, row in enumerate(flat):
        polys = block_polygons(row[2], row[3], row[4])
        inter = sum(_area(_clip([tuple(v) for v in p], g)) for p in polys for g in goal)
        out[k] = inter / BLOCK_AREA
    return out.reshape(s.shape[:-1])


def reward(state: Any) -> np.ndarray:
    """clip(coverage / 0.95, 0, 1) (neither enters DINO-WM's success)."""
    return np.clip(coverage(state) / 0.95, 0.0, 1.0)


# ------------------------------------------------------------------------------------------ random draws


def _draw_state(rs: np.random.RandomState) -> np.ndarray:
    return np.array(
        [
            rs.randint(50, 450),
            rs.randint(50, 450),
            rs.randint(100, 400),
            rs.randint(100, 400),
            rs.randn() * 2 * np.pi - np.pi,
            0.0,
            0.0,
        ],
        dtype=np.float64,
    )


def reset_state(seed: int) -> np.ndarray:
    """The original's random reset state for env seed `seed`: agent x, y ~ randint(50, 450), block
    x, y ~ randint(100, 400), angle = 2 pi N(0, 1) - pi (unwrapped), velocities 0, drawn in that order
    from numpy's RandomState(seed). Returns (7,) float64 (before it is applied)."""
    return _draw_state(np.random.RandomState(int(seed)))


def sample_start_goal(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The original's `random_state` goal source: RandomState(seed) draws the start, then the goal,
    each as `reset_state` draws. Returns two (7,) float64 states (goal angle kept raw)."""
    rs = np.random.RandomState(int(seed))
    return _draw_state(rs), _draw_state(rs)


# -------------------------------------------------------------------------------------------- rendering

_PALETTE = np.array([WHITE, GOAL_GREEN, WALL_GRAY, AGENT_OUTER, AGENT_INNER, BLOCK_FILL, BLOCK_EDGE], dtype=np.float32)
_BG_CACHE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
_BLOCK_REACH = math.hypot(LENGTH * SCALE / 2, LENGTH * SCALE)  # farthest block point from its origin


def _samples(img_size: int) -> int:
    return max(2, -(-256 // img_size))


def _grid(img_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sample coordinates (x along columns, y along rows), the static layer (goal T, walls) and its image."""
    if img_size not in _BG_CACHE:
        k = _samples(img_size)
        m = img_size * k
        c = ((np.arange(m) + 0.5) * (WORLD / m)).astype(np.float64)
        xs, ys = c[None, :], c[:, None]
        layer = np.zeros((m, m), dtype=np.uint8)
        gx, gy, ga = GOAL_POSE
        inside = _t_masks(xs, ys, gx, gy, ga)
        layer[inside[0] | inside[2]] = 1
        for (ax, ay), (bx, by) in WALLS:  # capsules of radius 2 around each segment
            dx, dy = bx - ax, by - ay
            t = np.clip(((xs - ax) * dx + (ys - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
            d2 = (xs - ax - t * dx) ** 2 + (ys - ay - t * dy) ** 2
            layer[d2 <= WALL_RADIUS * WALL_RADIUS] = 2
        image = np.rint(_PALETTE[layer].reshape(img_size, k, img_size, k, 3).mean(axis=(1, 3))).astype(np.uint8)
        _BG_CACHE[img_size] = (c, c, layer, image)
    return _BG_CACHE[img_size]


def _t_masks(xs: np.ndarray, ys: np.ndarray, x: float, y: float, angle: float):
    """(bar inside, bar border, stem inside, stem border) boolean masks of the T at (x, y, angle)."""
    c, s = math.cos(angle), math.sin(angle)
    dx, dy = xs - x, ys - y
    u = c * dx + s * dy  # body coordinates (rotation by -angle)
    v = -s * dx + c * dy
    half = LENGTH * SCALE / 2
    bar = (np.abs(u) <= half) & (v >= 0) & (v <= SCALE)
    bar_in = bar & (np.abs(u) <= half - EDGE_PX) & (v >= EDGE_PX) & (v <= SCALE - EDGE_PX)
    stem = (np.abs(u) <= SCALE / 2) & (v >= SCALE) & (v <= LENGTH * SCALE)
    stem_in = stem & (np.abs(u) <= SCALE / 2 - EDGE_PX) & (v >= SCALE + EDGE_PX) & (v <= LENGTH * SCALE - EDGE_PX)
    return bar, bar & ~bar_in, stem, stem & ~stem_in


def _window(lo: float, hi: float, img_size: int) -> tuple[int, int]:
    """Output pixels [a, b) whose area meets the world interval [lo, hi]."""
    px = WORLD / img_size
    return max(0, int(math.floor(lo / px))), min(img_size, int(math.ceil(hi / px)) + 1)


def render_batch(states: Any, img_size: int = DEFAULT_IMG_SIZE) -> np.ndarray:
    """Render observations: states (N, 7) -> uint8 images (N, img_size, img_size, 3), H x W x RGB.

    The original's scene (see the module docstring), rasterised at img_size with K x K samples per
    pixel. Only positions and the block angle matter; velocities are not drawn. Only the output pixels
    near the agent and the block are recomputed; the rest is the cached static scene.
    """
    try:
        s = np.asarray(states, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("PushT states must be numbers") from None
    if s.ndim != 2 or s.shape[1] != STATE_DIM:
        raise InputError(f"PushT states to render must have shape (N, 7), got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise InputError("PushT states must be finite numbers (found NaN or infinity)")
    _check_img_size(img_size)
    size = int(img_size)
    cx, cy, bg, bg_img = _grid(size)
    k = _samples(size)
    out = np.broadcast_to(bg_img, (s.shape[0],) + bg_img.shape).copy()
    r_out2, r_in2 = AGENT_RADIUS**2, AGENT_INNER_RADIUS**2
    reach = _BLOCK_REACH + 1.0
    for i, row in enumerate(s):
        x_lo = min(row[0] - AGENT_RADIUS, row[2] - reach)
        x_hi = max(row[0] + AGENT_RADIUS, row[2] + reach)
        y_lo = min(row[1] - AGENT_RADIUS, row[3] - reach)
        y_hi = max(row[1] + AGENT_RADIUS, row[3] + reach)
        c0, c1 = _window(x_lo, x_hi, size)
        r0, r1 = _window(y_lo, y_hi, size)
        if c1 <= c0 or r1 <= r0:
            continue  # everything is off the canvas
        xs, ys = cx[None, c0 * k : c1 * k], cy[r0 * k : r1 * k, None]
        layer = bg[r0 * k : r1 * k, c0 * k : c1 * k].copy()
        d2 = (xs - row[0]) ** 2 + (ys - row[1]) ** 2
        layer[d2 <= r_out2] = 3
        layer[d2 <= r_in2] = 4
        bar, bar_edge, stem, stem_edge = _t_masks(xs, ys, row[2], row[3], row[4])
        layer[bar] = 5
        layer[bar_edge] = 6
        layer[stem] = 5
        layer[stem_edge] = 6
        rgb = _PALETTE[layer].reshape(r1 - r0, k, c1 - c0, k, 3).mean(axis=(1, 3))
        out[i, r0:r1, c0:c1] = np.rint(rgb).astype(np.uint8)
    return out


# ------------------------------------------------------------------------------------------- Gymnasium


class PushTEnv(gym.Env):
    """Gymnasium environment of DINO-WM's PushT (registered as "mbq/PushT-v0").

    Observation: {"visual": uint8 (img_size, img_size, 3), "proprio": float32 (4,) = (x, y, vx, vy)}.
    Action: float32 (2,), relative, in the original's units (target = agent position + 100 a), unbounded
    as in the original.
    reset(seed=..., options={"state": s}): with a 7-number state `s` the world is set to it as the
    original's reset-to-state does (one substep); otherwise the original's random reset: numpy
    RandomState(seed) draws the state (`reset_state`), where a missing seed is drawn from
    self.np_random in [0, 25536). Reward: clip(coverage / 0.95, 0, 1); terminated is always False, as in
    DINO-WM (success is judged by the planner against a goal state). info: "state" (float32 (7,), after
    the step), "coverage".
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, render_mode: str | None = None, img_size: int = DEFAULT_IMG_SIZE) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InputError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        _check_img_size(img_size)
        self.render_mode = render_mode
        self.img_size = int(img_size)
        self.observation_space = spaces.Dict(
            {
                "visual": spaces.Box(0, 255, (self.img_size, self.img_size, 3), np.uint8),
                "proprio": spaces.Box(-np.inf, np.inf, (4,), np.float32),
            }
        )
        self.action_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self._worlds: PushTWorlds | None = None
        self._state = np.zeros(STATE_DIM, dtype=np.float32)
        self._visual: np.ndarray | None = None

    def _obs(self) -> dict[str, np.ndarray]:
        self._visual = render_batch(self._state[None], self.img_size)[0]
        return {"visual": self._visual, "proprio": proprio(self._state).astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        return {"state": self._state.copy(), "coverage": float(coverage(self._state))}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"state"}
        if unknown:
            raise InputError(f"unknown reset options {sorted(unknown)}; valid: state")
        if options.get("state") is not None:
            state = check_states(options["state"])
            if state.shape != (STATE_DIM,):
                raise InputError(f"options['state'] must be 7 numbers {list(STATE_NAMES)}, got shape {state.shape}")
        else:
            env_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 25536))
            state = reset_state(env_seed)
        self._worlds = PushTWorlds(state[None])
        self._state = self._worlds.states[0]
        return self._obs(), self._info()

    def step(self, action: Any):
        if self._worlds is None:
            raise InputError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise InputError(f"a PushT action is two numbers, got shape {a.shape}")
        self._state = self._worlds.step(a[None])[0]
        info = self._info()
        return self._obs(), float(np.clip(info["coverage"] / 0.95, 0.0, 1.0)), False, False, info

    def render(self):
        if self.render_mode == "rgb_array":
            return self._visual.copy() if self._visual is not None else self._obs()["visual"].copy()
        return None


# ---- PushT as a Task (mbq.env.base)


def _draw_state_rng(rng: np.random.Generator) -> np.ndarray:
    """A reset state in the original's ranges drawn from a numpy Generator (same order as _draw_state)."""
    return np.array(
        [
            rng.integers(50, 450),
            rng.integers(50, 450),
            rng.integers(100, 400),
            rng.integers(100, 400),
            rng.standard_normal() * 2 * np.pi - np.pi,
            0.0,
            0.0,
        ],
        dtype=np.float64,
    )


class PushTTask:
    """PushT behind mbq.env.base.Task. No task parameters (None). `simulate` opens one pymunk world per
    episode (`PushTWorlds`): its `states` are the starts after the original's one applying substep."""

    name = "pusht"
    state_names = STATE_NAMES
    proprio_index = PROPRIO_INDEX
    action_dim = 2
    default_img_size = DEFAULT_IMG_SIZE

    @staticmethod
    def _no_params(params: Any) -> None:
        if isinstance(params, list):
            if any(p is not None for p in params):
                raise InputError("PushT takes no task parameters")
        elif params is not None:
            raise InputError(f"PushT takes no task parameters, got {params!r}")

    def default_params(self) -> None:
        return None

    def sample_params(self, rng: np.random.Generator) -> None:
        return None

    goal_sampler = "mbq.env.pusht_data.draw_goal(seed, episode): 25 steps along a held-out scripted trajectory"

    def parse_params(self, value: Any) -> None:
        self._no_params(None if isinstance(value, dict) and not value else value)
        return None

    def draw_goal(self, seed: int, episode: int, params: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """The stored goal source of paired episode (seed, episode): `mbq.env.pusht_data.draw_goal`
        (a goal goal_H steps along a held-out trajectory, as the original's evaluation draws them)."""
        from mbq.env.pusht_data import draw_goal

        self._no_params(params)
        g = draw_goal(int(seed), int(episode))
        return g["start"], g["goal"]

    def params_json(self, params: Any) -> dict:
        self.parse_params(params)
        return {}

    def sample_start_goal(self, rng: np.random.Generator, params: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """The `random_state` goal source's ranges (start, then goal) drawn from `rng`; the faithful
        RandomState(seed) version is `sample_start_goal(seed)` of this module."""
        self._no_params(params)
        return _draw_state_rng(rng), _draw_state_rng(rng)

    def check_states(self, states: Any, params: Any = None) -> np.ndarray:
        self._no_params(params)
        return check_states(states)

    def simulate(self, starts: Any, params: Any = None) -> PushTWorlds:
        # The planner hands over stored starts (checked when stored) and states its worlds reached
        # (the oracle replays plans from them); an agent that planning moved off the canvas is legal.
        self._no_params(params)
        return PushTWorlds(starts, arena=False)

    def step_batch(self, states: Any, actions: Any, params: Any = None) -> np.ndarray:
        self._no_params(params)
        return step_batch(states, actions)

    def render_batch(self, states: Any, img_size: int = DEFAULT_IMG_SIZE, params: Any = None) -> np.ndarray:
        self._no_params(params)
        return render_batch(states, img_size)

    def is_success(self, states: Any, goals: Any) -> np.ndarray:
        return is_success(states, goals)

    def distance(self, states: Any, goals: Any) -> np.ndarray:
        return state_dist(states, goals)

    def proprio(self, states: Any) -> np.ndarray:
        return proprio(states)


__all__ = [
    "DEFAULT_IMG_SIZE",
    "PROPRIO_INDEX",
    "STATE_DIM",
    "STATE_NAMES",
    "PushTEnv",
    "PushTTask",
    "PushTWorlds",
    "apply_states",
    "check_states",
    "coverage",
    "denormalize_actions",
    "is_success",
    "proprio",
    "render_batch",
    "reset_state",
    "rollout_batch",
    "sample_start_goal",
    "state_dist",
    "step_batch",
]
