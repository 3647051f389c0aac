"""`mbq plan --workers N`: the runs are planned in worker processes through the study runner's loop;
what is stored is what one process stores, a rerun plans nothing, and Ctrl-C keeps the contract
(one line, exit 1, runs resumable)."""

from __future__ import annotations

import os
import signal

import pytest
from typer.testing import CliRunner

from helpers.fault_common import (assert_consistent, default_sigint, error_lines, n_episodes, outcomes, plan_cmd,
                                  planned_now, query, run, start, tiny_env, wait_until)
from mbq.cli import app
from helpers.study_tiny import stored_episodes

runner = CliRunner()
pytestmark = pytest.mark.slow


def _plan(env, db, *extra):
    args = ["plan", "-b", "tiny", "-v", "fp32", "-v", "uniform_int4", "--seed", "1", "--seed", "2", "-n", "2",
            "--db", str(db), *extra]
    return runner.invoke(app, args, env={k: env[k] for k in ("MBQ_BUDGETS", "MBQ_MODEL")})


def test_workers_store_what_one_process_stores_and_resume(tmp_path):
    env = tiny_env(tmp_path)
    r1 = _plan(env, tmp_path / "one.db")
    assert r1.exit_code == 0, r1.output
    r2 = _plan(env, tmp_path / "two.db", "--workers", "2")
    assert r2.exit_code == 0, r2.output
    assert planned_now(8) in r2.output and "2 local worker processes" in r2.output
    one, two = stored_episodes(tmp_path / "one.db"), stored_episodes(tmp_path / "two.db")
    assert len(one) == 8 and one == two  # every field but the wall time, bit for bit
    assert one == stored_episodes(tmp_path / "one.db")
    assert_consistent(tmp_path / "two.db")
    r3 = _plan(env, tmp_path / "two.db", "--workers", "2")  # nothing missing: nothing planned
    assert r3.exit_code == 0, r3.output
    assert planned_now(0) in r3.output and stored_episodes(tmp_path / "two.db") == two


def test_ctrl_c_with_workers_is_one_line_and_the_runs_resume(tmp_path):
    """A real SIGINT to the whole process group (as a terminal's Ctrl-C reaches the workers too)."""
    env = tiny_env(tmp_path)
    db = tmp_path / "r.db"
    args = plan_cmd(db, ["fp32", "uniform_int4"], [1, 2, 3], 2, budget="slow") + ["--workers", "2"]
    import subprocess

    p = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, preexec_fn=default_sigint)
    try:
        # once the workers are planning (the runs are claimed), before every run is back
        hit = wait_until(lambda: query(db, "SELECT COUNT(*) FROM runs WHERE state = 'running'") not in ([], [(0,)]),
                         p, timeout=240)
        assert hit and p.poll() is None, p.communicate()
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, (p.returncode, err)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and error_lines(err) and "resumable" in lines[0], err
    assert query(db, "SELECT COUNT(*) FROM runs WHERE state = 'running'") == [(0,)]
    before = n_episodes(db)
    r = run(args, env)
    assert r.returncode == 0, r.stderr
    assert planned_now(12 - before) in r.stdout
    assert_consistent(db)
    assert len(outcomes(db)) == 12
