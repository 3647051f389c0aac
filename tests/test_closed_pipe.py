"""A closed stdout pipe is not an error (issue 34): `mbq ... | head -1` exits 0 with nothing on stderr,
as `git log | head` does. Real subprocesses whose stdout is a pipe with no reader left."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

import helpers.report_synth as S


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    return S.own_registry(tmp_path_factory.mktemp("pipe") / "mbq.db", n_episodes=3,
                          names={"fp32", "uniform_int4", "mixed_int4"})


@pytest.mark.parametrize("args", [
    ["variants", "list"], ["runs", "show", "1"], ["export", "episodes"], ["stats", "paired", "mixed_int4", "uniform_int4"],
    ["--help"],
], ids=lambda a: " ".join(a))
def test_closed_stdout_pipe_exits_0_quietly(db, args, tmp_path):
    r, w = os.pipe()
    os.close(r)  # the reader is gone before mbq writes a byte: every write to stdout meets EPIPE
    env = {**os.environ, "MBQ_DB": str(db)}
    try:
        proc = subprocess.run([sys.executable, "-m", "mbq", *args, "--db", str(db)] if args != ["--help"]
                              else [sys.executable, "-m", "mbq", "--help"],
                              stdout=w, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path, timeout=120)
    finally:
        os.close(w)
    assert proc.returncode == 0, proc.stderr
    noise = "Matplotlib is building the font cache"  # a fresh HOME (conftest), not mbq
    assert [ln for ln in proc.stderr.splitlines() if ln.strip() and not ln.startswith(noise)] == [], proc.stderr
