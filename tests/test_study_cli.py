"""`mbq study list|show|run` end to end on the tiny model: collapse, skip, nothing-to-do, resume after a kill."""

from __future__ import annotations

import json
import re
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.db import open_registry
from mbq.study import load_study
from mbq.study.executors import SerialExecutor
from mbq.execute import plan_cells
from mbq.study.runner import resolve_study, run_study, study_inputs
from helpers.study_tiny import N_CELLS, N_DECLARED, N_EPISODES, TINY_STUDY, make_tiny_study, one_cell_study, stored_episodes

runner = CliRunner()


def _invoke(*args):
    r = runner.invoke(app, list(args))
    return r, " ".join(r.output.split())  # rich wraps long lines at the test terminal's width


def test_list_shows_the_shipped_studies_with_their_declared_size():
    r, out = _invoke("study", "list")
    assert r.exit_code == 0, r.output
    assert "paper" in out and "strict" in out
    paper = load_study("paper")
    assert len(paper.cells()) == 65 and sum(c.episodes for c in paper.cells()) == 650
    assert re.search(r"paper\W+65\W+650\W", out), out


def test_run_help_names_every_shipped_study():
    r, out = _invoke("study", "run", "--help")
    assert r.exit_code == 0, r.output
    for name in ("allocate", "demo", "paper", "pusht-demo", "pusht-paper", "rules", "strict"):
        # a whole name, not part of another ("demo" inside "pusht-demo")
        assert re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", out), name


def test_show_collapses_equal_configurations(tmp_path):
    study = make_tiny_study(tmp_path)
    r, out = _invoke("study", "show", str(study))
    assert r.exit_code == 0, r.output
    assert f"{N_DECLARED} declared cells -> {N_CELLS} distinct" in out
    assert "ret0_tail = uniform_int4" in out and "ret100_tail = mixed_int4" in out
    assert f"0 of {N_EPISODES} stored" in out
    assert not (tmp_path / "mbq.db").exists()  # show never creates a registry


def test_run_then_rerun_does_nothing_and_says_so(tmp_path):
    study = make_tiny_study(tmp_path)
    r, out = _invoke("study", "run", str(study), "--resamples", "200")
    assert r.exit_code == 0, r.output
    for step in ("goals", "quantize", "plan", "stats", "frontier", "report"):
        assert step in out
    report = tmp_path / "study-tinystudy" / "report" / "report.md"
    assert f"report: {report.relative_to(tmp_path)}" in out and report.exists()
    assert f"planned {N_EPISODES} episodes in {N_CELLS} cells" in out
    figures = {p.stem for p in (report.parent / "figures").glob("*.png")}
    assert {"frontier", "bit-ladder", "budget-sensitivity", "forest", "difficulty"} <= figures
    stats = json.loads((tmp_path / "study-tinystudy" / "stats.json").read_text())
    pairs = {(r["result"]["variant_a"], r["result"]["variant_b"], r["result"]["budget"], r["result"]["stats"]["n_units"])
             for r in stats["paired_effects"]["rows"]}
    assert ("mixed_int4", "uniform_int4", "t1", 4) in pairs  # 2 seeds x 2 episodes, the aliases counted once
    first = stored_episodes(tmp_path / "mbq.db")
    assert len(first) == N_EPISODES
    with open_registry(tmp_path / "mbq.db", readonly=True) as reg:
        assert {s.run.state for s in reg.run_summaries()} == {"done"}
        assert len(reg.run_summaries()) == N_CELLS  # aliases share a run
        infos = {v.name: v for v in reg.variant_infos()}
        assert all(infos[n].disk_bytes for n in ("fp32", "uniform_int4", "mixed_int4"))  # artifacts written
    stamp = report.stat().st_mtime_ns

    r, out = _invoke("study", "show", str(study))
    assert f"{N_EPISODES} of {N_EPISODES} stored" in out and "up to date" in out

    r, out = _invoke("study", "run", str(study), "--resamples", "200")
    assert r.exit_code == 0, r.output
    assert "nothing to do" in out and str(report.relative_to(tmp_path)) in out
    assert report.stat().st_mtime_ns == stamp
    assert stored_episodes(tmp_path / "mbq.db") == first

    # a study that asks for one more seed plans exactly the new cells and rebuilds the report
    bigger = TINY_STUDY.replace('budgets = ["t2"]\nseeds = [1]', 'budgets = ["t2"]\nseeds = [1, 3]')
    assert bigger != TINY_STUDY
    study.write_text(bigger)
    r, out = _invoke("study", "run", str(study), "--resamples", "200")
    assert r.exit_code == 0, r.output
    assert "planned 4 episodes in 2 cells" in out
    after = stored_episodes(tmp_path / "mbq.db")
    assert {k: v for k, v in after.items() if k in first} == first and len(after) == N_EPISODES + 4
    assert report.stat().st_mtime_ns != stamp


def test_killed_study_resumes_with_the_missing_cells(tmp_path):
    ref = tmp_path / "ref"
    study = make_tiny_study(ref)
    with open_registry(ref / "mbq.db") as reg:
        rs = resolve_study(load_study(study), reg)
        run_study(reg, rs, ref / "out", executor=SerialExecutor(), analyse=False)
        expected = stored_episodes(ref / "mbq.db")
        # results outside the study (another variant, a third episode of a study cell) stay out of its report
        t1 = rs.budgets["t1"]
        plan_cells(reg, model_ref=rs.model_ref, variants=["uniform_int8", "fp32"], budget=t1, seeds=[1], n_episodes=3)
        inputs = study_inputs(reg, rs)
        assert len(reg.episode_records()) == N_EPISODES + 4
        assert len(inputs.episodes) == N_EPISODES and {r.variant for r in inputs.episodes} == {"fp32", "uniform_int4", "mixed_int4"}
        assert all(r.episode < 2 for r in inputs.episodes)
        assert not [r for r in inputs.runs if r.variant == "fp32" and r.budget == "t1" and r.seed == 1]

    work = tmp_path / "work"
    study = make_tiny_study(work)
    db = work / "mbq.db"
    env = {**os.environ, "MBQ_DB": str(db)}
    # two local workers (explicit, whatever this machine's core count)
    proc = subprocess.Popen([sys.executable, "-m", "mbq", "study", "run", str(study), "--workers", "2"], cwd=work,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        n = 0
        while time.monotonic() < deadline and proc.poll() is None:
            if db.exists():
                try:
                    n = len(stored_episodes(db))
                except Exception:  # the registry is being created; look again
                    n = 0
                if n:
                    break
            time.sleep(0.05)
        assert proc.poll() is None, f"the study finished before it could be killed: {proc.stderr.read()!r}"
        workers = _children(proc.pid)
        assert workers, "the study runs its cells in worker processes"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        # the workers of a parent killed outright notice and exit (no orphans waiting forever)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in workers):
            time.sleep(0.2)
        assert not [p for p in workers if Path(f"/proc/{p}").exists()]
    finally:
        if proc.poll() is None:
            proc.kill()
    partial = stored_episodes(db)
    assert 0 < len(partial) < N_EPISODES
    with open_registry(db, readonly=True) as reg:
        assert "running" in {s.run.state for s in reg.run_summaries()}  # left behind by the killed process

    r, out = _invoke("study", "run", str(study), "--db", str(db), "--out", str(work / "out"), "--resamples", "200")
    assert r.exit_code == 0, r.output
    assert f"planned {N_EPISODES - len(partial)} episodes" in out
    resumed = stored_episodes(db)
    assert resumed == expected
    with open_registry(db, readonly=True) as reg:
        assert {s.run.state for s in reg.run_summaries()} == {"done"}


def _children(pid: int) -> list[int]:
    """Process ids whose parent is `pid` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_errors_are_one_line(tmp_path):
    r = runner.invoke(app, ["study", "run", "no-such-study"])
    assert r.exit_code == 1 and "unknown study 'no-such-study'" in r.output and "paper" in r.output
    study = make_tiny_study(tmp_path)
    r = runner.invoke(app, ["study", "run", str(study), "--scheduler", "tcp://127.0.0.1:8786"])
    assert r.exit_code == 1 and "--scheduler is for --executor dask" in r.output
    r = runner.invoke(app, ["study", "run", str(study), "--executor", "dask", "--workers", "1"])
    assert r.exit_code == 1 and "--workers is for --executor local" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY_STUDY.replace('"fp32", "uniform_int4", "mixed_int4"]', '"fp32", "uniform_int5x"]'))
    r = runner.invoke(app, ["study", "show", str(bad)])
    assert r.exit_code == 1 and "unknown variant 'uniform_int5x'" in r.output
    assert not (tmp_path / "mbq.db").exists()
    unknown_budget = tmp_path / "nobudget.toml"
    unknown_budget.write_text(TINY_STUDY.replace('budgets = ["t2"]', 'budgets = ["t9"]'))
    r = runner.invoke(app, ["study", "run", str(unknown_budget)])
    assert r.exit_code == 1 and "unknown budget 't9'" in r.output


@pytest.mark.parametrize("name", ["paper", "strict"])
def test_shipped_studies_parse(name):
    spec = load_study(name)
    assert spec.name == name and spec.cells()


def test_a_folder_named_like_a_shipped_study_does_not_hide_it(tmp_path, monkeypatch):
    """`mbq study run paper` from a directory holding a folder `paper/` (say, an earlier run's output)."""
    (tmp_path / "paper").mkdir()
    monkeypatch.chdir(tmp_path)
    assert load_study("paper").name == "paper"
    r = runner.invoke(app, ["study", "show", "paper"])
    assert r.exit_code == 0, r.output
    (tmp_path / "mine").write_text(TINY_STUDY)  # a file without a suffix is still read as a file
    assert load_study("mine").cells()


def test_the_study_steps_are_counted_once_each_whatever_the_report_formats(tmp_path):
    # the CLI prints "[i/6] step": with two report formats the report step was said twice ("[7/6]")
    class Steps:
        def __init__(self):
            self.names = []

        def step(self, name, detail=""):
            self.names.append(name)

        def plan_start(self, *args):
            pass

        unit_done = note = plan_start

    study = make_tiny_study(tmp_path, one_cell_study())
    steps = Steps()
    with open_registry(tmp_path / "r.db") as reg:
        out = run_study(reg, resolve_study(load_study(study), reg), tmp_path / "out", executor=SerialExecutor(),
                        progress=steps, formats=["markdown", "latex"])
    assert steps.names == ["goals", "quantize", "plan", "stats", "frontier", "report"]
    assert len(out.report_main) == 2
