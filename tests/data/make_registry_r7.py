"""Rebuild tests/data/registry_r7.db: a registry written by mbq at schema 7 (the release before
environment-independent episode records), with two tiny Wall runs: one complete, one partial.

The file is checked in so the test of migration 8 ("episode_final_state_json") and of resuming runs
opens a registry that an older mbq really wrote. It was made by this script at commit 7a8ce17 (main
before issue #17's records); rerunning it with today's code would write today's schema instead, so
rerun it only from that commit, if the fixture is lost:

    git worktree add /tmp/mbq-r7 7a8ce17 && cd /tmp/mbq-r7 && python tests/data/make_registry_r7.py OUT

Contents: the `tiny` preset built with seed 1 (the test rebuilds the same weights), the default
Wall goal set for seed 1, budget `t1` (below), runs fp32/t1/1 (3 episodes, done) and
uniform_int4/t1/1 (3 asked for, episode 0 stored, state pending: what a Ctrl-C after the first
episode leaves).
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

BUDGETS = """
[t1]
goal_H = 2
opt_steps = 1
max_iter = 2
samples = 8
topk = 2
"""
MODEL_SEED = 1


def build(out: Path) -> Path:
    from mbq.model import build_model, save_checkpoint

    out = Path(out)
    out.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "tiny-model"
        save_checkpoint(build_model("tiny", seed=MODEL_SEED), ckpt)
        budgets = Path(tmp) / "budgets.toml"
        budgets.write_text(BUDGETS)
        base = [sys.executable, "-m", "mbq", "plan", "--db", str(out), "--model", str(ckpt), "--budget", "t1",
                "--budgets", str(budgets), "--seed", "1", "-n", "3"]
        subprocess.run(base + ["--variant", "fp32"], check=True)
        subprocess.run(base + ["--variant", "uniform_int4"], check=True)
    conn = sqlite3.connect(out, isolation_level=None)
    # the partial run: as a Ctrl-C after its first episode leaves it (episodes 1 and 2 missing, pending)
    rid = conn.execute(
        "SELECT runs.id FROM runs JOIN variants ON variants.id = runs.variant_id WHERE variants.name = 'uniform_int4'"
    ).fetchone()[0]
    conn.execute("BEGIN IMMEDIATE")
    conn.execute("DELETE FROM episode_signals WHERE episode_id IN (SELECT id FROM episodes WHERE run_id = ? AND episode > 0)", (rid,))
    conn.execute("DELETE FROM run_signals WHERE run_id = ?", (rid,))
    conn.execute("DELETE FROM episodes WHERE run_id = ? AND episode > 0", (rid,))
    conn.execute("UPDATE runs SET state = 'pending', finished_at = NULL, pid = NULL, host = NULL WHERE id = ?", (rid,))
    conn.execute("COMMIT")
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.execute("PRAGMA journal_mode=DELETE")
    conn.execute("VACUUM")
    conn.close()
    return out


if __name__ == "__main__":
    print(build(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("registry_r7.db")))
