"""Frozen plain records of what is stored: what `Registry` methods hand out instead of table rows.

The records that the statistics and the report consume (`EpisodeRecord`, `RunRecord`, `VariantInfo`)
live in `mbq.records`; these are the registry's own bookkeeping (a run's state, a stored goal, a stored
variant's configuration, a stored episode's measurements), read by the planning loop and the CLI.
Each is built from its table row by `of(row)`; JSON columns arrive parsed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any


def _loads(text: str | None, default: Any) -> Any:
    return json.loads(text) if text else default


def _state(text: str | None) -> tuple[float, ...] | None:
    return None if text is None else tuple(float(v) for v in json.loads(text))


def run_machines(machine_json: str | None) -> list[dict[str, Any]]:
    """runs.machine_json -> the list of machine records ([] when not recorded)."""
    if not machine_json:
        return []
    try:
        got = json.loads(machine_json)
    except ValueError:
        return []
    return [m for m in got if isinstance(m, dict)] if isinstance(got, list) else []


_ACTIONS_MAGIC = b"MBQA"  # a blob of another width than 2 starts with it and the width (<u4)


def pack_actions(actions: Any) -> bytes:
    """(T, A) raw env actions -> the bytes stored in episodes.actions (float64, exact on replay).

    A = 2 (the Wall's and PushT's width) is stored as the bare little-endian floats, as every release
    has stored it; another width is stored behind a header (b"MBQA" and the width as <u4), so the
    blob says its own width and a (4, 3) array reads back as (4, 3). A 1-D array is one action per row
    of width 2, as before.
    """
    import numpy as np

    a = np.asarray(actions, dtype="<f8")
    if a.ndim != 2:
        a = a.reshape(-1, 2)
    a = np.ascontiguousarray(a)
    if a.shape[1] == 2:
        return a.tobytes()
    return _ACTIONS_MAGIC + int(a.shape[1]).to_bytes(4, "little") + a.tobytes()


def unpack_actions(blob: bytes | None):
    """episodes.actions -> (T, A) float64 array; None when the episode's actions were not recorded."""
    if blob is None:
        return None
    import numpy as np

    width = 2
    if len(blob) % 8 == 0 and len(blob) >= 8 and blob[:4] == _ACTIONS_MAGIC:
        width = int.from_bytes(blob[4:8], "little")
        blob = blob[8:]
    return np.frombuffer(blob, dtype="<f8").reshape(-1, width).copy()


@dataclass(frozen=True)
class RunInfo:
    """One run (model x variant x budget x goal set x seed x noise rep) and its life-cycle state."""

    id: int
    model_id: int
    variant_id: int
    budget_id: int
    goal_set_id: int
    seed: int
    noise_rep: int
    state: str  # pending, running, done, failed
    n_episodes: int  # episodes asked for (the largest --episodes so far)
    attempt: int
    heartbeat: str | None
    pid: int | None
    host: str | None
    started_at: str | None
    finished_at: str | None
    code_version: str | None
    error: str | None
    created_at: str
    machine_json: str | None = None  # the machines that planned it (migration run_machine); see run_machines

    @property
    def machines(self) -> list[dict[str, Any]]:
        return run_machines(self.machine_json)

    @classmethod
    def of(cls, row: Any) -> RunInfo:
        return cls(
            id=row.id, model_id=row.model_id, variant_id=row.variant_id, budget_id=row.budget_id,
            goal_set_id=row.goal_set_id, seed=row.seed, noise_rep=row.noise_rep, state=row.state,
            n_episodes=row.n_episodes, attempt=row.attempt, heartbeat=row.heartbeat, pid=row.pid, host=row.host,
            started_at=row.started_at, finished_at=row.finished_at, code_version=row.code_version,
            error=row.error, created_at=row.created_at, machine_json=getattr(row, "machine_json", None),
        )


@dataclass(frozen=True)
class GoalSetInfo:
    """A named goal set: its world, layout (parsed) and how its states were drawn."""

    id: int
    name: str
    env: str
    layout: dict[str, Any]
    sampler: str
    created_at: str

    @classmethod
    def of(cls, row: Any) -> GoalSetInfo:
        return cls(id=row.id, name=row.name, env=row.env, layout=_loads(row.layout_json, {}), sampler=row.sampler,
                   created_at=row.created_at)


@dataclass(frozen=True)
class GoalInfo:
    """One stored goal: start and goal of episode `episode` of seed `seed` in a goal set.

    layout: the goal's own layout, or its goal set's where the goal left its own empty (early registries).
    start_state / goal_state: the full states for worlds whose state is more than (x, y); None for the Wall.
    """

    id: int
    goal_set_id: int
    seed: int
    episode: int
    start_x: float
    start_y: float
    goal_x: float
    goal_y: float
    layout: dict[str, Any]
    init_dist: float
    start_state: tuple[float, ...] | None = None
    goal_state: tuple[float, ...] | None = None

    @classmethod
    def of(cls, row: Any, set_layout: dict[str, Any] | None = None) -> GoalInfo:
        return cls(
            id=row.id, goal_set_id=row.goal_set_id, seed=row.seed, episode=row.episode, start_x=row.start_x,
            start_y=row.start_y, goal_x=row.goal_x, goal_y=row.goal_y,
            layout=_loads(row.layout_json, {}) or dict(set_layout or {}), init_dist=row.init_dist,
            start_state=_state(row.start_json), goal_state=_state(row.goal_json),
        )


@dataclass(frozen=True)
class StoredVariant:
    """A stored variant: its identity (content hash), names and configuration as recorded."""

    id: int
    content_hash: str
    name: str  # display name: the first name it was registered under
    aliases: tuple[str, ...]  # every other name seen for this configuration
    bitmap: dict[str, Any]
    method: str
    options: dict[str, Any]
    family: str
    encoder_bits: int | None
    predictor_bits: int | None
    retention_pct: int | None
    retention_order: str | None
    config: dict[str, Any]
    created_at: str

    @property
    def names(self) -> tuple[str, ...]:
        return (self.name, *self.aliases)

    @classmethod
    def of(cls, row: Any) -> StoredVariant:
        return cls(
            id=row.id, content_hash=row.content_hash, name=row.name, aliases=tuple(_loads(row.aliases_json, [])),
            bitmap=_loads(row.bitmap_json, {}), method=row.method, options=_loads(row.options_json, {}),
            family=row.family, encoder_bits=row.encoder_bits, predictor_bits=row.predictor_bits,
            retention_pct=row.retention_pct, retention_order=row.retention_order, config=_loads(row.config_json, {}),
            created_at=row.created_at,
        )


@dataclass(frozen=True)
class EpisodeInfo:
    """One stored episode of a run and what was measured (its signals come beside it)."""

    id: int
    run_id: int
    goal_id: int
    episode: int
    success: bool
    init_dist: float
    final_dist: float | None
    mpc_iters: int | None
    env_steps: int | None
    wall_time_s: float | None  # this episode's share of its batch's wall time
    forward_passes: int | None
    final_x: float | None
    final_y: float | None
    attempt: int
    created_at: str
    noise_seed: int | None  # None: stored before migration 5 (not recorded)
    actions: bytes | None = field(default=None, repr=False)  # packed, see `executed_actions`
    task: str | None = None  # the world's name (None: stored before migration 8 filled it)
    final_state_json: str | None = None  # the whole final state as JSON (migration 8)

    @property
    def final_state(self) -> tuple[float, ...] | None:
        """The whole final state (the Wall's (x, y), PushT's 7 numbers); None when not stored."""
        if self.final_state_json:
            return tuple(float(v) for v in json.loads(self.final_state_json))
        return None if self.final_x is None else (self.final_x, self.final_y)

    def executed_actions(self):
        """The executed raw env actions as a (T, A) float64 array; None when they were not recorded."""
        return unpack_actions(self.actions)

    @classmethod
    def of(cls, row: Any) -> EpisodeInfo:
        return cls(
            id=row.id, run_id=row.run_id, goal_id=row.goal_id, episode=row.episode, success=bool(row.success),
            init_dist=row.init_dist, final_dist=row.final_dist, mpc_iters=row.mpc_iters, env_steps=row.env_steps,
            wall_time_s=row.wall_time_s, forward_passes=row.forward_passes, final_x=row.final_x,
            final_y=row.final_y, attempt=row.attempt, created_at=row.created_at, noise_seed=row.noise_seed,
            actions=row.actions, task=getattr(row, "task", None),
            final_state_json=getattr(row, "final_state_json", None),
        )


@dataclass(frozen=True)
class EpisodeDetail:
    """A stored episode with everything it refers to (for `mbq export`): run, names, budget, goal, signals."""

    run: RunInfo
    model: str
    model_hash: str
    variant: str
    variant_hash: str
    budget: str
    budget_hash: str
    budget_settings: dict[str, Any]
    goal_set: str
    goal: GoalInfo
    episode: EpisodeInfo
    signals: dict[str, float]
    env: str = "wall"  # the goal set's world (for episodes stored before they recorded their task)
