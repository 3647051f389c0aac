"""`mbq plan` and `mbq runs` on the tiny model with a tiny budget: skip, resume, aliases, Ctrl-C, errors."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import pytest
import sqlalchemy as sa
from typer.testing import CliRunner

from helpers.fault_common import planned_now

from mbq.cli import app
from mbq.db import open_registry
from mbq.registry.tables import EpisodeRow, RunRow  # the tests play crashed processes, writing the tables
from mbq.errors import Interrupted
from mbq.execute import plan_cells
from mbq.plan import Budget

runner = CliRunner()
TINY = Budget("tiny", goal_H=2, opt_steps=1, max_iter=1, samples=16, topk=4)
BUDGET_TOML = """
[budgets.tiny]
goal_H = 2
opt_steps = 1
max_iter = 1
samples = 16
topk = 4
"""


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    from mbq.model import build_model, save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "tiny-model")
    (tmp_path / "budgets.toml").write_text(BUDGET_TOML)
    monkeypatch.setenv("MBQ_BUDGETS", str(tmp_path / "budgets.toml"))
    monkeypatch.setenv("MBQ_MODEL", str(ckpt))
    return ckpt


def _plan(*args):
    return runner.invoke(app, ["plan", "--budget", "tiny", *args])


def _episodes(path):
    reg = open_registry(path)
    return {(r.variant, r.seed, r.episode): r for r in reg.episode_records()}


def test_plan_stores_every_episode_and_skips_them_on_rerun(tiny, tmp_path):
    r = _plan("--variant", "fp32", "--variant", "uniform_int4", "--seeds", "2", "--episodes", "2")
    assert r.exit_code == 0, r.output
    assert "8 episodes planned now" in r.output and "success" in r.output
    first = _episodes(tmp_path / "mbq.db")
    assert sorted(first) == [(v, s, e) for v in ("fp32", "uniform_int4") for s in (1, 2) for e in (0, 1)]
    reg = open_registry(tmp_path / "mbq.db")
    assert {s.run.state for s in reg.run_summaries()} == {"done"}
    from mbq.model import read_metadata

    (model,) = reg.provenance()["models"]
    assert model["weight_hash"] == read_metadata(tiny)["weight_hash"] and model["name"] == "tiny-model"
    assert reg.provenance()["code_versions"][0].startswith("mbq ")
    ep = reg.episode_rows(reg.find_run("fp32/tiny/1").run.id)[0][0]
    assert ep.mpc_iters == 1 and ep.env_steps >= 1 and ep.forward_passes == 16 * 2 and ep.wall_time_s > 0
    assert set(first[("fp32", 1, 0)].signals) == {"div_visual_emb", "div_proprio_emb", "visual_dist", "div_visual_emb_fpenc"}

    r = _plan("--variant", "fp32", "--variant", "uniform_int4", "--seeds", "2", "--episodes", "2")
    assert r.exit_code == 0, r.output
    assert "0 episodes planned now" in r.output and "already stored, skipped" in r.output
    assert _episodes(tmp_path / "mbq.db") == first


def test_more_episodes_plan_only_the_new_ones(tiny, tmp_path):
    assert _plan("--variant", "fp32", "--seed", "3", "--episodes", "1").exit_code == 0
    before = _episodes(tmp_path / "mbq.db")
    r = _plan("--variant", "fp32", "--seed", "3", "--episodes", "3")
    assert r.exit_code == 0 and "2 episodes planned now" in r.output and "1 episode already stored" in r.output
    after = _episodes(tmp_path / "mbq.db")
    assert sorted(after) == [("fp32", 3, e) for e in range(3)] and after[("fp32", 3, 0)] == before[("fp32", 3, 0)]


def test_aliases_are_one_variant_planned_once(tiny, tmp_path):
    r = _plan("--variant", "uniform_int4", "--variant", "ret0_tail", "--seed", "1", "--episodes", "2")
    assert r.exit_code == 0, r.output
    assert "ret0_tail is the same configuration as uniform_int4: planned once" in r.output
    r = _plan("--variant", "encfp16_0", "--seed", "1", "--episodes", "2")
    assert r.exit_code == 0 and "0 episodes planned now" in r.output
    reg = open_registry(tmp_path / "mbq.db")
    assert len(reg.run_summaries()) == 1 and len(reg.episode_records()) == 2
    (info,) = reg.variant_infos()
    assert {"ret0_tail", "encfp16_0"} <= set(info.aliases) and info.size_mib > 0


def test_resume_after_a_crash_plans_exactly_the_missing_episodes(tiny, tmp_path):
    assert _plan("--variant", "fp32", "--seed", "1", "--episodes", "3").exit_code == 0
    reference = _episodes(tmp_path / "mbq.db")
    reg = open_registry(tmp_path / "mbq.db")
    # Simulate a process killed mid-run: episode 1 never committed, the run left `running` by a
    # process elsewhere whose heartbeat stopped long ago.
    old = (datetime.now(timezone.utc) - timedelta(hours=1)).isoformat()
    with reg.session() as s:
        ids = {e.episode: e.id for e in s.exec(sa.select(EpisodeRow)).scalars()}
        s.exec(sa.text("DELETE FROM episode_signals WHERE episode_id = :i"), params={"i": ids[1]})
        s.exec(sa.delete(EpisodeRow).where(EpisodeRow.episode == 1))
        s.exec(sa.update(RunRow).values(state="running", pid=999999, host="crashed-host", heartbeat=old))
    r = _plan("--variant", "fp32", "--seed", "1", "--episodes", "3")
    assert r.exit_code == 0, r.output
    assert "recovered" in r.output and "1 episode planned now" in r.output
    after = _episodes(tmp_path / "mbq.db")
    assert after == reference  # the same outcome, bit for bit, for the re-planned episode too
    reg = open_registry(tmp_path / "mbq.db")
    with reg.read() as s:
        rows = {e.episode: e for e in s.exec(sa.select(EpisodeRow)).scalars()}
    assert rows[0].id == ids[0] and rows[2].id == ids[2] and rows[1].id not in ids.values()
    (run,) = reg.run_summaries()
    assert run.run.state == "done" and run.run.attempt == 2


def test_run_held_by_a_live_process_is_left_alone(tiny, tmp_path):
    reg = open_registry(tmp_path / "mbq.db")
    assert _plan("--variant", "fp32", "--seed", "1", "--episodes", "1").exit_code == 0
    now = datetime.now(timezone.utc).isoformat()
    with reg.session() as s:
        s.exec(sa.update(RunRow).values(state="running", pid=4242, host="other-host", heartbeat=now))
    r = _plan("--variant", "fp32", "--seed", "1", "--episodes", "2")
    assert r.exit_code == 0, r.output
    assert "skipped run 1: being planned by pid 4242 on other-host" in r.output
    assert len(_episodes(tmp_path / "mbq.db")) == 1


class _StopAfter:
    """A progress sink that presses Ctrl-C after n finished episodes."""

    def __init__(self, n):
        self.n = n

    def start(self, total):
        pass

    def variant(self, name, n_tasks):
        pass

    def advance(self, task, result):
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt


def test_ctrl_c_commits_finished_episodes_and_leaves_the_run_resumable(tiny, tmp_path):
    reg = open_registry(tmp_path / "mbq.db")
    with pytest.raises(Interrupted, match="rerun the same command"):
        plan_cells(reg, model_ref=str(tiny), variants=["fp32"], budget=TINY, seeds=[1], n_episodes=3, progress=_StopAfter(1))
    (run,) = reg.run_summaries()
    assert run.run.state == "pending" and run.n_done >= 1 and run.run.pid is None
    r = _plan("--variant", "fp32", "--seed", "1", "--episodes", "3")
    assert r.exit_code == 0 and planned_now(3 - run.n_done) in r.output
    assert open_registry(tmp_path / "mbq.db").run_summaries()[0].run.state == "done"


class _SwallowedCtrlC(_StopAfter):
    """A Ctrl-C whose KeyboardInterrupt CPython swallowed: only the latch knows it was pressed."""

    def advance(self, task, result):
        from mbq import interrupt

        self.n -= 1
        if self.n == 0:
            interrupt.request()


def test_a_swallowed_ctrl_c_still_stops_after_the_next_commit(tiny, tmp_path):
    from mbq import interrupt

    reg = open_registry(tmp_path / "mbq.db")
    try:
        with pytest.raises(Interrupted, match="after committing 1 episode"):
            plan_cells(reg, model_ref=str(tiny), variants=["fp32"], budget=TINY, seeds=[1], n_episodes=3,
                       progress=_SwallowedCtrlC(1), max_batch=1)
    finally:
        interrupt.clear()
    (run,) = reg.run_summaries()
    assert run.run.state == "pending" and run.n_done == 1 and run.run.pid is None


def test_ctrl_c_from_the_cli_is_one_line_and_exit_1(tiny, tmp_path, monkeypatch):
    from mbq.commands import plan as plan_cmd

    def boom(self, task, result):
        raise KeyboardInterrupt

    monkeypatch.setattr(plan_cmd._RichProgress, "advance", boom)
    r = _plan("--variant", "fp32", "--seed", "1", "--episodes", "2")
    assert r.exit_code == 1
    assert r.output.strip().splitlines()[-1].startswith("error: interrupted after committing")
    assert "Traceback" not in r.output
    assert open_registry(tmp_path / "mbq.db").run_summaries()[0].run.state == "pending"


def test_bad_input_is_one_line_and_writes_nothing(tiny, tmp_path):
    cases = [
        (["--variant", "e9p4"], "unknown variant 'e9p4'"),
        (["--variant", "fp32", "--budget", "bZ"], "unknown budget 'bZ'; valid: bA, bB, bB_light, dinowm, bA_nooracle"),
        (["--variant", "fp32", "--model", "nosuchmodel"], "unknown model 'nosuchmodel'; valid: default"),
        (["--variant", "fp32", "--episodes", "0"], "--episodes"),
    ]
    for args, msg in cases:
        r = _plan(*args)
        assert r.exit_code == 1, (args, r.output)
        assert msg in r.output and "Traceback" not in r.output
    if (tmp_path / "mbq.db").exists():
        reg = open_registry(tmp_path / "mbq.db", readonly=True)
        assert reg.goal_set_names() == [] and reg.run_summaries() == []


def test_runs_list_and_show(tiny, tmp_path):
    assert _plan("--variant", "fp32", "--variant", "mixed_int4", "--seed", "1", "--episodes", "2").exit_code == 0
    r = runner.invoke(app, ["runs", "list"])
    assert r.exit_code == 0 and "fp32" in r.output and "mixed_int4" in r.output
    r = runner.invoke(app, ["runs", "list", "--variant", "ret100_tail"])  # an alias of mixed_int4
    assert r.exit_code == 0 and "mixed_int4" in r.output and "fp32" not in r.output
    r = runner.invoke(app, ["runs", "list", "--state", "failed"])
    assert r.exit_code == 0 and "no runs match" in r.output
    r = runner.invoke(app, ["runs", "list", "--state", "bogus"])
    assert r.exit_code == 1 and "bogus" in r.output
    r = runner.invoke(app, ["runs", "show", "fp32/tiny/1"])
    assert r.exit_code == 0, r.output
    assert "run 1: fp32/tiny/1" in r.output and "state done" in r.output and "batch_div_visual_emb" in r.output
    r = runner.invoke(app, ["runs", "show", "2"])
    assert r.exit_code == 0 and "mixed_int4/tiny/1" in r.output
    r = runner.invoke(app, ["runs", "show", "fp32/tiny/7"])
    assert r.exit_code == 1 and "unknown run 'fp32/tiny/7'; valid: 1=fp32/tiny/1" in r.output


def test_state_choices_are_the_registry_states():
    from mbq.commands.plan import RunState
    from mbq.db import RUN_STATES

    assert tuple(s.value for s in RunState) == RUN_STATES
