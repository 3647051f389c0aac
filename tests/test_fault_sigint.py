"""Ctrl-C (a real SIGINT to a real `mbq plan` process): it stops cleanly after committing the finished
episodes, leaves the runs resumable (`pending`, no owner), exits 1 with one line and no traceback, and
the rerun plans exactly the missing episodes.

tests/test_plan_cli.py raises KeyboardInterrupt from inside the process (a progress callback); here the
signal arrives from outside, at whatever the process is doing: planning, committing, or cleaning up
after a first Ctrl-C.
"""

from __future__ import annotations

import signal
import time

import pytest

from helpers.fault_common import (
    planned_now,
    assert_consistent,
    error_lines,
    n_episodes,
    outcomes,
    plan_cmd,
    query,
    run,
    start,
    tiny_env,
    wait_until,
)

pytestmark = pytest.mark.slow


def _interrupt(db, env, args, cond, signals=1, gap_s=0.0, freeze=False):
    """Start `args`, send SIGINT (`signals` times) once `cond()` holds; freeze=True stops the process
    first (SIGSTOP), so the Ctrl-C lands exactly where it was when the condition was seen."""
    p = start(args, env)
    try:
        hit = wait_until(cond, p, timeout=240, poll=0.002)
        if freeze and p.poll() is None:
            p.send_signal(signal.SIGSTOP)
        assert hit and p.poll() is None, f"the sweep ended before it could be interrupted: {p.communicate()}"
        for i in range(signals):
            if i:
                time.sleep(gap_s)
            p.send_signal(signal.SIGINT)
        if freeze:
            p.send_signal(signal.SIGCONT)
        # One press is enough: a KeyboardInterrupt that CPython swallows (inside copy.deepcopy's
        # object.__reduce_ex__, say) is still latched and honoured at the planner's next safe point.
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, out, err


def _check_one_line(rc, err):
    assert rc == 1, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    lines = error_lines(err)
    assert len(lines) == 1, err
    assert "interrupted" in lines[0] and "rerun the same command" in lines[0]
    return lines[0]


def _no_run_held(db):
    return query(db, "SELECT COUNT(*) FROM runs WHERE state = 'running' OR pid IS NOT NULL") == [(0,)]


def test_sigint_between_variants_keeps_the_finished_variant_and_resumes(tmp_path):
    """Interrupted while the second variant plans: the first variant's episodes are kept and its run done."""
    env = tiny_env(tmp_path)
    db = tmp_path / "r.db"
    args = plan_cmd(db, ["fp32", "uniform_int4"], [1], 3, budget="slow")
    rc, out, err = _interrupt(db, env, args, lambda: n_episodes(db) >= 3)
    line = _check_one_line(rc, err)
    stored = n_episodes(db)
    assert f"after committing {stored} episode(s)" in line
    assert 3 <= stored < 6
    assert _no_run_held(db)
    states = dict(query(db, "SELECT v.name, r.state FROM runs r JOIN variants v ON v.id = r.variant_id"))
    assert states["fp32"] == "done" and states["uniform_int4"] == "pending", states
    kept = outcomes(db)

    r = run(args, env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert planned_now(6 - stored) in r.stdout
    after = outcomes(db)
    assert len(after) == 6 and {k: after[k] for k in kept} == kept
    assert_consistent(db)


def test_sigint_right_after_a_claim_leaves_the_run_resumable(tmp_path):
    env = tiny_env(tmp_path)
    db = tmp_path / "r.db"
    args = plan_cmd(db, ["fp32", "uniform_int4", "mixed_int4"], [1], 3, budget="slow")
    held = "SELECT COUNT(*) FROM runs WHERE state = 'running'"  # the first variant's run
    # Right after the claim is committed: the run is `running` in the registry, the process is still
    # reading what is stored before it starts planning.
    rc, out, err = _interrupt(db, env, args, lambda: query(db, held) == [(1,)] and n_episodes(db) == 0, freeze=True)
    line = _check_one_line(rc, err)
    stored = n_episodes(db)
    assert f"after committing {stored} episode(s)" in line
    assert _no_run_held(db)
    assert {r for r in query(db, "SELECT state, error FROM runs")} == {("pending", None)}

    r = run(args, env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert planned_now(9 - stored) in r.stdout
    assert_consistent(db)


@pytest.mark.parametrize("signals", [1, 2], ids=["once", "twice"])
def test_sigint_during_a_burst_of_commits(tmp_path, signals):
    """Ctrl-C while the episodes of a batch are being committed one after another (and, twice, while the
    first Ctrl-C is being handled): every stored episode is whole, none twice, and the rerun fills the rest."""
    env = tiny_env(tmp_path)
    db = tmp_path / "r.db"
    # Six seeds: after the first run's burst there is still work left, so on a fast machine the sweep
    # cannot finish (and restore the default SIGINT handler) before the Ctrl-C lands.
    args = plan_cmd(db, ["fp32"], [1, 2, 3, 4, 5, 6], 4)
    rc, out, err = _interrupt(db, env, args, lambda: n_episodes(db) >= 1, signals=signals, gap_s=0.02)
    # a second Ctrl-C while the first is being handled is the same request: still one clean line
    _check_one_line(rc, err)
    stored = n_episodes(db)
    assert stored >= 1
    # Whatever was interrupted, no episode is stored without its signals.
    assert query(db, "SELECT COUNT(*) FROM episodes WHERE id NOT IN (SELECT episode_id FROM episode_signals)") == [(0,)]

    r = run(args, env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert planned_now(24 - stored) in r.stdout
    assert n_episodes(db) == 24
    assert_consistent(db)
