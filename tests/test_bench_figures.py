"""The "Measured figures" table of docs/measurements.md is generated from one stored `mbq bench --json` record
(mbq.bench.figures) and kept in step with it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mbq.bench import figures
from mbq.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
RECORD = ROOT / "benchmarks" / "results" / "bench-cpu.json"


def _record() -> dict:
    return json.loads(RECORD.read_text())


def test_the_readme_figures_are_the_stored_bench_record():
    readme = (ROOT / "docs" / "measurements.md").read_text()
    block = readme.split(figures.START, 1)[1].split(figures.END, 1)[0].strip()
    assert block == figures.figures_markdown(_record()), (
        "docs/measurements.md figures are stale: run `python -m mbq.bench.figures docs/measurements.md benchmarks/results/bench-cpu.json`")


def test_every_target_and_the_machine_are_in_the_table():
    rec = _record()
    text = figures.figures_markdown(rec)
    assert rec["machine"]["cpu"] in text and rec["machine"]["torch"] in text
    assert text.count("| target: ") == len(rec["targets"]) == 3
    for t in rec["targets"]:
        assert t["measured"] in text


def test_quick_records_and_missing_markers_are_refused():
    rec = _record()
    with pytest.raises(InputError, match="--quick"):
        figures.figures_markdown({**rec, "quick": True})
    with pytest.raises(InputError, match="figures:start"):
        figures.rewrite("# no block here\n", rec)


def test_the_generator_rewrites_only_its_block(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\n\nbefore\n{figures.START}\nold\n{figures.END}\nafter\n")
    res = subprocess.run([sys.executable, "-m", "mbq.bench.figures", str(readme), str(RECORD)],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    text = readme.read_text()
    assert text.startswith("# t\n\nbefore\n") and text.endswith(f"{figures.END}\nafter\n") and "old" not in text
    bad = subprocess.run([sys.executable, "-m", "mbq.bench.figures", str(readme), str(tmp_path / "missing.json")],
                         capture_output=True, text=True, check=False)
    assert bad.returncode == 1 and bad.stderr.startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1
    assert readme.read_text() == text  # nothing written on failure
