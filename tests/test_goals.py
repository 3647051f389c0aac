"""`mbq goals`: explicit, (seed, episode)-keyed start and goal states; idempotent and appending."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.db import open_registry
from mbq.env import Layout, sample_start_goal
from mbq.execute import draw_goals, ensure_goals

runner = CliRunner()


def _states(reg, name="wall"):
    return {(g.seed, g.episode): (g.start_x, g.start_y, g.goal_x, g.goal_y) for g in reg.goals(name)}


def test_goal_of_seed_and_episode_comes_from_its_own_generator():
    (g,) = draw_goals([2], [7], None)
    start, goal = sample_start_goal(np.random.default_rng([2, 7]), Layout())
    assert (g["start_x"], g["start_y"], g["goal_x"], g["goal_y"]) == (*start, *goal)
    assert g["init_dist"] == pytest.approx(float(np.linalg.norm(goal - start)))
    assert g["layout"] == {"W": 32, "D": 30}
    # independent of what else is drawn alongside
    assert draw_goals([1, 2], range(9), None)[9 + 7] == g


def test_goals_are_in_opposite_rooms():
    for g in draw_goals([1, 2, 3], range(10), None):
        assert (g["start_x"] < 29) != (g["goal_x"] < 29)


def test_ensure_goals_is_idempotent_and_appends_without_changing(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    assert ensure_goals(reg, "wall", [1, 2], 3) == (6, 0)
    first = _states(reg)
    assert ensure_goals(reg, "wall", [1, 2], 3) == (0, 6)
    assert _states(reg) == first
    assert ensure_goals(reg, "wall", [1, 2, 3], 5) == (9, 6)
    more = _states(reg)
    assert len(more) == 15 and {k: more[k] for k in first} == first


def test_cli_goals_make_append_and_show(tmp_path):
    r = runner.invoke(app, ["goals", "--env", "wall", "--seeds", "2", "--episodes", "3"])
    assert r.exit_code == 0, r.output
    assert "6 new, 0 already stored" in r.output
    r = runner.invoke(app, ["goals", "--seeds", "2", "--episodes", "4"])
    assert r.exit_code == 0 and "2 new, 6 already stored" in r.output
    r = runner.invoke(app, ["goals", "show", "--seed", "2"])
    assert r.exit_code == 0, r.output
    reg = open_registry(tmp_path / "mbq.db")
    g = reg.goals("wall", seeds=[2])[3]
    assert f"{g.init_dist:.2f}" in r.output and "seed 2: 4 episodes" in r.output
    assert "seed 1" not in r.output


def test_cli_goals_named_set_with_layout(tmp_path):
    r = runner.invoke(app, ["goals", "--seeds", "1", "--episodes", "2", "--layout", "30,20"])
    assert r.exit_code == 0 and "wall-W30-D20" in r.output
    reg = open_registry(tmp_path / "mbq.db")
    assert [g.layout for g in reg.goals("wall-W30-D20")] == [{"D": 20, "W": 30}] * 2
    r = runner.invoke(app, ["goals", "--name", "wall-W30-D20", "--layout", "32,30"])
    assert r.exit_code == 1 and "another --name" in r.output


def test_cli_goals_bad_input(tmp_path):
    r = runner.invoke(app, ["goals", "--env", "maze"])
    assert r.exit_code == 1 and "unknown env 'maze'; valid: pusht, wall" in r.output
    r = runner.invoke(app, ["goals", "--episodes", "0"])
    assert r.exit_code == 1 and "--episodes" in r.output
    r = runner.invoke(app, ["goals", "--layout", "99,30"])
    assert r.exit_code == 1 and "out of range" in r.output
    r = runner.invoke(app, ["goals", "show", "--name", "nope"])
    assert r.exit_code == 1 and "no registry" in r.output
    runner.invoke(app, ["goals", "--seeds", "1", "--episodes", "1"])
    r = runner.invoke(app, ["goals", "show", "--name", "nope"])
    assert r.exit_code == 1 and "unknown goal set 'nope'; valid: wall" in r.output
