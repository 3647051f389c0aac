"""The Task protocol (mbq.env.base): the Wall and PushT behind one interface; the Wall unchanged."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mbq.env import Layout, render_batch, sample_start_goal, step_batch
from mbq.env.base import BatchSim, Task, get_task, task_names
from mbq.errors import InputError, UnknownNameError


def test_registry_lists_both_worlds_and_refuses_unknown_names():
    assert task_names() == ["pusht", "wall"]
    for name in task_names():
        task = get_task(name)
        assert isinstance(task, Task) and task.name == name
        assert len(task.state_names) >= len(task.proprio_index)
    with pytest.raises(UnknownNameError, match="pusht, wall"):
        get_task("maze")


def test_wall_task_is_the_wall_functions():
    task = get_task("wall")
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    lay = Layout(40, 20)
    s, g = task.sample_start_goal(rng_a, lay)
    s2, g2 = sample_start_goal(rng_b, lay)
    assert s.tolist() == s2.tolist() and g.tolist() == g2.tolist()
    states = np.array([[10.0, 30.0], [50.0, 12.0]])
    acts = np.array([[1.0, 0.5], [-2.0, 1.0]])
    lays = [Layout(40, 20), Layout(30, 30)]
    want = step_batch(states, acts, np.array([40, 30]), np.array([20, 30]))
    assert task.step_batch(states, acts, lays).tolist() == want.tolist()
    sim = task.simulate(states, lays)
    assert isinstance(sim, BatchSim)
    assert sim.step(acts, mask=[True, False]).tolist() == [want[0].tolist(), states[1].tolist()]
    np.testing.assert_array_equal(task.render_batch(states, 32, lays), render_batch(states, 32, [40, 30], [20, 30]))
    with pytest.raises(InputError, match="inside the wall"):
        task.check_states([[40.0, 40.0]], [Layout(40, 20)])
    assert task.is_success([[1.0, 1.0]], [[4.0, 4.0]]).tolist() == [True]


def test_pusht_task_simulates_like_the_module():
    from mbq.env import pusht

    task = get_task("pusht")
    s, g = task.sample_start_goal(np.random.default_rng(0))
    assert s.shape == g.shape == (7,) and 50 <= s[0] < 450 and 100 <= g[2] < 400
    starts = np.stack([s, g])
    acts = np.random.default_rng(1).normal(0, 0.3, size=(2, 6, 2))
    sim = task.simulate(starts)
    for t in range(6):
        sim.step(acts[:, t])
    np.testing.assert_array_equal(sim.states, pusht.rollout_batch(starts, acts)[:, -1])
    assert task.proprio(sim.states).shape == (2, 4)
    assert task.render_batch(starts, 32).shape == (2, 32, 32, 3)
    with pytest.raises(InputError, match="no task parameters"):
        task.simulate(starts, Layout())


def test_wall_import_does_not_load_pymunk():
    code = "import sys; from mbq.env.base import get_task; get_task('wall'); print('pymunk' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
