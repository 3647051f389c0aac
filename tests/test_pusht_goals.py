"""`mbq goals --env pusht`: explicit 7-number start and goal states keyed by (seed, episode)."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

from typer.testing import CliRunner

from mbq.cli import app
from mbq.db import open_registry
from mbq.env.pusht_data import draw_goal

runner = CliRunner()
V1 = Path(__file__).parent / "data" / "registry_v1.db"


def test_goals_pusht_stores_full_states_idempotently(tmp_path):
    db = str(tmp_path / "r.db")
    r = runner.invoke(app, ["goals", "--env", "pusht", "--seeds", "1", "-n", "2", "--db", db])
    assert r.exit_code == 0, r.output
    assert "goal set pusht: 2 new, 0 already stored" in r.output
    r = runner.invoke(app, ["goals", "--env", "pusht", "--seed", "1", "-n", "3", "--db", db])
    assert "1 new, 2 already stored" in r.output
    with open_registry(db, readonly=True) as reg:
        assert reg.goal_set("pusht").env == "pusht"
        rows = reg.goals("pusht")
    assert [(g.seed, g.episode) for g in rows] == [(1, 0), (1, 1), (1, 2)]
    for g in rows:
        want = draw_goal(1, g.episode)
        assert list(g.start_state) == want["start"].tolist() and list(g.goal_state) == want["goal"].tolist()
        assert (g.start_x, g.start_y) == tuple(want["start"][:2].tolist())
    show = runner.invoke(app, ["goals", "show", "--name", "pusht", "--db", db])
    assert show.exit_code == 0 and "start state" in show.output


def test_wall_goals_keep_their_columns_and_no_json(tmp_path):
    db = str(tmp_path / "r.db")
    assert runner.invoke(app, ["goals", "--seeds", "1", "-n", "2", "--db", db]).exit_code == 0
    with open_registry(db, readonly=True) as reg:
        rows = reg.goals("wall")
    assert all(g.start_state is None and g.goal_state is None for g in rows)


def test_pusht_goals_refuse_a_layout_and_unknown_envs(tmp_path):
    db = str(tmp_path / "r.db")
    r = runner.invoke(app, ["goals", "--env", "pusht", "--layout", "32,30", "--db", db])
    assert r.exit_code != 0
    r = runner.invoke(app, ["goals", "--env", "maze", "--db", db])
    assert r.exit_code != 0


def test_v1_registry_gains_the_state_columns_and_keeps_its_goals(tmp_path):
    path = tmp_path / "old.db"
    shutil.copy(V1, path)
    with sqlite3.connect(path) as c:
        before = c.execute("SELECT seed, episode, start_x, goal_y FROM goals ORDER BY id").fetchall()
    with open_registry(path) as reg:
        names = reg.goal_set_names()
        rows = [g for n in names for g in reg.goals(n)]
        assert sorted((g.seed, g.episode, g.start_x, g.goal_y) for g in rows) == sorted(before)
        assert all(g.start_state is None for g in rows)
    db = str(path)
    r = runner.invoke(app, ["goals", "--env", "pusht", "--seeds", "1", "-n", "1", "--db", db])
    assert r.exit_code == 0, r.output
