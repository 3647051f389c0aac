"""The own-checkpoint recipe of docs/own-checkpoint.md, run as written (issue 34): import a DINO-WM
checkpoint made by the test helpers, write the study file, show it, run it, find the report. Only the
three input paths are replaced; bash runs the block in a fresh folder with a fresh registry."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from helpers.dinowm_testdata import Tiny, hydra_text, make_run

DOC = Path(__file__).resolve().parents[1] / "docs" / "own-checkpoint.md"


def test_the_own_checkpoint_recipe_runs_as_written(tmp_path):
    s = Tiny(num_hist=1)
    run = make_run(tmp_path / "inputs", s, seed=2, with_decoder=False,
                   hydra_override=hydra_text(s).replace("has_decoder: true", "has_decoder: false"))
    stats = tmp_path / "inputs" / "stats.json"
    stats.write_text(json.dumps(run.stats))
    (block,) = re.findall(r"```bash\n(.*?)```", DOC.read_text(), re.S)
    script = (block.replace("RUN_DIR", str(run.run_dir)).replace("DINOV2_PTH", str(run.dinov2))
              .replace("STATS_JSON", str(stats)))
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    bindir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bindir + os.pathsep + os.environ.get("PATH", ""), "MBQ_HOME": str(tmp_path / "home"),
           "HOME": str(tmp_path / "home")}
    env.pop("MBQ_DB", None)  # the recipe's default registry: ./mbq.db in the fresh folder
    proc = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=fresh, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "error:" not in proc.stdout + proc.stderr
    md = (fresh / "study-mywm" / "report" / "report.md").read_text()
    assert md.index("## Against the baseline") < md.index("## Outcomes")
    assert "uniform\\_int4" in md.split("## Outcomes")[0]  # the first table pairs it with fp32
    assert (fresh / "mbq.db").exists()
    # the hints of the sections it skips name this study's model, goal set and budget
    hints = [ln for ln in md.splitlines() if "Not available" in ln and "mbq plan" in ln]
    assert hints and all("--model mywm" in h and "--goals wall" in h for h in hints), hints
    assert all("--budget first" in h or "--budget OTHER_BUDGET" in h for h in hints), hints


def test_study_run_and_show_take_another_model(tmp_path):
    from typer.testing import CliRunner

    from helpers.study_tiny import make_tiny_study, one_cell_study
    from mbq.cli import app
    from mbq.model import build_model, save_checkpoint

    study = make_tiny_study(tmp_path / "s", one_cell_study())
    save_checkpoint(build_model("tiny", seed=7), tmp_path / "other-model")
    runner = CliRunner()
    db = str(tmp_path / "mbq.db")
    r = runner.invoke(app, ["study", "show", str(study), "--model", str(tmp_path / "other-model"), "--db", db])
    assert r.exit_code == 0, r.output
    assert "other-model" in r.output
    r = runner.invoke(app, ["study", "run", str(study), "--model", str(tmp_path / "other-model"), "--db", db,
                            "--workers", "1", "--out", str(tmp_path / "out"), "--resamples", "100"])
    assert r.exit_code == 0, r.output
    from mbq.db import open_registry

    with open_registry(db, readonly=True) as reg:
        models = {s.model for s in reg.run_summaries()}
    assert len(models) == 1 and "other-model" in next(iter(models))
