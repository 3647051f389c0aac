"""What a world is to the rest of mbq: the `Task` protocol and the task registry `get_task(name)`.

A Task bundles one world's rules behind one interface (the shape issue #17 asks for): drawing start
and goal states from an explicit rng and the task's parameters, checking user-given states, stepping
and rendering batches of episodes, the success test, and the layout of its state and proprio vectors.
The planner, the oracle, data generation and goals can then reach a world only through a Task.

Task parameters are per episode and task-specific (the Wall's door layout, `Layout`; PushT has none:
None). Batch functions take `params` as one value for all episodes or a sequence with one per episode.

Tasks are registered by name with a "module:attribute" entry point and imported on first use, so the
Wall never pays for PushT's pymunk import: the built-in worlds, `register_task` from Python, and the
`mbq.tasks` entry-point group of any installed package (a world can live in another package).
`mbq.env.check.check_task` is the one conformance suite every registered world passes.
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from mbq.errors import InputError, UnknownNameError


@runtime_checkable
class BatchSim(Protocol):
    """N episodes of one world executing together (the world's own state, e.g. pymunk's contact cache,
    carries over between steps).

    states: (N, state_dim) the current states; step(actions (N, action_dim), mask=None (N,) bool) steps
    the masked episodes (all by default) by one env step and returns the new (N, state_dim) states.
    """

    @property
    def states(self) -> np.ndarray: ...

    def step(self, actions: Any, mask: Any = None) -> np.ndarray: ...


@runtime_checkable
class Task(Protocol):
    """One world, as the planner, the data generators and the goal sampler see it.

    Attributes:
        name: the registry name ("wall", "pusht").
        state_names: the names of the state vector's entries (state_dim = len(state_names)).
        proprio_index: which state entries form the proprio vector.
        action_dim: raw env action width.
        default_img_size: the model resolution images are rendered at by default.
    """

    name: str
    state_names: tuple[str, ...]
    proprio_index: tuple[int, ...]
    action_dim: int
    default_img_size: int

    def default_params(self) -> Any:
        """The task parameters of the fixed setting (Wall: the default layout; PushT: None)."""

    def sample_params(self, rng: np.random.Generator) -> Any:
        """Randomised task parameters drawn from `rng` (the Wall's random layouts; PushT: None)."""

    def parse_params(self, value: Any) -> Any:
        """Task parameters from what a user or the registry gives (None or {}: the default; the Wall also
        takes a Layout, a (W, D) pair, "W,D" or {"W": .., "D": ..}); raises InputError when invalid."""

    def params_json(self, params: Any) -> dict:
        """The JSON form of task parameters, as goal sets store them ({} for a task without any)."""

    def sample_start_goal(self, rng: np.random.Generator, params: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """One (start, goal) pair of (state_dim,) float64 states, drawn from `rng` under `params`."""

    def check_states(self, states: Any, params: Any = None) -> np.ndarray:
        """Validate user-given (..., state_dim) states; raises mbq.errors.InputError; returns float64."""

    def simulate(self, starts: Any, params: Any = None) -> BatchSim:
        """A BatchSim of N episodes starting from (N, state_dim) `starts` under per-episode `params`."""

    def step_batch(self, states: Any, actions: Any, params: Any = None) -> np.ndarray:
        """One env step from each of N states (N, state_dim) under (N, action_dim) actions."""

    def render_batch(self, states: Any, img_size: int, params: Any = None) -> np.ndarray:
        """(N, state_dim) states -> uint8 images (N, img_size, img_size, 3)."""

    def is_success(self, states: Any, goals: Any) -> np.ndarray:
        """(..., state_dim) states against goals -> (...,) bool."""

    def distance(self, states: Any, goals: Any) -> np.ndarray:
        """(..., state_dim) -> (...,) float64: the task's distance between states (for diagnostics)."""

    def proprio(self, states: Any) -> np.ndarray:
        """(..., state_dim) -> (..., len(proprio_index)) the proprio part of the states."""


def draw_goal(task: Task, seed: int, episode: int, params: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """The (start, goal) of paired episode (seed, episode) as goal sets store them: the task's own
    `draw_goal(seed, episode, params)` where it has one (PushT: along a held-out trajectory), else
    `task.sample_start_goal(np.random.default_rng([seed, episode]), params)` (the Wall's), so a goal
    depends on (seed, episode) only."""
    own = getattr(task, "draw_goal", None)
    if own is not None:
        return own(seed, episode, params)
    return task.sample_start_goal(np.random.default_rng([seed, episode]), params)


def goal_sampler(task: Task) -> str:
    """How `draw_goal` draws this task's goals, in words (stored with the goal set)."""
    return getattr(task, "goal_sampler", None) or (
        f"mbq.env.get_task({task.name!r}).sample_start_goal(numpy.random.default_rng([seed, episode]), params)"
    )


_REGISTRY: dict[str, str] = {
    "wall": "mbq.env.wall:WallTask",
    "pusht": "mbq.env.pusht:PushTTask",
}
_INSTANCES: dict[str, Task] = {}
ENTRY_POINT_GROUP = "mbq.tasks"  # a package's world: [project.entry-points."mbq.tasks"] name = "module:Class"
_entry_points_read = False


def _read_entry_points() -> None:
    """Register the worlds other installed packages declare in the `mbq.tasks` entry-point group
    (once per process; a name registered already, a built-in world say, is kept)."""
    global _entry_points_read
    if _entry_points_read:
        return
    _entry_points_read = True
    from importlib.metadata import entry_points  # noqa: PLC0415

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in _REGISTRY and ":" in ep.value:
            _REGISTRY[ep.name] = ep.value


def reload_entry_points() -> None:
    """Read the `mbq.tasks` entry points again (after installing a package in a running process)."""
    global _entry_points_read
    _entry_points_read = False
    _read_entry_points()


def register_task(name: str, entry_point: str) -> None:
    """Register a Task class by name, as "module:ClassName" (imported and instantiated on first use)."""
    if not isinstance(name, str) or not name or ":" not in entry_point:
        raise ValueError("register_task needs a name and an entry point 'module:ClassName'")
    _REGISTRY[name] = entry_point
    _INSTANCES.pop(name, None)


def task_names() -> list[str]:
    """The registered task names (built-in, `register_task`, the `mbq.tasks` entry points), sorted."""
    _read_entry_points()
    return sorted(_REGISTRY)


def get_task(name: str) -> Task:
    """The registered Task called `name`; raises UnknownNameError listing the valid names."""
    if name not in _REGISTRY:
        _read_entry_points()
    if name not in _REGISTRY:
        raise UnknownNameError("environment", str(name), task_names())
    if name not in _INSTANCES:
        module, attr = _REGISTRY[name].split(":")
        _INSTANCES[name] = getattr(importlib.import_module(module), attr)()
    return _INSTANCES[name]


def per_episode(params: Any, n: int) -> list[Any]:
    """`params` as a list of n per-episode values: a list must hold exactly n; anything else (None, a
    Layout, a tuple) is one value for every episode."""
    if isinstance(params, list):
        if len(params) != n:
            raise InputError(f"task parameters: got {len(params)} for {n} episodes")
        return list(params)
    return [params] * n


__all__ = ["BatchSim", "ENTRY_POINT_GROUP", "Task", "draw_goal", "get_task", "goal_sampler", "per_episode",
           "register_task", "reload_entry_points", "task_names"]
