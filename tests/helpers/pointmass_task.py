"""A second world used only by the tests: a point mass in an empty 10 x 10 room (issue #17's proof that
a new world needs only its module and its registration: no planner, registry or orchestration change).

State = proprio = (x, y); action (dx, dy) moves the point by 0.5 * action, clipped to [-1, 1] per
axis, and the point stays inside the room. Success: within 0.5 of the goal. No task parameters.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mbq.errors import InputError

SIZE = 10.0
RADIUS = 0.5


def _states(states: Any) -> np.ndarray:
    s = np.asarray(states, dtype=np.float64)
    if s.shape[-1:] != (2,) or not np.all(np.isfinite(s)):
        raise InputError(f"a point-mass state is two finite numbers (x, y), got shape {s.shape}")
    return s


class _Sim:
    def __init__(self, starts: np.ndarray):
        self._s = _states(starts).reshape(-1, 2).copy()

    @property
    def states(self) -> np.ndarray:
        return self._s.copy()

    def step(self, actions: Any, mask: Any = None) -> np.ndarray:
        a = np.clip(np.asarray(actions, dtype=np.float64).reshape(-1, 2), -1.0, 1.0)
        m = np.ones(len(self._s), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self._s[m] = np.clip(self._s[m] + 0.5 * a[m], 0.0, SIZE)
        return self._s.copy()


class PointMassTask:
    name = "pointmass"
    state_names = ("x", "y")
    proprio_index = (0, 1)
    action_dim = 2
    default_img_size = 16

    def _no_params(self, params: Any) -> None:
        if isinstance(params, list):
            if any(p not in (None, {}) for p in params):
                raise InputError("the point mass takes no task parameters")
        elif params not in (None, {}):
            raise InputError(f"the point mass takes no task parameters, got {params!r}")

    def default_params(self) -> None:
        return None

    def sample_params(self, rng: np.random.Generator) -> None:
        return None

    def parse_params(self, value: Any) -> None:
        self._no_params(value)
        return None

    def params_json(self, params: Any) -> dict:
        self._no_params(params)
        return {}

    def sample_start_goal(self, rng: np.random.Generator, params: Any = None):
        self._no_params(params)
        start = rng.uniform(1.0, 9.0, 2)
        return start, np.clip(start + rng.uniform(-2.0, 2.0, 2), 0.0, SIZE)

    def check_states(self, states: Any, params: Any = None) -> np.ndarray:
        self._no_params(params)
        s = _states(states)
        if np.any((s < 0) | (s > SIZE)):
            raise InputError("a point-mass state lies outside the room [0, 10] x [0, 10]")
        return s

    def simulate(self, starts: Any, params: Any = None) -> _Sim:
        self._no_params(params)
        return _Sim(starts)

    def step_batch(self, states: Any, actions: Any, params: Any = None) -> np.ndarray:
        return self.simulate(states, params).step(actions)

    def render_batch(self, states: Any, img_size: int, params: Any = None) -> np.ndarray:
        s = _states(states).reshape(-1, 2)
        img = np.zeros((len(s), img_size, img_size, 3), dtype=np.uint8)
        px = np.clip((s / SIZE * (img_size - 1)).round().astype(int), 0, img_size - 1)
        img[np.arange(len(s)), px[:, 1], px[:, 0]] = 255
        return img

    def is_success(self, states: Any, goals: Any) -> np.ndarray:
        return self.distance(states, goals) < RADIUS

    def distance(self, states: Any, goals: Any) -> np.ndarray:
        return np.linalg.norm(np.asarray(states, np.float64) - np.asarray(goals, np.float64), axis=-1)

    def proprio(self, states: Any) -> np.ndarray:
        return np.asarray(states)[..., [0, 1]]
