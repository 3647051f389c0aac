"""`check_task(task)`: the conformance suite every world passes (Gymnasium's `check_env`, for a Task).

It checks what the rest of mbq relies on and cannot check itself: the declared layouts (state names,
proprio index, action width) match what the methods return; drawing is a function of the rng alone;
a BatchSim steps exactly the masked episodes and agrees with `step_batch`; rendering is uint8 at the
asked size and deterministic; a state is its own goal (distance 0, success); task parameters round-trip
through their JSON form; bad states are refused with `InputError`. Every failure is collected, and
`TaskCheckError` lists them all. Pure: numpy only, no model, no registry.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from mbq.errors import InputError, MbqError


class TaskCheckError(MbqError):
    """A Task breaks the protocol; the message lists every check that failed."""


def _check(failures: list[str], ok: bool, what: str) -> None:
    if not ok:
        failures.append(what)


def check_task(task: Any, *, n: int = 4, seed: int = 0, img_size: int | None = None) -> None:
    """Run the conformance checks on `task` (a Task instance) with `n` episodes drawn from `seed`.

    Raises TaskCheckError listing every failed check; returns None when the task conforms.
    """
    f: list[str] = []
    name = getattr(task, "name", "?")
    for attr, kind in (("name", str), ("state_names", tuple), ("proprio_index", tuple), ("action_dim", int),
                       ("default_img_size", int)):
        _check(f, isinstance(getattr(task, attr, None), kind), f"attribute {attr} is a {kind.__name__}")
    if f:
        raise TaskCheckError(f"task {name!r} breaks the Task protocol: " + "; ".join(f))
    d, a = len(task.state_names), int(task.action_dim)
    _check(f, all(0 <= i < d for i in task.proprio_index), "proprio_index points into the state")
    size = int(img_size or task.default_img_size)
    params = task.default_params()
    pj = task.params_json(params)
    try:
        json.dumps(pj)
        _check(f, task.params_json(task.parse_params(pj)) == pj, "parse_params(params_json(p)) round-trips")
        _check(f, task.params_json(task.parse_params(None)) == pj, "parse_params(None) is the default")
    except (TypeError, ValueError, MbqError) as e:
        f.append(f"params_json gives JSON that parse_params takes ({type(e).__name__}: {e})")
    r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
    pairs = [task.sample_start_goal(r1, params) for _ in range(n)]
    again = [task.sample_start_goal(r2, params) for _ in range(n)]
    _check(f, all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(pairs, again)),
           "sample_start_goal is a function of the rng")
    starts = np.stack([np.asarray(p[0], dtype=np.float64) for p in pairs])
    goals = np.stack([np.asarray(p[1], dtype=np.float64) for p in pairs])
    _check(f, starts.shape == (n, d) and goals.shape == (n, d), f"start and goal states are ({d},) each")
    if f:
        raise TaskCheckError(f"task {name!r} breaks the Task protocol: " + "; ".join(f))
    _check(f, np.array_equal(task.check_states(starts, params), starts), "check_states returns valid states unchanged")
    try:
        task.check_states(np.full((1, d), np.nan), params)
        f.append("check_states refuses non-finite states")
    except InputError:
        pass
    prop = np.asarray(task.proprio(starts))
    _check(f, prop.shape == (n, len(task.proprio_index)), "proprio(states) is (N, len(proprio_index))")
    _check(f, np.array_equal(prop, starts[:, list(task.proprio_index)]), "proprio picks the proprio_index entries")
    dist = np.asarray(task.distance(goals, goals), dtype=np.float64)
    _check(f, dist.shape == (n,) and np.allclose(dist, 0.0), "distance(goal, goal) is 0 per episode")
    _check(f, bool(np.all(np.asarray(task.is_success(goals, goals)))), "a goal state succeeds at its own goal")
    _check(f, bool(np.all(np.asarray(task.distance(starts, goals)) >= 0)), "distances are >= 0")
    acts = np.random.default_rng(seed + 1).uniform(-1.0, 1.0, (n, a))
    sim = task.simulate(starts, params)
    s0 = np.array(sim.states, dtype=np.float64)  # the world's own form of the starts (PushT wraps angles)
    _check(f, s0.shape == (n, d) and bool(np.all(np.asarray(task.is_success(s0, starts)))),
           "a new BatchSim holds its start states (each succeeds at its start)")
    mask = np.arange(n) % 2 == 0
    stepped = np.asarray(sim.step(acts, mask))
    _check(f, stepped.shape == (n, d), "BatchSim.step returns (N, state_dim)")
    _check(f, np.array_equal(stepped[~mask], s0[~mask]), "BatchSim.step leaves unmasked episodes as they were")
    one = np.asarray(task.step_batch(starts[mask], acts[mask], params))
    _check(f, np.allclose(one, stepped[mask], atol=1e-9), "step_batch agrees with a BatchSim's first step")
    img = np.asarray(task.render_batch(starts, size, params))
    _check(f, img.shape == (n, size, size, 3) and img.dtype == np.uint8, f"render_batch is (N, {size}, {size}, 3) uint8")
    _check(f, np.array_equal(img, np.asarray(task.render_batch(starts, size, params))), "render_batch is deterministic")
    if f:
        raise TaskCheckError(f"task {name!r} breaks the Task protocol: " + "; ".join(f))


__all__ = ["TaskCheckError", "check_task"]
