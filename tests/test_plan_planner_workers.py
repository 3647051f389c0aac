"""Every planner stores the same outcomes whether `mbq plan` runs in one process or on two workers,
and a second run of the same command plans nothing and stores the same (the issue-35 determinism check)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from helpers.fault_common import SLOW_BUDGET_TOML, planned_now, tiny_env
from helpers.study_tiny import stored_episodes
from mbq.cli import app

runner = CliRunner()
pytestmark = pytest.mark.slow

PLANNER_TOML = """
[budgets.tiny_gd]
goal_H = 2
opt_steps = 3
max_iter = 2
planner = "gd"
eval_every = 1
oracle_stop = "batch"

[budgets.tiny_mppi]
goal_H = 2
opt_steps = 2
max_iter = 2
samples = 16
topk = 4
planner = "mppi"
oracle_stop = "batch"
"""


def _plan(env, db, budget, *extra):
    args = ["plan", "-b", budget, "-v", "fp32", "-v", "w8a8", "--seed", "1", "--seed", "2", "-n", "2",
            "--db", str(db), *extra]
    return runner.invoke(app, args, env={k: env[k] for k in ("MBQ_BUDGETS", "MBQ_MODEL")})


@pytest.mark.parametrize("budget", ["tiny", "tiny_gd", "tiny_mppi"])
def test_each_planner_stores_the_same_with_one_and_two_workers(tmp_path, budget):
    env = tiny_env(tmp_path)
    (tmp_path / "budgets.toml").write_text(SLOW_BUDGET_TOML + PLANNER_TOML)
    r1 = _plan(env, tmp_path / "one.db", budget)
    assert r1.exit_code == 0, r1.output
    r2 = _plan(env, tmp_path / "two.db", budget, "--workers", "2")
    assert r2.exit_code == 0, r2.output
    assert planned_now(8) in r2.output and "2 local worker processes" in r2.output
    one, two = stored_episodes(tmp_path / "one.db"), stored_episodes(tmp_path / "two.db")
    assert len(one) == 8 and one == two  # every field but the wall time, bit for bit
    assert len(set(one.values())) == 8  # episodes differ (the comparison is not vacuous)
    again = _plan(env, tmp_path / "one.db", budget)  # twice: nothing left to plan, nothing changed
    assert again.exit_code == 0 and planned_now(0) in again.output
    assert stored_episodes(tmp_path / "one.db") == one
