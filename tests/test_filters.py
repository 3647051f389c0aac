"""One rule for names in every command that filters (issue 34): an unknown name is one `error:` line with
the valid names, exit 1, nothing written; a name that exists but matches nothing is "no runs match",
exit 0. Also: export files get the user's umask, `-o -` is stdout, read-only commands leave no -wal/-shm
files, `--model nonexist` lists each valid name once."""

from __future__ import annotations

import os
import stat

import pytest
from typer.testing import CliRunner

import helpers.report_synth as S
from helpers.fault_common import copy_registry, file_digest
from mbq.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return S.own_registry(tmp_path_factory.mktemp("filters") / "mbq.db", n_episodes=3,
                          names={"fp32", "uniform_int4", "mixed_int4"})


@pytest.fixture
def db(base, tmp_path, monkeypatch):
    d = copy_registry(base, tmp_path / "mbq.db")
    monkeypatch.setenv("MBQ_DB", str(d))
    return d


def _side_files(db):
    return [p.name for p in db.parent.iterdir() if p.name.endswith(("-wal", "-shm"))]


UNKNOWN = [
    (["export", "episodes", "--variant", "fp33"], ["unknown variant 'fp33'", "fp32", "mixed_int4"]),
    (["export", "episodes", "--budget", "ba"], ["unknown budget 'ba'", "bA"]),
    (["export", "episodes", "--goals", "wal"], ["unknown goal set 'wal'", "valid: wall"]),
    (["export", "episodes", "--model", "nonexist"], ["unknown model 'nonexist'", "synthetic-wm"]),
    (["export", "episodes", "--variant", "fp33", "-o", "out.csv"], ["unknown variant 'fp33'"]),
    (["runs", "list", "--variant", "fp33"], ["unknown variant 'fp33'"]),
    (["runs", "list", "--budget", "ba"], ["unknown budget 'ba'", "bA"]),
    (["stats", "paired", "fp33", "fp32"], ["unknown variant 'fp33'"]),
    (["stats", "paired", "fp32", "mixed_int4", "--budget", "ba"], ["unknown budget 'ba'"]),
    (["report", "--budget", "ba", "--out", "rep"], ["unknown budget 'ba'"]),
]


@pytest.mark.parametrize("argv, needles", UNKNOWN, ids=lambda a: " ".join(a) if isinstance(a[0], str) and a[0] in (
    "export", "runs", "stats", "report") else "")
def test_an_unknown_name_is_one_error_line_and_writes_nothing(db, argv, needles, tmp_path):
    before = file_digest(db)
    r = runner.invoke(app, argv)
    assert isinstance(r.exception, SystemExit) and r.exit_code == 1, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert not r.output.startswith("\n")  # no blank line before the error
    for n in needles:
        assert n in lines[0], lines[0]
    assert file_digest(db) == before
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "rep").exists()
    assert _side_files(db) == []


NO_MATCH = [
    ["export", "episodes", "--variant", "uniform_int3"],
    ["export", "episodes", "--budget", "dinowm", "-o", "out.csv"],
    ["runs", "list", "--variant", "uniform_int3"],
    ["runs", "list", "--budget", "dinowm"],
    ["stats", "paired", "fp32", "uniform_int3"],
]


@pytest.mark.parametrize("argv", NO_MATCH, ids=" ".join)
def test_a_known_name_that_matches_nothing_is_no_runs_match_exit_0(db, argv, tmp_path):
    before = file_digest(db)
    r = runner.invoke(app, argv)
    assert r.exit_code == 0, r.output
    assert "no runs match" in r.output and "error" not in r.output
    assert file_digest(db) == before and not (tmp_path / "out.csv").exists()


def test_export_follows_the_umask_and_dash_is_stdout(db, tmp_path):
    old = os.umask(0o027)
    try:
        r = runner.invoke(app, ["export", "episodes", "-o", str(tmp_path / "e.csv")])
        assert r.exit_code == 0, r.output
        assert stat.S_IMODE((tmp_path / "e.csv").stat().st_mode) == 0o640
        os.umask(0o022)
        r = runner.invoke(app, ["export", "episodes", "-o", str(tmp_path / "f.csv")])
        assert stat.S_IMODE((tmp_path / "f.csv").stat().st_mode) == 0o644
    finally:
        os.umask(old)
    r = runner.invoke(app, ["export", "episodes", "-o", "-"])
    assert r.exit_code == 0 and r.stdout.startswith("run_id,"), r.output
    assert not (tmp_path / "-").exists()


def test_read_only_commands_leave_no_wal_or_shm(db, tmp_path):
    for argv in (["runs", "list"], ["runs", "show", "1"], ["stats", "paired", "fp32", "mixed_int4"],
                 ["export", "episodes", "-o", str(tmp_path / "x.csv")], ["report", "--only", "paired-effects"]):
        r = runner.invoke(app, argv)
        assert r.exit_code == 0, (argv, r.output)
        assert _side_files(db) == [], argv
    bad = tmp_path / "trunc.db"
    bad.write_bytes(db.read_bytes()[:5000])
    r = runner.invoke(app, ["runs", "list", "--db", str(bad)])
    assert r.exit_code == 1 and r.output.startswith("error:")
    assert _side_files(db) == [] and bad.read_bytes() == db.read_bytes()[:5000]


def test_an_unknown_model_lists_each_valid_name_once(db, tmp_path):
    from mbq.db import open_registry

    with open_registry(db) as reg:  # a registry that recorded the shipped model under its own name
        reg.upsert_model("default", "cd" * 32, None, {})
    r = runner.invoke(app, ["plan", "--model", "nonexist", "--variant", "fp32", "--budget", "bA"])
    assert r.exit_code == 1
    valid = r.output.split("valid: ", 1)[1].split(" (")[0].split(", ")
    assert "default" in valid and len(valid) == len(set(valid)), r.output


def test_runs_list_hint_plans_in_this_registrys_world(tmp_path):
    db = tmp_path / "p.db"
    r = runner.invoke(app, ["goals", "--env", "pusht", "--name", "pusht", "--seed", "1", "-n", "1", "--db", str(db)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["runs", "list", "--db", str(db)])
    assert r.exit_code == 0 and "no runs match" in r.output
    hint = " ".join(r.output.split())
    assert "--goals pusht" in hint and "--budget pusht_study" in hint and "--model pusht" in hint, r.output
