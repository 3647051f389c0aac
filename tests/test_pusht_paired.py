"""benchmarks/pusht_paired.py joins each side's pusht_model_targets files and compares paired."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from mbq.stats import sign_test_p

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "pusht_paired.py"


def _half(path: Path, first: int, wins: list[bool], **over) -> str:
    rec = {"model": "m", "weight_hash": over.pop("weight_hash", "a" * 64), "budget": "pusht", "seed": 1,
           "first": first, "episodes": len(wins), "chunk": 5, "floor": [False] * len(wins),
           "model_rows": [{"success": w} for w in wins], **over}
    path.write_text(json.dumps(rec))
    return str(path)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, check=False)


def test_halves_are_joined_and_the_discordant_pairs_counted(tmp_path):
    a = [True, True, False, True, False, False]
    b = [True, False, False, False, True, False]
    # side A in two halves written by --first 0 and --first 3; side B as one merged file with a list
    a0 = _half(tmp_path / "a0.json", 0, a[:3])
    a3 = _half(tmp_path / "a3.json", 3, a[3:])
    b_all = _half(tmp_path / "b.json", 0, b, weight_hash="b" * 64)
    rec = json.loads(Path(b_all).read_text())
    rec["episodes"] = list(range(6))
    Path(b_all).write_text(json.dumps(rec))
    res = _run("--a", a0, a3, "--b", b_all)
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert "6 paired episodes (0..5)" in out
    assert "aaaaaaaaaaaa: 3/6" in out and "bbbbbbbbbbbb: 2/6" in out
    assert "only aaaaaaaaaaaa: 2   only bbbbbbbbbbbb: 1   both: 1   neither: 2" in out
    assert f"p = {sign_test_p(2, 1):.3g}" in out
    assert "episodes only aaaaaaaaaaaa solves: [1, 3]" in out and "episodes only bbbbbbbbbbbb solves: [4]" in out


def test_only_shared_episodes_are_paired(tmp_path):
    a = _half(tmp_path / "a.json", 0, [True, False, True])
    b = _half(tmp_path / "b.json", 1, [True, True, False])
    res = _run("--a", a, "--b", b, "--label-a", "A", "--label-b", "B")
    assert res.returncode == 0, res.stderr
    assert "2 paired episodes (1..2)" in res.stdout and "left out (on one side only): [0, 3]" in res.stdout


def test_unpaired_measurements_and_bad_files_get_one_line(tmp_path):
    a = _half(tmp_path / "a.json", 0, [True, False])
    other_chunk = _half(tmp_path / "c.json", 0, [True, False], chunk=25)
    not_targets = tmp_path / "q.json"
    not_targets.write_text(json.dumps({"near": {}}))
    for args, msg in [
        (("--a", a, "--b", other_chunk), "differ in chunk"),
        (("--a", a, "--b", str(not_targets)), "not a --json file of pusht_model_targets.py"),
        (("--a", a, "--b", str(tmp_path / "missing.json")), "cannot read"),
        (("--a", a, other_chunk, "--b", a), "chunk 25 differs"),
    ]:
        res = _run(*args)
        assert res.returncode == 1 and msg in res.stderr, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1
