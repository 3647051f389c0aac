"""Issue #17's house for every world: a second Task planned without touching planner, registry or
orchestration; a registry written by the release before (schema 7) opens, keeps everything, resumes
and gives the episodes a fresh registry gives; `mbq quantize` records its artifact for the study."""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.db import SCHEMA_VERSION, open_registry
from mbq.plan import Budget
from helpers.study_tiny import stored_episodes

runner = CliRunner()
DATA = Path(__file__).parent / "data"
R7 = DATA / "registry_r7.db"
T1 = "[t1]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 2\nsamples = 8\ntopk = 2\n"  # = make_registry_r7.BUDGETS


@pytest.fixture()
def pointmass():
    from mbq.env import base

    base.register_task("pointmass", "helpers.pointmass_task:PointMassTask")
    yield base.get_task("pointmass")
    base._REGISTRY.pop("pointmass", None)
    base._INSTANCES.pop("pointmass", None)


@pytest.fixture()
def tiny(tmp_path):
    from mbq.model import build_model, save_checkpoint

    path = tmp_path / "tiny-model"
    save_checkpoint(build_model("tiny", seed=1), path)
    return path


@pytest.fixture()
def tiny_pointmass(tmp_path):
    from dataclasses import replace

    from mbq.model import build_model, get_preset, save_checkpoint

    path = tmp_path / "tiny-pointmass"  # the tiny shape, made for the point mass (its preset would say so)
    save_checkpoint(build_model(replace(get_preset("tiny"), name="tiny-pointmass", task="pointmass"), seed=2), path)
    # (seed 2: other weights than `tiny`, since a process caches a loaded model by its weight hash)
    return path


def test_a_second_world_is_planned_stored_and_resumed_through_its_task_only(pointmass, tiny_pointmass, tmp_path):
    tiny = tiny_pointmass
    from mbq.env import Task
    from mbq.execute import ensure_goals, plan_cells

    assert isinstance(pointmass, Task)
    budget = Budget("pm", goal_H=2, opt_steps=2, max_iter=2, samples=16, topk=4, oracle_stop="none")
    reg = open_registry(tmp_path / "pm.db")
    assert ensure_goals(reg, "room", [1], 3, env="pointmass") == (3, 0)
    assert reg.goal_set("room").env == "pointmass" and reg.goal_set("room").layout == {}
    plan_cells(reg, model_ref=str(tiny), variants=["fp32", "uniform_int4"], budget=budget, seeds=[1], n_episodes=2,
               goal_set="room")
    (s_fp, s_q) = sorted(reg.run_summaries(), key=lambda r: r.variant)
    assert s_fp.n_done == 2 and s_q.n_done == 2 and s_fp.run.state == "done"
    goals = {g.id: g for g in reg.goals("room")}
    for e, sig in reg.episode_rows(s_fp.run.id):
        final = np.array(json.loads(e.final_state_json))
        goal = np.array([goals[e.goal_id].goal_x, goals[e.goal_id].goal_y])
        assert e.task == "pointmass" and final.shape == (2,)
        assert bool(e.success) == bool(pointmass.is_success(final, goal))  # the task's own rule
        assert e.final_dist == pytest.approx(float(pointmass.distance(final, goal)))
        assert np.all((final >= 0) & (final <= 10)) and "div_visual_emb" in sig
        # the stored actions replayed through the task end at the stored final state
        sim = pointmass.simulate(np.array([[goals[e.goal_id].start_x, goals[e.goal_id].start_y]]))
        from mbq.db import unpack_actions

        for a in unpack_actions(e.actions):
            sim.step(a[None])
        np.testing.assert_array_equal(sim.states[0], final)
    # more episodes later: only the missing one is planned, the stored ones are kept
    before = {e.episode: (e.final_state_json, e.success) for e, _ in reg.episode_rows(s_fp.run.id)}
    out = plan_cells(reg, model_ref=str(tiny), variants=["fp32"], budget=budget, seeds=[1], n_episodes=3, goal_set="room")
    assert out.planned == 1
    after = {e.episode: (e.final_state_json, e.success) for e, _ in reg.episode_rows(s_fp.run.id)}
    assert {k: after[k] for k in before} == before and len(after) == 3
    # a model of another shape (PushT's 4-number proprio) is refused before anything is written
    from mbq.errors import ConfigError
    from mbq.execute import check_model_fits

    with pytest.raises(ConfigError, match="proprio"):
        check_model_fits(type("M", (), {"config": type("C", (), {"proprio_dim": 4, "action_dim": 2})()})(), "pointmass")


def _counts(path: Path) -> dict[str, int]:
    with sqlite3.connect(path) as c:
        return {t: c.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                for t in ("models", "variants", "goal_sets", "goals", "budgets", "runs", "episodes", "episode_signals",
                          "run_signals")}


def test_a_registry_of_the_previous_release_opens_keeps_everything_and_resumes_like_a_fresh_one(tiny, tmp_path):
    old = tmp_path / "old.db"
    shutil.copy(R7, old)
    before = _counts(old)
    with sqlite3.connect(old) as c:
        assert c.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] == 7
        finals = dict(((r, e), (x, y)) for r, e, x, y in c.execute("SELECT run_id, episode, final_x, final_y FROM episodes"))
        sig_before = sorted(c.execute("SELECT episode_id, name, value FROM episode_signals").fetchall())
    assert before["runs"] == 2 and before["episodes"] == 4
    with open_registry(old) as reg:
        assert reg.schema_version() == SCHEMA_VERSION
        rows = {(s.run.id, e.episode): e for s in reg.run_summaries() for e, _ in reg.episode_rows(s.run.id)}
    assert _counts(old) == before  # every run, episode and signal kept
    with sqlite3.connect(old) as c:
        assert sorted(c.execute("SELECT episode_id, name, value FROM episode_signals").fetchall()) == sig_before
    for key, e in rows.items():  # migration 8 filled the new columns from the old ones, exactly
        assert e.task == "wall" and json.loads(e.final_state_json) == list(finals[key])
        assert (e.final_x, e.final_y) == finals[key]
    planned_before = stored_episodes(old)  # the old release's, perhaps on another CPU

    budgets = tmp_path / "budgets.toml"
    budgets.write_text(T1)
    args = ["--model", str(tiny), "--budget", "t1", "--budgets", str(budgets), "--seed", "1", "-n", "3"]
    for db in (old, tmp_path / "fresh.db"):
        for v in ("fp32", "uniform_int4"):
            r = runner.invoke(app, ["plan", "--variant", v, *args, "--db", str(db)])
            assert r.exit_code == 0, r.output
    with open_registry(old, readonly=True) as reg:
        assert [s.run.state for s in reg.run_summaries()] == ["done", "done"]
        assert len(reg.model_paths()) == 1  # the rebuilt tiny model is the one the old release recorded
    resumed, fresh = stored_episodes(old), stored_episodes(tmp_path / "fresh.db")
    assert len(fresh) == 6 and resumed.keys() == fresh.keys() and len(planned_before) == 4
    for key, f in fresh.items():  # the old release's episodes and the resumed ones alike
        r = resumed[key]
        if key not in planned_before:  # planned here, like the fresh ones: bit-identical
            assert r == f
            continue
        # The fixture was planned on another machine. Its outcomes are the same to the bit, but a
        # CPU with other vector kernels (AVX2 against AVX-512) sums the latent distances of the
        # divergence signals in another order: those agree to 1e-6, not to the last bit.
        assert r[:8] == f[:8], key
        assert [n for n, _ in r[8]] == [n for n, _ in f[8]], key
        assert all(math.isclose(a, b, rel_tol=1e-6) for (_, a), (_, b) in zip(r[8], f[8])), key


def test_quantize_records_its_artifact_so_the_study_does_not_quantize_again(tmp_path):
    from mbq.study import load_study
    from mbq.study.executors import SerialExecutor
    from mbq.study.runner import resolve_study, run_study, study_status
    from helpers.study_tiny import make_tiny_study

    study = make_tiny_study(tmp_path)
    db = tmp_path / "mbq.db"
    for v in ("fp32", "uniform_int4", "mixed_int4"):
        r = runner.invoke(app, ["quantize", v, "--model", str(tmp_path / "tiny-model"), "--db", str(db)])
        assert r.exit_code == 0, r.output
    folders = sorted((tmp_path / "mbq-artifacts" / "variants").iterdir())
    stamps = {p: p.stat().st_mtime_ns for f in folders for p in f.iterdir()}
    with open_registry(db) as reg:
        rs = resolve_study(load_study(study), reg)
        assert study_status(reg, rs).artifacts_missing == []
        out = run_study(reg, rs, tmp_path / "out", executor=SerialExecutor(), analyse=False)
        paths = {v.name: v for v in reg.variant_infos(model=rs.weight_hash)}
    assert out.artifacts_written == [] and out.episodes_planned > 0
    assert {p: p.stat().st_mtime_ns for f in folders for p in f.iterdir()} == stamps  # not written again
    assert all(paths[n].disk_bytes for n in ("fp32", "uniform_int4", "mixed_int4"))
    # without the records the study writes them: the test above can fail
    with open_registry(tmp_path / "other.db") as reg:
        rs = resolve_study(load_study(study), reg)
        assert len(study_status(reg, rs).artifacts_missing) == 3


SHARED_CELL = """
[study]
name = "shared"
model = "tiny-model"
episodes = 2

[budgets.t1]
goal_H = 2
opt_steps = 1
max_iter = 1
samples = 8
topk = 2

[[stage]]
name = "a"
budgets = ["t1"]
seeds = [1]
variants = ["fp32"]

[[stage]]
name = "b"
budgets = ["t1"]
seeds = [1]
variants = ["fp32", "uniform_int4"]
episodes = 3
"""


def test_a_run_two_stages_share_is_one_unit_in_workers(tmp_path):
    from mbq.study import load_study
    from mbq.study.executors import LocalExecutor
    from mbq.study.runner import resolve_study, run_study
    from helpers.study_tiny import make_tiny_study

    study = make_tiny_study(tmp_path, SHARED_CELL)
    with open_registry(tmp_path / "mbq.db") as reg:
        rs = resolve_study(load_study(study), reg)
        out = run_study(reg, rs, tmp_path / "out", executor=LocalExecutor(1, threads=1), analyse=False)
        runs = {s.variant: s for s in reg.run_summaries()}
    assert out.cells_planned == 2 and out.episodes_planned == 6  # fp32's run: one unit of 3 episodes
    assert runs["fp32"].n_done == 3 and runs["fp32"].run.state == "done" and runs["uniform_int4"].n_done == 3
