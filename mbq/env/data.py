"""Wall training data: random-walk trajectories, door-passing trajectories, images, statistics.

Recipe (dino-wm.md section 1, the original's in-repo online generator):
    a bias heading theta ~ U[0, 2 pi) per episode; each step's heading is theta plus von Mises noise
    (concentration 5); the step length ~ truncated normal (mean 1.0, sd 0.4, bounds [0.2, 1.8]);
    action = (cos, sin) * length, executed through `step_batch` (the dot moves by 2 * action, walls
    stop it). Start states are uniform over the free arena (both rooms and the door passage).

Door-passing episodes (a share `door_share` of the episodes). The original publishes no generator for
them, so mbq builds them closed-loop, which stays reliable with collisions in the way:
    1. choose the side to start from (50 %), a crossing row y_c ~ U[D - 2.5, D + 2.5] (1.5 px inside
       the door edges) and two waypoints on that row, A just in front of the door (1 px outside the
       wall face on the start side) and B just behind it (1.5 px outside the far face);
    2. start k steps away from A, k ~ U{0, ..., T - 6} (so the crossing, about 5 steps, fits into the
       episode), at distance 2 k * U[0.8, 1.0] in a direction within +-69 degrees of straight away
       from the wall, clipped into the start room;
    3. steer: each step's heading points at the current waypoint (A until the dot is level with it,
       then B until it has passed B) plus the same von Mises noise, with the same step lengths; after
       B the walk continues with a bias heading within +-57 degrees of straight away from the wall.
An episode counts as crossing when its states visit both rooms; door episodes that fail to cross are
redrawn (at most 5 rounds; any left are kept and flagged). The `crossed` flag is stored for every
episode, so users can see how many random walks cross by chance, too.

File format: one safetensors file. Tensors: visual uint8 (N, T+1, S, S, 3), states float64
(N, T+1, 2), actions float32 (N, T, 2) (the states are exactly the float32 actions replayed through
step_batch), layouts int32 (N, 2) (W, D), door and crossed uint8 (N,), and the normalisation
statistics action_mean, action_std, proprio_mean, proprio_std float32 (2,) over all episodes of the
file. Metadata: the generator's settings and a sha256 content hash over the tensors, verified on load.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import truncnorm

from mbq import __version__
from mbq.env.wall import (
    BORDER_MAX,
    BORDER_MIN,
    DEFAULT_IMG_SIZE,
    DEFAULT_LAYOUT,
    DOOR_HALF,
    WALL_HALF,
    Layout,
    render_batch,
    sample_layout,
    step_batch,
)
from mbq.env.datafile import content_hash, read_tensors, write_tensors
from mbq.errors import InputError

FORMAT = "mbq-wall-dataset"
FORMAT_VERSION = "1"
KAPPA = 5.0  # von Mises concentration of the heading noise
STEP_MEAN, STEP_SD, STEP_MIN, STEP_MAX = 1.0, 0.4, 0.2, 1.8
DEFAULT_EPISODES = 1920  # the released dataset's size
DEFAULT_LENGTH = 16  # actions per episode (17 states), the recipe's episode length
DEFAULT_DOOR_SHARE = 0.3
_MARGIN = 0.5  # start states keep this far from the lines
_CROSS_STEPS = 6  # steps reserved for the crossing when placing a door episode's start
_DOOR_ROUNDS = 5

ProgressFn = Callable[[str, int, int], None]  # (stage, done, total)

_TENSORS = (
    "visual",
    "states",
    "actions",
    "layouts",
    "door",
    "crossed",
    "action_mean",
    "action_std",
    "proprio_mean",
    "proprio_std",
)


@dataclass(frozen=True)
class NormStats:
    """Mean and standard deviation of raw actions and proprio, each float32 (2,)."""

    action_mean: np.ndarray
    action_std: np.ndarray
    proprio_mean: np.ndarray
    proprio_std: np.ndarray

    def as_dict(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)] for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NormStats":
        return cls(**{k: np.asarray(d[k], dtype=np.float32) for k in cls.__dataclass_fields__})


def compute_stats(actions: np.ndarray, states: np.ndarray) -> NormStats:
    """Statistics over all given steps: actions (N, T, 2), states (N, T+1, 2) (e.g. a training split).

    A standard deviation below 1e-6 (a constant coordinate) is stored as 1 so z-scoring stays finite.
    """
    a = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(states, dtype=np.float64).reshape(-1, 2)

    def sd(x: np.ndarray) -> np.ndarray:
        v = x.std(axis=0)
        return np.where(v < 1e-6, 1.0, v).astype(np.float32)

    return NormStats(a.mean(axis=0).astype(np.float32), sd(a), s.mean(axis=0).astype(np.float32), sd(s))


@dataclass(frozen=True)
class WallDataset:
    """A generated dataset (see the module docstring for shapes). `proprio` = states as float32."""

    visual: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    layouts: np.ndarray
    door: np.ndarray
    crossed: np.ndarray
    stats: NormStats
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def proprio(self) -> np.ndarray:
        return self.states.astype(np.float32)

    @property
    def n_episodes(self) -> int:
        return int(self.actions.shape[0])

    @property
    def length(self) -> int:
        """Actions per episode (episodes have length + 1 frames)."""
        return int(self.actions.shape[1])

    @property
    def img_size(self) -> int:
        return int(self.visual.shape[2])

    @cached_property
    def content_hash(self) -> str:
        """sha256 of the tensors (the arrays are treated as read-only once the dataset exists)."""
        return content_hash(self._tensors())

    def _tensors(self) -> dict[str, np.ndarray]:
        return {
            "visual": self.visual,
            "states": self.states,
            "actions": self.actions,
            "layouts": self.layouts,
            "door": self.door,
            "crossed": self.crossed,
            "action_mean": self.stats.action_mean,
            "action_std": self.stats.action_std,
            "proprio_mean": self.stats.proprio_mean,
            "proprio_std": self.stats.proprio_std,
        }


def _step_lengths(rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
    a, b = (STEP_MIN - STEP_MEAN) / STEP_SD, (STEP_MAX - STEP_MEAN) / STEP_SD
    return truncnorm.rvs(a, b, loc=STEP_MEAN, scale=STEP_SD, size=size, random_state=rng)


def _free_starts(rng: np.random.Generator, w: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Uniform states over the free arena (outside the wall, inside the borders), by rejection."""
    n = w.shape[0]
    out = np.empty((n, 2))
    todo = np.arange(n)
    while todo.size:
        p = rng.uniform(BORDER_MIN + _MARGIN, BORDER_MAX - _MARGIN, size=(todo.size, 2))
        x, y = p[:, 0], p[:, 1]
        ww, dd = w[todo], d[todo]
        bad = (
            (x >= ww - WALL_HALF - _MARGIN) & (x <= ww + WALL_HALF + _MARGIN) & ((y < dd - DOOR_HALF) | (y > dd + DOOR_HALF))
        )
        out[todo[~bad]] = p[~bad]
        todo = todo[bad]
    return out


def _simulate(
    rng: np.random.Generator, w: np.ndarray, d: np.ndarray, door: np.ndarray, length: int
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate episodes (random walks, door-steered where `door`); returns states, float32 actions."""
    n = w.shape[0]
    xl, xr = w - WALL_HALF, w + WALL_HALF
    # every draw is made up front in a fixed order, so a seed fixes the whole dataset
    bias = rng.uniform(0.0, 2 * np.pi, size=n)
    noise = rng.vonmises(0.0, KAPPA, size=(n, length))
    lengths = _step_lengths(rng, (n, length))
    starts = _free_starts(rng, w, d)
    # door-passing construction (drawn for every episode, used where `door`)
    u = np.where(rng.uniform(size=n) < 0.5, 1.0, -1.0)  # +1: start left, travel right
    y_c = d + rng.uniform(-2.5, 2.5, size=n)
    ax = np.where(u > 0, xl - 1.0, xr + 1.0)
    bx = np.where(u > 0, xr + 1.5, xl - 1.5)
    k = np.floor(rng.uniform(size=n) * (max(length - _CROSS_STEPS, 0) + 1))
    r = 2.0 * k * rng.uniform(0.8, 1.0, size=n)
    phi = np.where(u > 0, np.pi, 0.0) + rng.uniform(-1.2, 1.2, size=n)
    after = np.where(u > 0, 0.0, np.pi) + rng.uniform(-1.0, 1.0, size=n)
    sx = np.where(u > 0, np.clip(ax + r * np.cos(phi), BORDER_MIN + _MARGIN, xl - _MARGIN),
                  np.clip(ax + r * np.cos(phi), xr + _MARGIN, BORDER_MAX - _MARGIN))
    sy = np.clip(y_c + r * np.sin(phi), BORDER_MIN + _MARGIN, BORDER_MAX - _MARGIN)
    starts = np.where(door[:, None], np.stack([sx, sy], axis=1), starts)

    states = np.empty((n, length + 1, 2))
    actions = np.empty((n, length, 2), dtype=np.float32)
    states[:, 0] = starts
    phase = np.zeros(n, dtype=np.int8)  # 0: to A, 1: to B, 2: free
    for t in range(length):
        p = states[:, t]
        phase = np.where((phase == 0) & (u * (p[:, 0] - ax) >= -0.5), 1, phase)
        phase = np.where((phase == 1) & (u * (p[:, 0] - bx) >= 0.0), 2, phase)
        tx = np.where(phase == 0, ax, bx)
        steer = np.arctan2(y_c - p[:, 1], tx - p[:, 0])
        heading = np.where(door & (phase < 2), steer, np.where(door, after, bias)) + noise[:, t]
        a = (np.stack([np.cos(heading), np.sin(heading)], axis=1) * lengths[:, t : t + 1]).astype(np.float32)
        actions[:, t] = a
        states[:, t + 1] = step_batch(p, a.astype(np.float64), w, d)
    return states, actions


def _crossed(states: np.ndarray, w: np.ndarray) -> np.ndarray:
    x = states[:, :, 0]
    return np.any(x < (w - WALL_HALF)[:, None], axis=1) & np.any(x > (w + WALL_HALF)[:, None], axis=1)


def generate_dataset(
    episodes: int = DEFAULT_EPISODES,
    length: int = DEFAULT_LENGTH,
    seed: int = 0,
    img_size: int = DEFAULT_IMG_SIZE,
    door_share: float = DEFAULT_DOOR_SHARE,
    random_layout: bool = False,
    layout: Any = None,
    progress: ProgressFn | None = None,
) -> WallDataset:
    """Generate a Wall dataset (pure; the CLI writes it with `save_dataset`).

    episodes: N >= 1; length: T >= 1 actions per episode (T + 1 frames); seed: the only source of
    randomness (numpy Generator from it); img_size: image side; door_share in [0, 1]: share of
    door-passing episodes; random_layout: a layout per episode (W in [20, 45), D in [10, 55)), else
    `layout` (default W=32, D=30) for all. progress(stage, done, total) is called as work proceeds,
    with stage "simulate" and then "render" (done/total in frames).
    """
    for name, v, lo in (("episodes", episodes, 1), ("length", length, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise InputError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(door_share, (int, float)) and 0.0 <= float(door_share) <= 1.0):
        raise InputError(f"door_share must be a number in [0, 1], got {door_share!r}")
    if random_layout and layout is not None:
        raise InputError("give either a fixed layout or random_layout, not both")
    report = progress or (lambda stage, done, total: None)
    rng = np.random.default_rng(seed)
    n, t_len = int(episodes), int(length)

    if random_layout:
        lays = [sample_layout(rng) for _ in range(n)]
        layouts = np.array([[lay.wall_x, lay.door_y] for lay in lays], dtype=np.int32)
    else:
        lay = Layout.parse(layout) if layout is not None else DEFAULT_LAYOUT
        layouts = np.tile(np.array([lay.wall_x, lay.door_y], dtype=np.int32), (n, 1))
    w, d = layouts[:, 0].astype(np.float64), layouts[:, 1].astype(np.float64)
    n_door = int(round(float(door_share) * n))
    door = np.zeros(n, dtype=bool)
    door[rng.permutation(n)[:n_door]] = True

    report("simulate", 0, n)
    states, actions = _simulate(rng, w, d, door, t_len)
    crossed = _crossed(states, w)
    for _ in range(_DOOR_ROUNDS):
        redo = np.flatnonzero(door & ~crossed)
        if redo.size == 0:
            break
        s2, a2 = _simulate(rng, w[redo], d[redo], door[redo], t_len)
        states[redo], actions[redo] = s2, a2
        crossed[redo] = _crossed(s2, w[redo])
    report("simulate", n, n)

    frames = states.reshape(-1, 2)
    fw, fd = np.repeat(layouts[:, 0], t_len + 1), np.repeat(layouts[:, 1], t_len + 1)
    visual = np.empty((frames.shape[0], img_size, img_size, 3), dtype=np.uint8)
    block = 8192
    for lo in range(0, frames.shape[0], block):
        hi = min(frames.shape[0], lo + block)
        visual[lo:hi] = render_batch(frames[lo:hi], img_size, fw[lo:hi], fd[lo:hi])
        report("render", hi, frames.shape[0])
    visual = visual.reshape(n, t_len + 1, img_size, img_size, 3)

    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "mbq_version": __version__,
        "episodes": str(n),
        "length": str(t_len),
        "seed": str(int(seed)),
        "img_size": str(img_size),
        "door_share": repr(float(door_share)),
        "random_layout": str(bool(random_layout)).lower(),
        "layout": "random" if random_layout else json.dumps({"W": int(layouts[0, 0]), "D": int(layouts[0, 1])}),
        "recipe": json.dumps(
            {"kappa": KAPPA, "step_mean": STEP_MEAN, "step_sd": STEP_SD, "step_bounds": [STEP_MIN, STEP_MAX]}
        ),
        "door_episodes": str(int(door.sum())),
        "door_crossed": str(int((door & crossed).sum())),
        "crossed": str(int(crossed.sum())),
    }
    return WallDataset(
        visual=visual,
        states=states,
        actions=actions,
        layouts=layouts,
        door=door.astype(np.uint8),
        crossed=crossed.astype(np.uint8),
        stats=compute_stats(actions, states),
        meta=meta,
    )


def save_dataset(ds: WallDataset, path: str | Path) -> str:
    """Write the dataset as one safetensors file with its content hash in the metadata; returns the hash."""
    return write_tensors(ds._tensors(), dict(ds.meta), path)


def load_dataset(path: str | Path) -> WallDataset:
    """Read a dataset written by `save_dataset`; IntegrityError when it is not one or fails its hash."""
    tensors, meta = read_tensors(path, FORMAT, _TENSORS, "Wall", "mbq data wall")
    stats = NormStats(*(tensors[k] for k in ("action_mean", "action_std", "proprio_mean", "proprio_std")))
    return WallDataset(
        visual=tensors["visual"],
        states=tensors["states"],
        actions=tensors["actions"],
        layouts=tensors["layouts"],
        door=tensors["door"],
        crossed=tensors["crossed"],
        stats=stats,
        meta=meta,
    )
