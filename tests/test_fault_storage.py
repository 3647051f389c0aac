"""Storage faults with real mounts: a disk that fills up in the middle of a sweep, a registry that a crash
left with its changes in the -wal file on read-only media, write commands on a read-only registry, and a
filesystem on which SQLite's WAL cannot work. Each gives one clear line and leaves the registry readable.

Mounts need root and a private mount namespace (`unshare -m`); where the machine does not allow them the
tests skip with that reason. The filesystem without shared memory maps is a small FUSE server in plain
Python (tests/helpers/fuse_passthrough.py) that opens every file with direct I/O. tests/test_db_schema.py already covers `mbq goals` on a full tmpfs and
`mbq runs list` / `mbq goals` on a read-only bind mount.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from helpers.fault_common import (
    planned_now,
    MBQ,
    _NO_MOUNT,
    assert_consistent,
    can_mount,
    error_lines,
    logical_digest,
    n_episodes,
    outcomes,
    plan_cmd,
    query,
    run,
    start,
    tiny_env,
    wait_until,
)

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not can_mount(), reason=_NO_MOUNT)]


def _in_namespace(script: str, env, timeout=400) -> dict:
    """Run a Python script as root in a private mount namespace; it prints one JSON object last."""
    prelude = textwrap.dedent(
        """
        import json, os, subprocess, sys, time
        def sh(cmd):
            subprocess.run(cmd, shell=True, check=True)
        def mbq(*args):
            r = subprocess.run(MBQ + list(args), capture_output=True, text=True, timeout=300)
            return {"rc": r.returncode, "out": r.stdout, "err": r.stderr}
        """
    )
    code = f"MBQ = {MBQ!r}\n" + prelude + textwrap.dedent(script)
    r = subprocess.run(["unshare", "-m", sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _one_clear_line(res: dict, *needles: str) -> str:
    assert res["rc"] == 1, res
    assert "Traceback" not in res["err"], res["err"]
    lines = error_lines(res["err"])
    assert len(lines) == 1, res["err"]
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_disk_full_in_the_middle_of_a_sweep(tmp_path):
    """The disk fills while episodes are being committed: one line, what was committed stays, the
    registry reads fine on the full disk, and once there is space again the rerun completes the sweep."""
    env = tiny_env(tmp_path)
    folder = tmp_path / "small"
    folder.mkdir()
    db = folder / "r.db"
    first = plan_cmd(db, ["fp32"], [1], 2)
    sweep = plan_cmd(db, ["uniform_int4", "mixed_int4", "uniform_int8"], [1, 2], 3)
    res = _in_namespace(
        f"""
        folder, db = {str(folder)!r}, {str(db)!r}
        sh(f"mount -t tmpfs -o size=6m tmpfs {{folder}}")
        r = subprocess.run({first!r}, capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
        import sqlite3
        def count():
            try:
                c = sqlite3.connect(f"file:{{db}}?mode=ro", uri=True, timeout=10)
                return c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
            except sqlite3.Error:
                return 0
        p = subprocess.Popen({sweep!r}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 300
        while count() < 4 and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        running = p.poll() is None
        # fill every byte that is left
        subprocess.run(f"dd if=/dev/zero of={{folder}}/fill bs=64k 2>/dev/null", shell=True)
        subprocess.run(f"dd if=/dev/zero of={{folder}}/fill2 bs=1k 2>/dev/null", shell=True)
        out, err = p.communicate(timeout=300)
        full = {{"rc": p.returncode, "out": out, "err": err, "running_at_fill": running}}
        at_full = count()
        listing = mbq("runs", "list", "--db", db)
        show = mbq("runs", "show", "fp32/tiny/1", "--db", db)
        sh(f"rm {{folder}}/fill {{folder}}/fill2")
        rerun = mbq(*{sweep[len(MBQ):]!r})
        sh(f"cp {{db}} {str(tmp_path / 'copy.db')} && (cp {{db}}-wal {str(tmp_path / 'copy.db')}-wal 2>/dev/null; true)")
        print(json.dumps({{"full": full, "at_full": at_full, "listing": listing, "show": show, "rerun": rerun}}))
        """,
        env,
    )
    full = res["full"]
    assert full["running_at_fill"], "the sweep ended before the disk was filled"
    _one_clear_line(full, "the disk is full", "rerun")
    assert res["at_full"] >= 4  # the committed episodes are kept
    assert res["listing"]["rc"] == 0, res["listing"]  # and readable on the full disk
    assert "fp32" in res["listing"]["out"]
    assert res["show"]["rc"] == 0 and "state done" in res["show"]["out"], res["show"]
    rerun = res["rerun"]
    assert rerun["rc"] == 0, rerun
    assert planned_now(20 - res['at_full']) in rerun["out"], rerun["out"]
    copy = tmp_path / "copy.db"
    assert n_episodes(copy) == 2 + 18
    assert_consistent(copy)


def _killed_with_wal(tmp_path, env, db):
    """A registry whose last committed episodes live only in its -wal file (the writer was SIGKILLed)."""
    r = run(plan_cmd(db, ["fp32"], [1], 2), env)  # closed cleanly: everything folded into the main file
    assert r.returncode == 0, r.stdout + r.stderr
    p = start(plan_cmd(db, ["uniform_int4", "mixed_int4"], [1], 2), env)
    try:
        assert wait_until(lambda: n_episodes(db) >= 3, p), p.communicate()
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait(timeout=60)
        p.communicate()
    wal = db.with_name(db.name + "-wal")
    assert wal.exists() and wal.stat().st_size > 0
    return n_episodes(db)


def test_registry_left_by_a_crash_on_read_only_media(tmp_path):
    """A crash leaves the newest episodes in r.db-wal. On a read-only mount the registry must show them
    all, or say why it cannot: never silently show an older registry."""
    env = tiny_env(tmp_path)
    src = tmp_path / "src"
    src.mkdir()
    stored = _killed_with_wal(tmp_path, env, src / "r.db")
    with_shm, without_shm = tmp_path / "with-shm", tmp_path / "without-shm"
    for folder in (with_shm, without_shm):
        folder.mkdir()
        shutil.copy(src / "r.db", folder / "r.db")
        shutil.copy(src / "r.db-wal", folder / "r.db-wal")
    shutil.copy(src / "r.db-shm", with_shm / "r.db-shm")
    count = "from mbq.db import open_registry; import sys; print(len(open_registry(sys.argv[1], readonly=True).episode_records()))"
    res = _in_namespace(
        f"""
        out = {{}}
        for folder in ({str(with_shm)!r}, {str(without_shm)!r}):
            sh(f"mount --bind {{folder}} {{folder}} && mount -o remount,ro,bind {{folder}}")
            r = subprocess.run([sys.executable, "-c", {count!r}, folder + "/r.db"], capture_output=True, text=True)
            out[folder] = {{"api": [r.returncode, r.stdout.strip(), r.stderr], "list": mbq("runs", "list", "--db", folder + "/r.db")}}
        print(json.dumps(out))
        """,
        env,
    )
    ok = res[str(with_shm)]
    assert ok["api"][:2] == [0, str(stored)], ok  # every committed episode, read through the -wal
    assert ok["list"]["rc"] == 0 and "uniform_int4" in ok["list"]["out"]
    bad = res[str(without_shm)]
    if bad["api"][0] == 0:
        assert bad["api"][1] == str(stored), bad  # all of them, or a clear refusal: never fewer
    else:
        assert "RegistryError" in bad["api"][2] and "r.db-wal" in bad["api"][2], bad
        _one_clear_line(bad["list"], "r.db-wal", "not yet folded into the main file")
    # and the registry itself is intact: once writable, a rerun completes it
    r = run(plan_cmd(without_shm / "r.db", ["uniform_int4", "mixed_int4"], [1], 2), env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert n_episodes(without_shm / "r.db") == 6


def test_write_commands_on_a_read_only_registry_are_one_line_and_change_nothing(tmp_path):
    env = tiny_env(tmp_path)
    folder = tmp_path / "ro"
    folder.mkdir()
    db = folder / "r.db"
    r = run(plan_cmd(db, ["fp32"], [1], 2), env)
    assert r.returncode == 0, r.stdout + r.stderr
    before = outcomes(db)
    write_cmds = {
        "plan": plan_cmd(db, ["fp32", "uniform_int4"], [1], 3)[len(MBQ):],
        "goals": ["goals", "--seeds", "2", "--db", str(db)],
    }
    res = _in_namespace(
        f"""
        folder, db = {str(folder)!r}, {str(db)!r}
        sh(f"mount --bind {{folder}} {{folder}} && mount -o remount,ro,bind {{folder}}")
        out = {{name: mbq(*args) for name, args in {write_cmds!r}.items()}}
        out["stats"] = mbq("runs", "show", "fp32/tiny/1", "--db", db)
        print(json.dumps(out))
        """,
        env,
    )
    for name in write_cmds:
        _one_clear_line(res[name], "read-only")
    assert res["stats"]["rc"] == 0 and "state done" in res["stats"]["out"]
    assert outcomes(db) == before
    assert query(db, "SELECT COUNT(*) FROM runs") == [(1,)]


FUSE_HELPER = Path(__file__).parent / "helpers" / "fuse_passthrough.py"


def _can_fuse() -> bool:
    if not can_mount() or not os.path.exists("/dev/fuse"):
        return False
    with tempfile.TemporaryDirectory() as d:
        os.makedirs(f"{d}/b")
        os.makedirs(f"{d}/m")
        r = subprocess.run(["unshare", "-m", sys.executable, str(FUSE_HELPER), f"{d}/b", f"{d}/m", "--", "true"],
                           capture_output=True, text=True, timeout=60)
    return r.returncode == 0


_FUSE_RUNS = r"""
import json, subprocess, sys
out = {}
for name, args in json.loads(sys.argv[1]).items():
    r = subprocess.run([sys.executable, "-m", "mbq", *args], capture_output=True, text=True, timeout=300)
    out[name] = {"rc": r.returncode, "out": r.stdout, "err": r.stderr}
print(json.dumps(out))
"""


@pytest.mark.skipif(not _can_fuse(), reason="needs /dev/fuse and mount namespaces to mount the no-mmap FUSE filesystem")
def test_a_folder_where_wal_cannot_work_is_named_and_the_registry_stays_readable(tmp_path):
    """On a filesystem that refuses shared memory maps (FUSE with direct I/O here; network shares behave
    alike) SQLite accepts `journal_mode=WAL` and then fails on the -shm file. A new registry is refused with
    the reason, an existing one still reads, and no write command changes it."""
    env = tiny_env(tmp_path)
    backing, mnt = tmp_path / "backing", tmp_path / "mnt"
    backing.mkdir()
    mnt.mkdir()
    r = run(plan_cmd(backing / "old.db", ["fp32"], [1], 2), env)  # made on a local disk
    assert r.returncode == 0, r.stdout + r.stderr
    before = logical_digest(backing / "old.db")
    cmds = {
        "new": ["goals", "--seeds", "1", "--episodes", "2", "--db", str(mnt / "new.db")],
        "list": ["runs", "list", "--db", str(mnt / "old.db")],
        "show": ["goals", "show", "--db", str(mnt / "old.db")],
        "plan": plan_cmd(mnt / "old.db", ["fp32", "uniform_int4"], [1], 3)[len(MBQ):],
        "goals": ["goals", "--seeds", "2", "--db", str(mnt / "old.db")],
    }
    r = subprocess.run(
        ["unshare", "-m", sys.executable, str(FUSE_HELPER), str(backing), str(mnt), "--", sys.executable, "-c", _FUSE_RUNS,
         json.dumps(cmds)],
        env=env, capture_output=True, text=True, timeout=400,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    wrapper = json.loads(r.stdout.strip().splitlines()[-1])
    assert wrapper["rc"] == 0, wrapper
    res = json.loads(wrapper["stdout"].strip().splitlines()[-1])
    for name in ("new", "plan", "goals"):
        _one_clear_line(res[name], "cannot use WAL", "local disk")
    assert res["list"]["rc"] == 0 and "fp32" in res["list"]["out"], res["list"]
    assert res["show"]["rc"] == 0 and "seed 1: 2 episodes" in res["show"]["out"], res["show"]
    assert logical_digest(backing / "old.db") == before
    # back on a local disk the registry works as before
    r = run(plan_cmd(backing / "old.db", ["fp32"], [1], 3), env)
    assert r.returncode == 0 and "1 episode planned now" in r.stdout, r.stdout + r.stderr
