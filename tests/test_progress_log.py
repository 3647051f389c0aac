"""Long commands whose output is a file or a pipe print a progress line every ~30 s (issue 34): rich draws
its bar only on a terminal, so `mbq study run paper > run.log` printed nothing for 24 minutes. Real
subprocesses with stdout in a file; MBQ_PROGRESS_S=0 makes every update a line."""

from __future__ import annotations

import os
import subprocess
import sys

from helpers.study_tiny import make_tiny_study, one_cell_study
from mbq.commands.common import PlainProgress

BUDGET = "[budgets.tiny]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 8\ntopk = 2\n"


def _run(args, tmp_path, every: str):
    env = {**os.environ, "MBQ_DB": str(tmp_path / "mbq.db"), "MBQ_PROGRESS_S": every}
    with open(tmp_path / "run.log", "w") as log:
        proc = subprocess.run([sys.executable, "-m", "mbq", *args], stdout=log, stderr=subprocess.PIPE, text=True,
                              env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return (tmp_path / "run.log").read_text()


def test_plan_into_a_file_prints_progress_lines(tmp_path):
    from mbq.model import build_model, save_checkpoint

    save_checkpoint(build_model("tiny", seed=1), tmp_path / "m")
    (tmp_path / "b.toml").write_text(BUDGET)
    log = _run(["plan", "--model", str(tmp_path / "m"), "--budget", "tiny", "--budgets", str(tmp_path / "b.toml"),
                "--variant", "fp32", "--seed", "1", "-n", "3"], tmp_path, "0")
    lines = [ln for ln in log.splitlines() if "succeeded" in ln and "/3" in ln]
    assert lines, log
    assert lines[-1].endswith("3/3") or "3/3" in lines[-1]
    assert "\x1b[" not in log  # no terminal escape codes in a file


def test_study_run_into_a_file_prints_progress_lines(tmp_path):
    study = make_tiny_study(tmp_path / "s", one_cell_study())
    log = _run(["study", "run", str(study), "-w", "1", "--out", str(tmp_path / "out")], tmp_path, "0")
    assert any("episodes: " in ln for ln in log.splitlines()), log


def test_plain_progress_prints_at_most_every_interval():
    out = []

    class Con:
        def print(self, text, **_):
            out.append(text)

    t = [0.0]
    p = PlainProgress(console=Con(), every_s=30)
    p._clock = lambda: t[0]
    p.start()
    task = p.add_task("episodes", total=100)
    for i in range(100):
        t[0] += 1.0  # one episode a second: a line every 30 of them
        p.update(task, advance=1)
    p.stop()
    assert len(out) == 100 // 30 + 1  # three timed lines and the final one
    assert out[0].startswith("[30 s] episodes: 30/100, ETA 70 s") and out[-1].startswith("[100 s] episodes: 100/100")


def test_plain_progress_prints_a_tasks_fields():
    out = []

    class Con:
        def print(self, text, **_):
            out.append(text)

    p = PlainProgress(console=Con(), every_s=0)
    task = p.add_task("training", total=4, info="")
    p.update(task, completed=2, info="loss 0.1234")
    assert out and out[-1].endswith("training: 2/4, ETA 0 s (loss 0.1234)") or "(loss 0.1234)" in out[-1]
