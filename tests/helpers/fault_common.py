"""Helpers of the fault tests (kill, Ctrl-C, concurrency, storage, bad input): real `mbq` processes on
real SQLite files, a tiny model checkpoint and a tiny budget so one planning run takes seconds."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

BUDGET_TOML = """
[budgets.tiny]
goal_H = 2
opt_steps = 1
max_iter = 1
samples = 16
topk = 4
"""

# A budget whose episodes take several MPC iterations, so a process spends a while planning before it
# commits anything (room to interrupt it there).
SLOW_BUDGET_TOML = BUDGET_TOML + """
[budgets.slow]
goal_H = 2
opt_steps = 2
max_iter = 6
samples = 32
topk = 4
"""

MBQ = [sys.executable, "-m", "mbq"]


def planned_now(n: int) -> str:
    """The plan summary's title phrase for n episodes ('1 episode planned now', '3 episodes ...')."""
    return f"{n} episode{'' if n == 1 else 's'} planned now"


def tiny_env(tmp_path: Path) -> dict[str, str]:
    """Environment for `mbq` subprocesses: the tiny preset as a checkpoint, the tiny budgets, one thread."""
    from mbq.model import build_model, save_checkpoint

    ckpt = tmp_path / "tiny-model"
    if not ckpt.exists():
        save_checkpoint(build_model("tiny"), ckpt)
    (tmp_path / "budgets.toml").write_text(SLOW_BUDGET_TOML)
    env = dict(
        os.environ,
        MBQ_BUDGETS=str(tmp_path / "budgets.toml"),
        MBQ_MODEL=str(ckpt),
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        COLUMNS="200",
    )
    env.pop("MBQ_DB", None)
    return env


def plan_cmd(db: Path, variants, seeds, episodes: int, budget: str = "tiny") -> list[str]:
    args = [*MBQ, "plan", "--budget", budget, "--episodes", str(episodes), "--db", str(db)]
    for s in seeds:
        args += ["--seed", str(s)]
    for v in variants:
        args += ["--variant", v]
    return args


def run(args, env, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(args, env=env, capture_output=True, text=True, timeout=timeout)


def default_sigint() -> None:
    """Popen's preexec_fn: the child gets Ctrl-C's default disposition. A test suite started as a
    background job of a non-interactive shell inherits SIGINT ignored, and a Python started with
    SIGINT ignored never installs its KeyboardInterrupt handler, so a real Ctrl-C would do nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(args, env) -> subprocess.Popen:
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)


def query(db: Path, sql: str, params=()) -> list[tuple]:
    """Read the registry from outside mbq (plain sqlite3, read-only); [] while it does not exist yet."""
    if not Path(db).exists():
        return []
    try:
        c = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
        try:
            return c.execute(sql, params).fetchall()
        finally:
            c.close()
    except sqlite3.Error:
        return []  # not migrated yet


def n_episodes(db: Path) -> int:
    rows = query(db, "SELECT COUNT(*) FROM episodes")
    return rows[0][0] if rows else 0


def wait_until(cond: Callable[[], bool], proc: subprocess.Popen, timeout: float = 240, poll: float = 0.01) -> bool:
    """Poll `cond` until it holds (True) or the process ended / the time ran out (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        if proc.poll() is not None:
            return cond()
        time.sleep(poll)
    return False


def outcomes(db: Path) -> dict[tuple, tuple]:
    """Every stored episode keyed by its paired unit, with everything planning decided about it."""
    from mbq.db import open_registry

    with open_registry(db, readonly=True) as reg:
        recs = reg.episode_records()
    out: dict[tuple, tuple] = {}
    for r in recs:
        key = (r.variant, r.budget, r.seed, r.episode)
        assert key not in out, f"episode {key} stored twice"
        out[key] = (r.success, r.final_dist, r.init_dist, tuple(sorted(r.signals.items())))
    return out


def assert_consistent(db: Path) -> None:
    """No episode twice, no orphan signal rows, every run closed (none left `running`)."""
    dup = query(db, "SELECT run_id, episode, COUNT(*) FROM episodes GROUP BY run_id, episode HAVING COUNT(*) > 1")
    assert dup == [], dup
    orphans = query(db, "SELECT COUNT(*) FROM episode_signals WHERE episode_id NOT IN (SELECT id FROM episodes)")
    assert orphans == [(0,)], orphans
    states = {s for (s,) in query(db, "SELECT state FROM runs")}
    assert states == {"done"}, states
    ok = query(db, "PRAGMA integrity_check")
    assert ok == [("ok",)], ok


def logical_digest(db: Path) -> str:
    """sha256 of the registry's logical content: every row of every table, in a fixed order.

    Unlike a hash of the file bytes, it ignores page layout and WAL checkpoints, so it changes exactly
    when stored data changes.
    """
    if not Path(db).exists():
        return "absent"
    h = hashlib.sha256()
    c = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        tables = [t for (t,) in c.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        for t in tables:
            h.update(t.encode())
            for row in sorted(c.execute(f'SELECT * FROM "{t}"').fetchall(), key=repr):
                h.update(repr(row).encode())
    finally:
        c.close()
    return h.hexdigest()


def file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if Path(path).exists() else "absent"


def last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("error:")]


def copy_registry(src: Path, dst: Path) -> Path:
    """A consistent copy of a registry (the SQLite backup API, so the WAL is folded in)."""
    a = sqlite3.connect(src)
    b = sqlite3.connect(dst)
    try:
        a.backup(b)
    finally:
        a.close()
        b.close()
    return dst


_NO_MOUNT = "needs root and mount namespaces (unshare -m) to mount a tmpfs or a read-only folder"


def can_mount() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt && mount --bind / /mnt && mount -o remount,ro,bind /mnt"],
        capture_output=True,
    )
    return probe.returncode == 0
