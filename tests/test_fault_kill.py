"""SIGKILL at several points of a real `mbq plan` sweep, then a rerun: the registry ends up equal to an
uninterrupted run's (same episodes, same outcomes, none missing, none twice).

Kill points: as soon as the registry file appears (opening / migrating), while the first variant is
planning (a run is `running`, nothing committed), in the middle of a burst of commits, and in a later
variant's burst. tests/test_db_processes.py kills once after a few commits; this module walks one
registry through all of these in turn.
"""

from __future__ import annotations

import signal

import pytest

from helpers.fault_common import (
    planned_now,
    assert_consistent,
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

VARIANTS = ["fp32", "uniform_int4", "mixed_int4"]
SEEDS = [1, 2]
EPISODES = 3
TOTAL = len(VARIANTS) * len(SEEDS) * EPISODES  # 18; commits come in bursts of 6, one per variant


def _kill_when(db, env, cond, what):
    """Start the sweep, SIGKILL it the moment `cond()` holds; returns the episodes stored after the kill."""
    p = start(plan_cmd(db, VARIANTS, SEEDS, EPISODES, budget="slow"), env)
    try:
        hit = wait_until(cond, p, timeout=240, poll=0.005)
        assert hit and p.poll() is None, f"the sweep ended before the kill point ({what}): {p.communicate()}"
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait(timeout=60)
        p.communicate()
    assert p.returncode == -signal.SIGKILL
    return n_episodes(db)


def test_sigkill_at_several_points_then_rerun_equals_an_uninterrupted_run(tmp_path):
    env = tiny_env(tmp_path)
    ref_db, db = tmp_path / "reference.db", tmp_path / "killed.db"
    r = run(plan_cmd(ref_db, VARIANTS, SEEDS, EPISODES, budget="slow"), env)
    assert r.returncode == 0, r.stdout + r.stderr
    reference = outcomes(ref_db)
    assert len(reference) == TOTAL

    stored = [_kill_when(db, env, lambda: db.exists(), "registry file created")]
    # While planning: this process holds a run and has committed nothing yet.
    stored.append(
        _kill_when(db, env, lambda: (query(db, "SELECT COUNT(*) FROM runs WHERE state = 'running' AND pid IS NOT NULL") or [(0,)])[0][0] >= 1
                   and n_episodes(db) == 0, "planning")
    )
    assert stored[-1] == 0
    # Killed while committing: a few episodes of the first variant's burst stored, the rest not yet.
    stored.append(_kill_when(db, env, lambda: n_episodes(db) >= 2, "first commit burst"))
    assert 2 <= stored[-1] < TOTAL
    # And again inside a later variant's burst.
    target = stored[-1] + 7
    stored.append(_kill_when(db, env, lambda: n_episodes(db) >= target, "later commit burst"))
    assert target <= stored[-1] < TOTAL, stored

    # The killed process left its run `running`; the rerun recovers it and plans exactly what is missing.
    assert query(db, "SELECT COUNT(*) FROM runs WHERE state = 'running'") != [(0,)]
    r = run(plan_cmd(db, VARIANTS, SEEDS, EPISODES, budget="slow"), env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "recovered" in r.stdout
    assert planned_now(TOTAL - stored[-1]) in r.stdout, r.stdout

    assert outcomes(db) == reference
    assert n_episodes(db) == TOTAL
    assert_consistent(db)
    # the goals are the reference's goals (made once, never redrawn by a rerun)
    goals = "SELECT seed, episode, start_x, start_y, goal_x, goal_y FROM goals ORDER BY seed, episode"
    assert query(db, goals) == query(ref_db, goals)
    # the killed attempts are visible: the runs were claimed more than once
    assert max(a for (a,) in query(db, "SELECT attempt FROM runs")) >= 2

    # A rerun after completion does nothing.
    r = run(plan_cmd(db, VARIANTS, SEEDS, EPISODES, budget="slow"), env)
    assert r.returncode == 0 and "0 episodes planned now" in r.stdout
    assert outcomes(db) == reference
