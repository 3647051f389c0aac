"""Run states, claims and heartbeats: a run left `running` by a dead process is recovered."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from datetime import datetime, timedelta, timezone

import pytest
import sqlalchemy as sa

from mbq.db import open_registry
from mbq.registry.tables import RunRow  # the test plays a crashed process, writing the table itself


@pytest.fixture
def reg_run(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    mid = reg.upsert_model("tiny", "a" * 64)
    vid = reg.upsert_variant("v" * 64, "fp32", family="full")
    bid = reg.upsert_budget("tiny", {"goal_H": 2})
    reg.add_goals("wall", "wall", {}, "t", [dict(seed=1, episode=0, start_x=1, start_y=1, goal_x=2, goal_y=2, init_dist=1.4)])
    return reg, reg.get_or_create_run(mid, vid, bid, reg.goal_set("wall").id, 1, 1)


def _set(reg, run_id, **values):
    with reg.session() as s:
        s.exec(sa.update(RunRow).where(RunRow.id == run_id).values(**values))


def _ago(seconds):
    return (datetime.now(timezone.utc) - timedelta(seconds=seconds)).isoformat()


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_claim_marks_running_with_owner_and_attempt(reg_run):
    reg, run = reg_run
    assert reg.claim_run(run, grace_s=60, code_version="mbq test") == (True, "")
    r = reg.run(run)
    assert (r.state, r.attempt, r.pid, r.host, r.code_version) == ("running", 1, os.getpid(), socket.gethostname(), "mbq test")
    assert r.heartbeat is not None


def test_live_owner_keeps_its_run(reg_run):
    reg, run = reg_run
    _set(reg, run, state="running", pid=1, host="elsewhere", heartbeat=_ago(5), attempt=1)
    claimed, note = reg.claim_run(run, grace_s=60)
    assert not claimed and "pid 1 on elsewhere" in note
    assert reg.recover_stale_runs(grace_s=60) == []
    assert reg.run(run).state == "running"


def test_stale_heartbeat_is_recovered(reg_run):
    reg, run = reg_run
    _set(reg, run, state="running", pid=1, host="elsewhere", heartbeat=_ago(600), attempt=1)
    assert reg.recover_stale_runs(grace_s=60) == [run]
    r = reg.run(run)
    assert r.state == "pending" and r.pid is None and "recovered" in r.error
    claimed, _ = reg.claim_run(run, grace_s=60)
    assert claimed and reg.run(run).attempt == 2


def test_dead_process_on_this_host_is_recovered_at_once(reg_run):
    reg, run = reg_run
    _set(reg, run, state="running", pid=_dead_pid(), host=socket.gethostname(), heartbeat=_ago(1), attempt=1)
    claimed, note = reg.claim_run(run, grace_s=3600)
    assert claimed and "process is gone" in note


def test_heartbeat_moves_only_for_the_owner(reg_run):
    reg, run = reg_run
    reg.claim_run(run, grace_s=60)
    _set(reg, run, heartbeat=_ago(100))
    reg.heartbeat([run])
    fresh = datetime.fromisoformat(reg.run(run).heartbeat)
    assert (datetime.now(timezone.utc) - fresh).total_seconds() < 10
    _set(reg, run, pid=1, heartbeat=_ago(100))
    reg.heartbeat([run])
    assert (datetime.now(timezone.utc) - datetime.fromisoformat(reg.run(run).heartbeat)).total_seconds() > 90


def test_finish_states(reg_run):
    reg, run = reg_run
    reg.claim_run(run, grace_s=60)
    reg.finish_run(run, "pending")
    r = reg.run(run)
    assert (r.state, r.pid, r.finished_at) == ("pending", None, None)
    reg.claim_run(run, grace_s=60)
    reg.finish_run(run, "failed", error="boom")
    r = reg.run(run)
    assert (r.state, r.error) == ("failed", "boom") and r.finished_at
    with pytest.raises(ValueError):
        reg.finish_run(run, "running")


def test_heartbeat_thread_keeps_held_runs_fresh(reg_run):
    import time

    from mbq.execute import Heartbeat

    reg, run = reg_run
    reg.claim_run(run, grace_s=60)
    _set(reg, run, heartbeat=_ago(1000))
    with Heartbeat(reg, every_s=0.05) as beat:
        beat.add(run)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            age = (datetime.now(timezone.utc) - datetime.fromisoformat(reg.run(run).heartbeat)).total_seconds()
            if age < 10:
                break
            time.sleep(0.05)
    assert age < 10
    assert reg.recover_stale_runs(grace_s=60) == []


def test_a_ctrl_c_inside_commit_after_the_database_committed_is_still_a_ctrl_c(reg_run):
    """KeyboardInterrupt raised in Session.commit once the database has committed (the session is in
    the `committed` state, where sqlalchemy refuses a rollback): the interrupt reaches the caller, not
    an InvalidRequestError, and the write is kept."""
    from sqlmodel import Session

    reg, run_id = reg_run
    fired = []

    def interrupt(session):
        if not fired:
            fired.append(True)
            raise KeyboardInterrupt

    sa.event.listen(Session, "after_commit", interrupt)
    try:
        with pytest.raises(KeyboardInterrupt):
            _set(reg, run_id, error="written before the interrupt")
    finally:
        sa.event.remove(Session, "after_commit", interrupt)
    assert fired and reg.run(run_id).error == "written before the interrupt"


def test_an_error_raised_while_a_ctrl_c_is_latched_is_the_interruption(tmp_path):
    """A Ctrl-C that lands inside SQLAlchemy's clean-up can surface as its own error ("This transaction
    is closed", seen under load): with the request latched, planning ends as interrupted, the runs it
    held back to pending and what it committed kept; without a request the same error is a failure."""
    from mbq import interrupt
    from mbq.errors import Interrupted, MbqError
    from mbq.execute import plan_cells
    from mbq.model import build_model, save_checkpoint
    from mbq.plan import Budget

    model = str(save_checkpoint(build_model("tiny"), tmp_path / "tiny-model"))
    budget = Budget("tinyx", goal_H=2, opt_steps=1, max_iter=1, samples=8, topk=2, oracle_stop="none")

    class hook:  # the progress object: after the first episode is committed, the error strikes
        def __init__(self, latch):
            self.latch = latch

        def advance(self, *args):
            if self.latch:
                interrupt.request()
            raise sa.exc.ResourceClosedError("This transaction is closed")

    reg = open_registry(tmp_path / "a.db")
    try:
        with pytest.raises(Interrupted, match=r"interrupted after committing 1 episode\(s\)"):
            plan_cells(reg, model_ref=model, variants=["fp32"], budget=budget, seeds=[1], n_episodes=2,
                       progress=hook(True))
    finally:
        interrupt.clear()
    assert [r.run.state for r in reg.run_summaries()] == ["pending"] and len(reg.episode_records()) == 1
    other = open_registry(tmp_path / "b.db")
    with pytest.raises(MbqError, match="planning failed .ResourceClosedError"):
        plan_cells(other, model_ref=model, variants=["fp32"], budget=budget, seeds=[1], n_episodes=2,
                   progress=hook(False))
    assert [r.run.state for r in other.run_summaries()] == ["failed"]


_OTHER_PROCESS = """
import sys
from mbq.db import open_registry
from mbq.execute import ensure_goals
from mbq.registry.tables import GoalSetRow, RunRow

reg = open_registry(sys.argv[1])
run_id, n = int(sys.argv[2]), int(sys.argv[3])
with reg.read() as s:
    row = s.get(RunRow, run_id)
    goal_set = s.get(GoalSetRow, row.goal_set_id).name
ensure_goals(reg, goal_set, [row.seed], n)
reg.get_or_create_run(row.model_id, row.variant_id, row.budget_id, row.goal_set_id, row.seed, n, row.noise_rep)
ok, note = reg.claim_run(run_id, 300.0)
print("claimed" if ok else "busy: " + note)
"""


def _raise_the_target_at_close(reg, db, said):
    """Make `reg` call a real second process, the moment it is about to close a held run with episodes
    0 and 1 stored, that asks for 3 episodes of that cell and tries to claim it (what it heard: `said`)."""
    close = reg.close_run_if_complete

    def close_after_the_other_raises(run_id, release=False):
        if not said and reg.run(run_id).state == "running" and reg.stored_episodes(run_id) == {0, 1}:
            r = subprocess.run([sys.executable, "-c", _OTHER_PROCESS, str(db), str(run_id), "3"],
                               capture_output=True, text=True, timeout=120)
            assert r.returncode == 0, r.stderr
            said.append(r.stdout.strip())
        return close(run_id, release)

    reg.close_run_if_complete = close_after_the_other_raises


def _assert_planned_up_to_three(reg, said):
    assert len(said) == 1 and said[0].startswith("busy: being planned by pid")  # so it left the run to us
    (summary,) = reg.run_summaries()
    assert summary.run.n_episodes == 3 and summary.run.state == "done"
    assert sorted(e.episode for e, _ in reg.episode_rows(summary.run.id)) == [0, 1, 2]


def test_a_target_raised_just_as_the_holder_closes_its_run_is_planned_by_the_holder(tmp_path):
    # Another `mbq plan` asks for 3 episodes of a cell this process holds with a target of 2, at the
    # worst moment: the holder has stored its 2 and is about to close the run. The other is told the
    # run is busy and leaves it, so the holder must plan the third.
    from mbq.execute import plan_cells
    from mbq.model import build_model, save_checkpoint
    from mbq.plan import Budget

    model = str(save_checkpoint(build_model("tiny"), tmp_path / "tiny-model"))
    budget = Budget("tinyx", goal_H=2, opt_steps=1, max_iter=1, samples=8, topk=2, oracle_stop="none")
    db, said = tmp_path / "r.db", []
    reg = open_registry(db)
    _raise_the_target_at_close(reg, db, said)
    plan_cells(reg, model_ref=model, variants=["fp32"], budget=budget, seeds=[1], n_episodes=2)
    _assert_planned_up_to_three(reg, said)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_study_run_plans_a_target_raised_meanwhile_too(tmp_path, workers):
    from helpers.study_tiny import make_tiny_study, one_cell_study
    from mbq.study import load_study
    from mbq.study.executors import LocalExecutor, SerialExecutor
    from mbq.study.runner import resolve_study, run_study

    study = make_tiny_study(tmp_path, one_cell_study())
    db, said = tmp_path / "r.db", []
    reg = open_registry(db)
    _raise_the_target_at_close(reg, db, said)
    executor = LocalExecutor(workers, threads=1) if workers else SerialExecutor()
    run_study(reg, resolve_study(load_study(study), reg), tmp_path / "out", executor=executor, analyse=False)
    _assert_planned_up_to_three(reg, said)
