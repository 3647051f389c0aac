"""PushT planned and studied like the Wall: `mbq goals --env pusht`, `mbq plan --goals pusht`, the
stored 7-number final states, stats, frontier, export and `mbq env render --run` on a PushT run; a tiny
random-weight PushT-shaped model (proprio 4, actions 2) stands in for the shipped one."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.db import open_registry

runner = CliRunner()
BUDGET = ("[ptiny]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 2\nsamples = 8\ntopk = 2\n"
          "success_at = \"iteration_end\"\noracle_stop = \"none\"\n")


@pytest.fixture()
def pusht_model(tmp_path):
    from dataclasses import replace

    from mbq.env import pusht
    from mbq.model import build_model, get_preset, save_checkpoint
    from mbq.model.world import Normalization

    cfg = replace(get_preset("tiny"), name="tiny-pusht", proprio_dim=4, task="pusht")
    norm = Normalization(pusht.ORIGINAL_ACTION_MEAN, pusht.ORIGINAL_ACTION_STD, pusht.ORIGINAL_PROPRIO_MEAN,
                         pusht.ORIGINAL_PROPRIO_STD)
    path = tmp_path / "tiny-pusht"
    save_checkpoint(build_model(cfg, seed=3, norm=norm), path)
    return path


def _run(*args):
    r = runner.invoke(app, list(args))
    return r, " ".join(r.output.split())


def test_pusht_goal_sets_are_planned_stored_and_read_back(pusht_model, tmp_path):
    from mbq.env import pusht

    db = str(tmp_path / "p.db")
    (tmp_path / "b.toml").write_text(BUDGET)
    r, _ = _run("goals", "--env", "pusht", "--seed", "1", "-n", "2", "--db", db)
    assert r.exit_code == 0, r.output
    plan = ["plan", "--goals", "pusht", "--budget", "ptiny", "--budgets", str(tmp_path / "b.toml"), "--model",
            str(pusht_model), "--seed", "1", "-n", "2", "--db", db]
    r, out = _run(*plan, "--variant", "fp32", "--variant", "uniform_int4")
    assert r.exit_code == 0, r.output
    assert "4 episodes planned now" in out
    with open_registry(db, readonly=True) as reg:
        runs = reg.run_summaries()
        goals = {g.id: g for g in reg.goals("pusht")}
        eps = [(s, e) for s in runs for e, _ in reg.episode_rows(s.run.id)]
    assert len(runs) == 2 and all(s.run.state == "done" and s.goal_set == "pusht" for s in runs)
    for s, e in eps:
        final = np.array(json.loads(e.final_state_json))
        goal = np.array(goals[e.goal_id].goal_state)
        assert e.task == "pusht" and final.shape == (7,) and (e.final_x, e.final_y) == tuple(final[:2])
        assert bool(e.success) == bool(pusht.is_success(final, goal))  # PushT's rule, at the iteration's end
        assert e.final_dist == pytest.approx(float(pusht.state_dist(final, goal)))
        assert e.env_steps == 2 * 2 * 5 or e.success  # max_iter x goal_H x frameskip unless it succeeded
    # rerun: nothing left to plan
    r, out = _run(*plan, "--variant", "fp32")
    assert r.exit_code == 0 and "0 episodes planned now" in out

    r, out = _run("export", "episodes", "--format", "jsonl", "--db", db)
    assert r.exit_code == 0, r.output
    recs = [json.loads(line) for line in r.output.splitlines() if line.strip()]
    assert len(recs) == 4 and {x["task"] for x in recs} == {"pusht"}
    assert all(len(json.loads(x["final_state"])) == 7 and len(json.loads(x["goal_state"])) == 7 for x in recs)

    for cmd in (("stats", "matchups", "uniform_int4", "fp32"), ("frontier",), ("runs", "list")):
        r, out = _run(*cmd, "--db", db)
        assert r.exit_code == 0, (cmd, r.output)
    r, out = _run("runs", "show", str(runs[0].run.id), "--episode", "0", "--db", db)
    assert r.exit_code == 0 and "(pusht)" in out and "block_angle" in out, r.output

    png = tmp_path / "ep.png"
    r, out = _run("env", "render", "--run", str(runs[0].run.id), "--episode", "0", "--out", str(png), "--db", db)
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000 and "final state" in out and "reach it" in out
    # without --out, the file is named after the run's world, not the --env default
    r, out = _run("env", "render", "--run", str(runs[0].run.id), "--episode", "0", "--db", db)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "pusht.png").exists() and not (tmp_path / "wall.png").exists()

    # every hint of the report names this registry's goal set, model and budget (a bare `--budget bA`
    # would make a Wall goal set here and plan the Wall model inside the PushT study)
    r, out = _run("report", "--out", str(tmp_path / "rep"), "--resamples", "50", "--db", db)
    assert r.exit_code == 0, r.output
    hints = [ln for ln in r.output.splitlines() if "mbq plan" in ln]
    assert hints, r.output
    for ln in hints:
        assert "--goals pusht" in ln and "--model tiny-pusht" in ln, ln
        assert "--budget ptiny" in ln or "--budget OTHER_BUDGET" in ln, ln
        assert "--budget bA" not in ln and "--budget bB" not in ln


def test_a_wall_model_on_pusht_goals_is_one_clear_error_and_writes_no_run(tmp_path):
    from mbq.model import build_model, save_checkpoint

    save_checkpoint(build_model("tiny", seed=1), tmp_path / "wall-tiny")
    db = str(tmp_path / "p.db")
    assert runner.invoke(app, ["goals", "--env", "pusht", "--seed", "1", "-n", "1", "--db", db]).exit_code == 0
    r = runner.invoke(app, ["plan", "--goals", "pusht", "--budget", "pusht_study", "--model", str(tmp_path / "wall-tiny"),
                            "--variant", "fp32", "--seed", "1", "-n", "1", "--db", db])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert r.output.strip().splitlines()[-1].startswith("error:") and "pusht" in r.output
    with open_registry(db, readonly=True) as reg:
        assert reg.run_summaries() == []


def test_pusht_studies_parse_and_refuse_clearly_without_the_pusht_model(tmp_path):
    from mbq.model import shipped_model_path
    from mbq.study import load_study

    for name in ("pusht-demo", "pusht-paper"):
        spec = load_study(name)
        assert spec.model == "pusht" and spec.env == "pusht" and spec.goal_set == "pusht"
    assert len(load_study("pusht-paper").cells()) == 65
    r, out = _run("study", "show", "pusht-demo", "--db", str(tmp_path / "s.db"))
    if not (shipped_model_path("pusht") / "model.json").exists():
        assert r.exit_code == 1 and "pusht" in out and "mbq/assets/pusht" in out, r.output
    else:  # the shipped model has landed: the study resolves against it
        assert r.exit_code == 0, r.output
