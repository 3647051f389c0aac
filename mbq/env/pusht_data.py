"""PushT training data and goals: random and scripted-pushing trajectories, images, statistics.

The original trains on human demonstrations (pusht_noise), which are not available here, so mbq makes
its own trajectories in the faithful world (mbq.env.pusht), from two policies, mixed per episode:

* random: i.i.d. relative actions a ~ N(0, 0.2^2) per axis (the original's action std is about 0.2,
  i.e. 20 px), the target p + 100 a kept inside [15, 497]^2 so the agent stays in the arena;
* scripted pushing: pick a point on the T's outline (uniform over its perimeter, in block coordinates)
  and its outward normal; walk the agent to 23 px outside that point (agent radius 15 + 8 px), then push
  along the inward normal towards 25 px inside the point for 3..9 steps, re-reading the point from the
  block's current pose every step; then pick another point. A step's offset is capped at 25 px, Gaussian
  noise of sd 0.03 (3 px) is added, and an approach that takes over 20 steps gives up and picks anew.
  With ``burst_share`` b > 0, each arrival at a contact point is followed, with probability b, by a
  burst of random actions (the random policy's, for as many steps as the push would take) instead of
  the push: glancing and sliding contacts of the kind the planner's sampled action sequences make
  near the block, which deliberate pushes along a normal never show. b = 0 (the default) draws
  nothing extra, so its data is the data of earlier versions, byte for byte.

Start states are drawn in the original's reset ranges (agent x, y in 50..449, block x, y in 100..399,
angle 2 pi N(0, 1) - pi, velocities 0) from the same numpy Generator. An episode "moves the block" when
the block's position ever leaves its start by more than 1 px or its angle by more than 0.01 rad.

Every draw comes from one numpy Generator seeded by `seed`; the stored states are exactly the stored
float32 actions replayed through mbq.env.pusht (one world per episode).

File format: one safetensors file. Tensors: visual uint8 (N, T+1, S, S, 3), states float32 (N, T+1, 7),
actions float32 (N, T, 2) in env units (100 px), scripted and moved uint8 (N,), and the statistics
action_mean/std (2,), proprio_mean/std (4,), state_mean/std (7,) float32 over all episodes. Metadata:
the settings, the pymunk version and a sha256 content hash over the tensors, verified on load.

Goals (`draw_goal`) follow the original's dset goal source: a held-out trajectory (one scripted episode
drawn from a Generator keyed by (seed, episode), a stream no dataset seed uses), an offset uniform in
[0, T - 25], start = its state there, and the goal = the state after replaying its next 25 actions
(goal_H 5 x frameskip 5) in a fresh world from that start, as the original replays dataset actions.
A draw whose start or goal fails `check_states` (a block squeezed against a wall can push its origin
past it for a moment) is replaced by the next draw from the same Generator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from mbq import __version__
from mbq.env import pusht as P
from mbq.env.datafile import content_hash, read_tensors, write_tensors
from mbq.errors import InputError

FORMAT = "mbq-pusht-dataset"
FORMAT_VERSION = "1"
DEFAULT_EPISODES = 400
DEFAULT_LENGTH = 50
DEFAULT_SCRIPTED_SHARE = 0.7
RANDOM_STD = 0.2
TARGET_LO, TARGET_HI = 15.0, 497.0
APPROACH_GAP = P.AGENT_RADIUS + 8.0
PUSH_DEPTH = 25.0
PUSH_STEPS = (3, 10)  # integers in [3, 10)
MAX_OFFSET = 0.25  # 25 px per step at most
POLICY_NOISE = 0.03
APPROACH_TIMEOUT = 20
MOVE_EPS_POS, MOVE_EPS_ANGLE = 1.0, 0.01
GOAL_STEPS = 25  # goal_H 5 x frameskip 5
GOAL_TRAJ_LENGTH = 50
_GOAL_KEY = 0x9057  # keeps goal trajectories off every dataset's stream
_GOAL_TRIES = 20

ProgressFn = Callable[[str, int, int], None]

# The T's outline in body coordinates: (start, end, outward normal) per edge.
_EDGES = np.array(
    [
        [[-60, 0], [60, 0], [0, -1]],  # bar top
        [[60, 0], [60, 30], [1, 0]],  # bar right
        [[60, 30], [15, 30], [0, 1]],  # bar bottom right
        [[15, 30], [15, 120], [1, 0]],  # stem right
        [[15, 120], [-15, 120], [0, 1]],  # stem bottom
        [[-15, 120], [-15, 30], [-1, 0]],  # stem left
        [[-15, 30], [-60, 30], [0, 1]],  # bar bottom left
        [[-60, 30], [-60, 0], [-1, 0]],  # bar left
    ],
    dtype=np.float64,
)
_EDGE_LEN = np.linalg.norm(_EDGES[:, 1] - _EDGES[:, 0], axis=1)

_TENSORS = (
    "visual", "states", "actions", "scripted", "moved",
    "action_mean", "action_std", "proprio_mean", "proprio_std", "state_mean", "state_std",
)


@dataclass(frozen=True)
class PushTStats:
    """Means and standard deviations of actions (2,), proprio (4,) and states (7,), float32."""

    action_mean: np.ndarray
    action_std: np.ndarray
    proprio_mean: np.ndarray
    proprio_std: np.ndarray
    state_mean: np.ndarray
    state_std: np.ndarray

    def as_dict(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)] for k in self.__dataclass_fields__}


def compute_stats(actions: np.ndarray, states: np.ndarray) -> PushTStats:
    """Statistics over every step: actions (N, T, 2), states (N, T+1, 7); a std below 1e-6 is stored as 1."""
    a = np.asarray(actions, np.float64).reshape(-1, 2)
    s = np.asarray(states, np.float64).reshape(-1, P.STATE_DIM)
    p = s[:, list(P.PROPRIO_INDEX)]

    def ms(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sd = x.std(axis=0)
        return x.mean(axis=0).astype(np.float32), np.where(sd < 1e-6, 1.0, sd).astype(np.float32)

    return PushTStats(*ms(a), *ms(p), *ms(s))


@dataclass(frozen=True)
class PushTDataset:
    """A generated PushT dataset (shapes in the module docstring). proprio = states[..., [0, 1, 5, 6]]."""

    visual: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    scripted: np.ndarray
    moved: np.ndarray
    stats: PushTStats
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def proprio(self) -> np.ndarray:
        return P.proprio(self.states).astype(np.float32)

    @property
    def n_episodes(self) -> int:
        return int(self.actions.shape[0])

    @property
    def length(self) -> int:
        return int(self.actions.shape[1])

    @property
    def img_size(self) -> int:
        return int(self.visual.shape[2])

    @cached_property
    def content_hash(self) -> str:
        return content_hash(self._tensors())

    def _tensors(self) -> dict[str, np.ndarray]:
        t = {"visual": self.visual, "states": self.states, "actions": self.actions, "scripted": self.scripted,
             "moved": self.moved}
        t.update({k: getattr(self.stats, k) for k in self.stats.__dataclass_fields__})
        return t


def _rot(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (N, 2, 2)


def _pick_contacts(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points on the T's outline (uniform over its perimeter) and their outward normals, body frame."""
    edge = rng.choice(len(_EDGES), size=n, p=_EDGE_LEN / _EDGE_LEN.sum())
    t = rng.uniform(size=n)[:, None]
    e = _EDGES[edge]
    return e[:, 0] + t * (e[:, 1] - e[:, 0]), e[:, 2].copy()


class _Pusher:
    """The scripted pushing policy for N episodes (see the module docstring)."""

    def __init__(self, rng: np.random.Generator, n: int, burst_share: float = 0.0):
        self.rng, self.n, self.burst_share = rng, n, float(burst_share)
        self.point, self.normal = _pick_contacts(rng, n)
        self.phase = np.zeros(n, dtype=np.int8)  # 0: approach, 1: push
        self.burst = np.zeros(n, dtype=bool)  # this contact's push is a burst of random actions
        self.left = np.zeros(n, dtype=np.int64)
        self.age = np.zeros(n, dtype=np.int64)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        s = states.astype(np.float64)
        p, pos, rot = s[:, 0:2], s[:, 2:4], _rot(s[:, 4])
        c_w = pos + np.einsum("nij,nj->ni", rot, self.point)
        n_w = np.einsum("nij,nj->ni", rot, self.normal)
        approach = c_w + n_w * APPROACH_GAP
        arrived = (self.phase == 0) & (np.linalg.norm(p - approach, axis=1) < 6.0)
        self.left = np.where(arrived, self.rng.integers(*PUSH_STEPS, size=self.n), self.left)
        self.phase = np.where(arrived, 1, self.phase)
        if self.burst_share > 0.0:  # drawn only when asked for: b = 0 keeps the earlier streams
            self.burst = np.where(arrived, self.rng.uniform(size=self.n) < self.burst_share, self.burst)
        target = np.where((self.phase == 1)[:, None], c_w - n_w * PUSH_DEPTH, approach)
        offset = (np.clip(target, TARGET_LO, TARGET_HI) - p) / P.ACTION_SCALE
        norm = np.linalg.norm(offset, axis=1, keepdims=True)
        offset = offset * np.minimum(1.0, MAX_OFFSET / np.maximum(norm, 1e-12))
        offset = offset + self.rng.normal(0.0, POLICY_NOISE, size=offset.shape)
        if self.burst_share > 0.0:
            bursting = ((self.phase == 1) & self.burst)[:, None]
            offset = np.where(bursting, _random_actions(self.rng, states), offset)
        self.left = np.where(self.phase == 1, self.left - 1, self.left)
        self.age = np.where(self.phase == 0, self.age + 1, 0)
        redo = ((self.phase == 1) & (self.left <= 0)) | ((self.phase == 0) & (self.age > APPROACH_TIMEOUT))
        if redo.any():
            pt, nm = _pick_contacts(self.rng, int(redo.sum()))
            self.point[redo], self.normal[redo] = pt, nm
            self.phase[redo], self.age[redo] = 0, 0
        return offset


def _random_actions(rng: np.random.Generator, states: np.ndarray) -> np.ndarray:
    p = states[:, 0:2].astype(np.float64)
    a = rng.normal(0.0, RANDOM_STD, size=p.shape)
    return (np.clip(p + P.ACTION_SCALE * a, TARGET_LO, TARGET_HI) - p) / P.ACTION_SCALE


def _draw_starts(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([P._draw_state_rng(rng) for _ in range(n)])


def simulate(
    rng: np.random.Generator, scripted: np.ndarray, length: int, burst_share: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories of N episodes (scripted (N,) bool picks the policy; burst_share: see the module
    docstring): states float32 (N, T+1, 7) and the float32 actions (N, T, 2) that produced them; all
    draws from `rng`."""
    n = scripted.shape[0]
    starts = _draw_starts(rng, n)
    worlds = P.PushTWorlds(starts)
    pusher = _Pusher(rng, n, burst_share)
    states = np.empty((n, length + 1, P.STATE_DIM), dtype=np.float32)
    actions = np.empty((n, length, 2), dtype=np.float32)
    states[:, 0] = worlds.states
    for t in range(length):
        cur = states[:, t]
        a = np.where(scripted[:, None], pusher(cur), _random_actions(rng, cur)).astype(np.float32)
        actions[:, t] = a
        states[:, t + 1] = worlds.step(a.astype(np.float64))
    return states, actions


def render_frames(
    frames: np.ndarray, img_size: int, workers: int = 1, progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """P.render_batch over (M, 7) states in blocks of 1024 frames, in `workers` processes when > 1
    (spawned, so no parent state such as torch's thread pools is inherited); progress(done, total)."""
    report = progress or (lambda done, total: None)
    total = frames.shape[0]
    visual = np.empty((total, img_size, img_size, 3), dtype=np.uint8)
    blocks = [(lo, min(total, lo + 1024)) for lo in range(0, total, 1024)]
    if workers <= 1 or len(blocks) <= 1:
        for lo, hi in blocks:
            visual[lo:hi] = P.render_batch(frames[lo:hi], img_size)
            report(hi, total)
        return visual
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    done = 0
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(int(workers), len(blocks)), mp_context=ctx) as pool:
        futures = {pool.submit(P.render_batch, frames[lo:hi], img_size): (lo, hi) for lo, hi in blocks}
        for fut in as_completed(futures):
            lo, hi = futures[fut]
            visual[lo:hi] = fut.result()
            done += hi - lo
            report(done, total)
    return visual


def moved_block(states: np.ndarray) -> np.ndarray:
    """(N, T+1, 7) -> (N,) bool: the block left its start pose by > 1 px or > 0.01 rad at some step."""
    s = np.asarray(states, np.float64)
    dpos = np.linalg.norm(s[:, :, 2:4] - s[:, :1, 2:4], axis=-1).max(axis=1)
    d = np.abs(s[:, :, 4] - s[:, :1, 4])
    dang = np.minimum(d, 2 * np.pi - d).max(axis=1)
    return (dpos > MOVE_EPS_POS) | (dang > MOVE_EPS_ANGLE)


def generate_dataset(
    episodes: int = DEFAULT_EPISODES,
    length: int = DEFAULT_LENGTH,
    seed: int = 0,
    img_size: int = P.DEFAULT_IMG_SIZE,
    scripted_share: float = DEFAULT_SCRIPTED_SHARE,
    progress: ProgressFn | None = None,
    workers: int = 1,
    burst_share: float = 0.0,
) -> PushTDataset:
    """Generate a PushT dataset (pure; `save_dataset` writes it).

    episodes N >= 1, length T >= 1 actions per episode (T + 1 frames), seed: the only randomness,
    img_size: image side, scripted_share in [0, 1]: the share of scripted-pushing episodes (the rest take
    random actions), burst_share in [0, 1]: the share of the scripted policy's contacts followed by a
    burst of random actions instead of a push (module docstring). progress(stage, done, total): stages
    "simulate" (steps) and "render" (frames).
    workers: processes that render the frames (rendering is most of the time; the simulation stays in
    this process). Rendering is a pure function of the states, so any number of workers gives the same
    dataset, byte for byte.
    """
    for name, v, lo in (("episodes", episodes, 1), ("length", length, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise InputError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(scripted_share, (int, float)) and 0.0 <= float(scripted_share) <= 1.0):
        raise InputError(f"scripted_share must be a number in [0, 1], got {scripted_share!r}")
    if isinstance(burst_share, bool) or not (
        isinstance(burst_share, (int, float)) and 0.0 <= float(burst_share) <= 1.0
    ):
        raise InputError(f"burst_share must be a number in [0, 1], got {burst_share!r}")
    P._check_img_size(img_size)
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise InputError(f"workers must be an integer >= 1, got {workers!r}")
    report = progress or (lambda stage, done, total: None)
    rng = np.random.default_rng(int(seed))
    n, t_len = int(episodes), int(length)
    scripted = np.zeros(n, dtype=bool)
    scripted[rng.permutation(n)[: int(round(float(scripted_share) * n))]] = True
    report("simulate", 0, n)
    states, actions = simulate(rng, scripted, t_len, float(burst_share))
    report("simulate", n, n)
    moved = moved_block(states)
    visual = render_frames(states.reshape(-1, P.STATE_DIM), img_size, workers, lambda done, total: report("render", done, total))
    import pymunk

    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "mbq_version": __version__,
        "pymunk_version": pymunk.version,
        "episodes": str(n),
        "length": str(t_len),
        "seed": str(int(seed)),
        "img_size": str(img_size),
        "scripted_share": repr(float(scripted_share)),
        **({"burst_share": repr(float(burst_share))} if burst_share else {}),
        "scripted": str(int(scripted.sum())),
        "moved": str(int(moved.sum())),
        "moved_scripted": str(int((moved & scripted).sum())),
        "moved_random": str(int((moved & ~scripted).sum())),
    }
    return PushTDataset(
        visual=visual.reshape(n, t_len + 1, img_size, img_size, 3),
        states=states,
        actions=actions,
        scripted=scripted.astype(np.uint8),
        moved=moved.astype(np.uint8),
        stats=compute_stats(actions, states),
        meta=meta,
    )


def save_dataset(ds: PushTDataset, path: str | Path) -> str:
    """Write the dataset as one safetensors file with its content hash in the metadata; returns the hash."""
    return write_tensors(ds._tensors(), dict(ds.meta), path)


def load_dataset(path: str | Path) -> PushTDataset:
    """Read a dataset written by `save_dataset`; IntegrityError when it is not one or fails its hash."""
    tensors, meta = read_tensors(path, FORMAT, _TENSORS, "PushT", "mbq data pusht")
    stats = PushTStats(*(tensors[k] for k in ("action_mean", "action_std", "proprio_mean", "proprio_std", "state_mean", "state_std")))
    return PushTDataset(
        visual=tensors["visual"], states=tensors["states"], actions=tensors["actions"],
        scripted=tensors["scripted"], moved=tensors["moved"], stats=stats, meta=meta,
    )


def draw_goal(seed: int, episode: int, goal_steps: int = GOAL_STEPS, length: int = GOAL_TRAJ_LENGTH) -> dict[str, Any]:
    """Start and goal states of paired episode (seed, episode), the original's dset way (module docstring).

    Returns {"start": (7,) float64, "goal": (7,) float64, "offset": int, "moved": bool (the replay moved
    the block), "actions": (goal_steps, 2) float64, the replayed actions (env units) that lead from start
    to goal}. The start is the held-out trajectory's stored state (planning applies it, one substep).
    """
    if seed < 0 or episode < 0:
        raise InputError(f"seeds and episodes must be >= 0 (got seed {seed}, episode {episode})")
    if not 1 <= goal_steps <= length:
        raise InputError(f"goal_steps must be in [1, {length}], got {goal_steps}")
    rng = np.random.default_rng([int(seed), int(episode), _GOAL_KEY])
    for _ in range(_GOAL_TRIES):
        states, actions = simulate(rng, np.ones(1, dtype=bool), length)
        offset = int(rng.integers(0, length - goal_steps + 1))
        start = states[0, offset].astype(np.float64)
        replay = P.rollout_batch(start[None], actions[:, offset : offset + goal_steps].astype(np.float64))
        goal = replay[0, -1].astype(np.float64)
        try:  # a block squeezed against a wall can poke its origin past it for a moment: draw again
            P.check_states(np.stack([start, goal]))
        except InputError:
            continue
        return {
            "start": start, "goal": goal, "offset": offset, "moved": bool(moved_block(replay)[0]),
            "actions": actions[0, offset : offset + goal_steps].astype(np.float64),
        }
    raise InputError(f"no valid PushT goal for seed {seed}, episode {episode} in {_GOAL_TRIES} draws")


__all__ = [
    "PushTDataset", "PushTStats", "compute_stats", "draw_goal", "generate_dataset", "load_dataset",
    "moved_block", "render_frames", "save_dataset", "simulate",
]
