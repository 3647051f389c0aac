"""Real processes on one registry: concurrent `mbq plan`s and a SIGKILL mid-sweep lose and double nothing."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from mbq.db import open_registry
from helpers.fault_common import planned_now

pytestmark = pytest.mark.slow

BUDGET_TOML = """
[budgets.tiny]
goal_H = 2
opt_steps = 1
max_iter = 1
samples = 16
topk = 4
"""
VARIANTS = ["fp32", "uniform_int4", "mixed_int4", "uniform_int8"]


@pytest.fixture
def env(tmp_path):
    from mbq.model import build_model, save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "tiny-model")
    (tmp_path / "budgets.toml").write_text(BUDGET_TOML)
    e = dict(os.environ, MBQ_BUDGETS=str(tmp_path / "budgets.toml"), MBQ_MODEL=str(ckpt), OMP_NUM_THREADS="1")
    e.pop("MBQ_DB", None)
    return e


def _cmd(db, *extra):
    args = [sys.executable, "-m", "mbq", "plan", "--budget", "tiny", "--seeds", "2", "--episodes", "2", "--db", str(db)]
    for v in VARIANTS:
        args += ["--variant", v]
    return args + list(extra)


def _outcomes(db):
    return {
        (r.variant, r.seed, r.episode): (r.success, r.final_dist, r.init_dist, tuple(sorted(r.signals.items())))
        for r in open_registry(db, readonly=True).episode_records()
    }


def _n_episodes(db):
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as c:
            return c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
    except sqlite3.Error:
        return 0


def _n_running(db) -> int:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as c:
            return c.execute("SELECT COUNT(*) FROM runs WHERE state = 'running'").fetchone()[0]
    except sqlite3.Error:
        return 0


def test_concurrent_plans_store_every_episode_once(tmp_path, env):
    db = tmp_path / "shared.db"
    procs = [subprocess.Popen(_cmd(db), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=240)[0] for p in procs]
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out
        assert "locked" not in out
    got = _outcomes(db)
    assert sorted(got) == sorted((v, s, e) for v in VARIANTS for s in (1, 2) for e in (0, 1))
    with sqlite3.connect(db) as c:
        assert c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0] == len(got)
        assert {r[0] for r in c.execute("SELECT state FROM runs")} == {"done"}
        assert c.execute("SELECT COUNT(*) FROM goals").fetchone()[0] == 4


def test_sigkill_mid_sweep_then_rerun_equals_an_uninterrupted_run(tmp_path, env):
    ref_db, db = tmp_path / "ref.db", tmp_path / "killed.db"
    subprocess.run(_cmd(ref_db), env=env, check=True, capture_output=True, timeout=240)
    reference = _outcomes(ref_db)

    p = subprocess.Popen(_cmd(db), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 180
    # kill it inside a run (one in state 'running'), after at least two runs' episodes are stored
    while not (_n_episodes(db) >= 4 and _n_running(db)) and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert p.poll() is None, "the sweep finished before it could be killed"
    p.send_signal(signal.SIGKILL)
    p.wait()
    partial = _n_episodes(db)
    assert 4 <= partial < len(reference)
    # the sweep may have finished that run between the poll and the kill: then nothing is left to recover
    left_running = _n_running(db)

    r = subprocess.run(_cmd(db), env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert planned_now(len(reference) - partial) in r.stdout
    assert ("recovered" in r.stdout) == bool(left_running), r.stdout
    assert _outcomes(db) == reference
