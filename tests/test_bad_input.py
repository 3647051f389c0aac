"""Bad input through the real CLI: each case gives exactly one line `error: ...` that says what is wrong
(listing the valid names, or the line of a malformed file), exit code 1, no traceback, and leaves the
registry exactly as it was (a hash of its logical content before and after).

The CLI runs in-process (typer's CliRunner) so the many cases stay fast; `SystemExit` is asserted, so an
unhandled exception (which CliRunner would also report as exit code 1) fails the test.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from helpers.fault_common import SLOW_BUDGET_TOML, copy_registry, file_digest, logical_digest
from mbq.cli import app

runner = CliRunner()
_SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "testdata"


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tiny checkpoint and a registry holding one planned run (fp32/tiny/1, 2 episodes)."""
    from mbq.model import build_model, save_checkpoint

    root = tmp_path_factory.mktemp("bad-input-base")
    ckpt = root / "tiny-model"
    save_checkpoint(build_model("tiny"), ckpt)
    (root / "budgets.toml").write_text(SLOW_BUDGET_TOML)
    env = {"MBQ_BUDGETS": str(root / "budgets.toml"), "MBQ_MODEL": str(ckpt), "MBQ_DB": str(root / "mbq.db")}
    r = runner.invoke(app, ["plan", "--budget", "tiny", "--variant", "fp32", "--seed", "1", "--episodes", "2"], env=env)
    assert r.exit_code == 0, r.output
    return root


@pytest.fixture
def cwd(base, tmp_path, monkeypatch):
    """This test's folder: a copy of the base registry and checkpoint, plus the input files of the cases."""
    copy_registry(base / "mbq.db", tmp_path / "mbq.db")
    shutil.copytree(base / "tiny-model", tmp_path / "tiny-model")
    shutil.copy(base / "budgets.toml", tmp_path / "budgets.toml")
    monkeypatch.setenv("MBQ_BUDGETS", str(tmp_path / "budgets.toml"))
    monkeypatch.setenv("MBQ_MODEL", str(tmp_path / "tiny-model"))
    monkeypatch.setenv("MBQ_DB", str(tmp_path / "mbq.db"))
    _write_inputs(tmp_path)
    return tmp_path


def _write_inputs(d: Path) -> None:
    files = {
        # bit maps
        "malformed.toml": 'name = "m"\n[bits\n"predictor.*" = 4\n',
        "malformed.json": '{"bits": {"predictor.*": 4},\n "default": 4,\n "rest_bits": 32,,\n}\n',
        "bits9.toml": "default = 9\n",
        "bits1.toml": '[bits]\n"predictor.*" = 1\n',
        "bits_nan.json": '{"bits": {"predictor.*": NaN}}\n',
        "bits_inf.toml": '[bits]\n"encoder.*" = inf\n',
        # studies
        "malformed_study.toml": '[study]\nname = "x"\n\n[[stage]\nvariants = ["fp32"]\n',
        "unknown_key_study.toml": '[study]\nname = "x"\ncolour = "red"\n[[stage]]\nvariants = ["fp32"]\nbudgets = ["bA"]\n',
        "nan_study.toml": '[study]\nname = "x"\nepisodes = nan\n[[stage]]\nvariants = ["fp32"]\nbudgets = ["bA"]\n',
        "unknown_variant_study.toml": (
            '[study]\nname = "x"\nmodel = "tiny-model"\n[[stage]]\nvariants = ["fp32", "e9p4"]\nbudgets = ["bA"]\n'
        ),
        "unknown_budget_study.toml": (
            '[study]\nname = "x"\nmodel = "tiny-model"\n[[stage]]\nvariants = ["fp32"]\nbudgets = ["bQ"]\n'
        ),
        # budgets
        "nan_budget.toml": "[budgets.nanb]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 16\ntopk = 4\nvar_scale = nan\n",
        "inf_budget.toml": "[budgets.infb]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = inf\ntopk = 4\n",
        # outcomes CSVs of the original pipeline
        "no_success.csv": "run_name,variant,budget_id,seed,episode_id,goal_distance_init\nr,fp16,bA,1,0,3.0\n",
        "nan_outcomes.csv": (
            "run_name,variant,budget_id,seed,opt_steps,episode_id,success,goal_distance_init\n"
            "r,fp16,bA,1,2,0,1,nan\nr,fp16,bA,1,2,1,1,inf\n"
        ),
        "not_outcomes.csv": "a,b,c\n1,2,3\n",
        # registries
        "not_sqlite.db": "run_name,variant\nthis is a CSV, not a database\n" * 20,
        "actions_nan.json": "[[1.0, 0.5], [NaN, 0.0]]\n",
    }
    for name, text in files.items():
        (d / name).write_text(text)
    # damaged checkpoints: half a weight file; one flipped byte inside the tensor data
    for name, damage in (("truncated-model", "truncate"), ("tampered-model", "flip")):
        shutil.copytree(d / "tiny-model", d / name)
        p = d / name / "model.safetensors"
        data = bytearray(p.read_bytes())
        if damage == "truncate":
            data = data[: len(data) // 2]
        else:
            data[-100] ^= 0xFF
        p.write_bytes(bytes(data))
    # damaged registries: truncated to a third, and one stamped by a newer mbq
    copy_registry(d / "mbq.db", d / "truncated.db")
    raw = (d / "truncated.db").read_bytes()
    (d / "truncated.db").write_bytes(raw[: len(raw) // 3])
    copy_registry(d / "mbq.db", d / "newer.db")
    c = sqlite3.connect(d / "newer.db")
    with c:
        c.execute("INSERT INTO schema_version VALUES (99, 'from the future', '2030-01-01')")
    c.close()  # closing folds the WAL into the file, so its bytes stay put from here on


PLAN = ["plan", "--budget", "tiny", "--seed", "1", "--episodes", "3"]

# (id, argv, substrings the one error line must hold)
CASES = [
    # unknown names, listing the valid ones
    ("unknown-variant", [*PLAN, "--variant", "e9p4"], ["unknown variant 'e9p4'", "valid:", "uniform_int4"]),
    ("unknown-variant-quantize", ["quantize", "mixed_int44", "-m", "tiny-model"], ["unknown variant 'mixed_int44'", "valid:"]),
    ("unknown-variant-stats", ["stats", "paired", "fp32", "nosuch"], ["unknown variant 'nosuch'", "valid: fp32"]),
    ("unknown-budget", ["plan", "--budget", "bZ", "--variant", "fp32"], ["unknown budget 'bZ'", "valid: bA, bB, bB_light, dinowm"]),
    ("unknown-budget-frontier", ["frontier", "--budget", "bZ"], ["unknown budget 'bZ'", "valid: tiny"]),
    ("unknown-model", [*PLAN, "--variant", "fp32", "--model", "nosuchmodel"], ["unknown model 'nosuchmodel'", "valid: default"]),
    ("unknown-run-id", ["runs", "show", "99"], ["unknown run '99'", "valid: 1=fp32/tiny/1"]),
    ("unknown-run-ref", ["runs", "show", "fp32/tiny/7"], ["unknown run 'fp32/tiny/7'", "valid: 1=fp32/tiny/1"]),
    ("unknown-study", ["study", "run", "nosuchstudy"], ["unknown study 'nosuchstudy'", "valid: activations, allocate, demo, paper, paper-sequential, planners, pusht-demo, pusht-paper, rules, strict"]),
    ("unknown-study-show", ["study", "show", "nosuchstudy"], ["unknown study 'nosuchstudy'", "valid:"]),
    ("unknown-variant-in-study", ["study", "run", "unknown_variant_study.toml"], ["unknown variant 'e9p4'", "valid:"]),
    ("unknown-budget-in-study", ["study", "run", "unknown_budget_study.toml"], ["unknown budget 'bQ'", "valid:"]),
    ("unknown-goal-set", ["goals", "show", "--name", "maze"], ["unknown goal set 'maze'", "valid: wall"]),
    # malformed files, with the line
    ("malformed-bitmap-toml", [*PLAN, "--variant", "malformed.toml"], ["malformed TOML", "line 2"]),
    ("malformed-bitmap-json", ["quantize", "malformed.json", "-m", "tiny-model"], ["malformed JSON", "line 3"]),
    ("malformed-study", ["study", "run", "malformed_study.toml"], ["malformed study file", "line 4"]),
    ("study-unknown-key", ["study", "show", "unknown_key_study.toml"], ["unknown key(s) colour", "valid:"]),
    # bits out of range
    ("bits-9-default", [*PLAN, "--variant", "bits9.toml"], ["9 bits is not supported", "valid: 2..8"]),
    ("bits-1-pattern", ["quantize", "bits1.toml", "-m", "tiny-model"], ["1 bits is not supported", "2..8"]),
    ("bits-9-name", [*PLAN, "--variant", "uniform_int9"], ["unknown variant 'uniform_int9'", "2..8"]),
    # damaged checkpoints, detected by hash
    ("truncated-checkpoint", [*PLAN, "--variant", "fp32", "--model", "truncated-model"], ["truncated-model", "sha256"]),
    ("tampered-checkpoint", [*PLAN, "--variant", "fp32", "--model", "tampered-model"], ["tampered-model", "sha256"]),
    ("tampered-checkpoint-quantize", ["quantize", "fp32", "-m", "tampered-model"], ["does not match the sha256"]),
    # registries that are not usable
    ("registry-not-sqlite", ["runs", "list", "--db", "not_sqlite.db"], ["not an mbq registry", "--db"]),
    ("registry-not-sqlite-plan", [*PLAN, "--variant", "fp32", "--db", "not_sqlite.db"], ["not an mbq registry"]),
    ("registry-truncated", ["runs", "list", "--db", "truncated.db"], ["truncated.db", "damaged"]),
    ("registry-truncated-plan", [*PLAN, "--variant", "fp32", "--db", "truncated.db"], ["truncated.db", "damaged"]),
    ("registry-newer", ["runs", "list", "--db", "newer.db"], ["newer mbq", "upgrade mbq"]),
    ("registry-newer-plan", [*PLAN, "--variant", "fp32", "--db", "newer.db"], ["newer mbq", "schema v99"]),
    ("registry-newer-stats", ["stats", "paired", "fp32", "fp32", "--db", "newer.db"], ["newer mbq"]),
    # states outside the canvas or inside the wall
    ("state-outside-canvas", ["env", "render", "--start", "100,10", "--goal", "10,10"], ["(100, 10)", "outside the arena"]),
    ("state-negative", ["env", "render", "--start", "10,10", "--goal", "-3,10"], ["outside the arena"]),
    ("state-inside-wall", ["env", "render", "--start", "32,10", "--goal", "10,10"], ["(32, 10)", "inside the wall"]),
    ("state-inside-moved-wall", ["env", "render", "--start", "20,50", "--goal", "50,10", "--layout", "20,12"], ["inside the wall"]),
    ("layout-out-of-range", ["goals", "--layout", "99,30"], ["out of range"]),
    # non-finite numbers
    ("nan-state", ["env", "render", "--start", "nan,10", "--goal", "10,10"], ["finite"]),
    ("inf-state", ["env", "render", "--start", "10,10", "--goal", "10,inf"], ["finite"]),
    ("nan-action", ["env", "render", "--start", "10,10", "--goal", "50,10", "--actions", "actions_nan.json"], ["finite"]),
    ("nan-layout", ["goals", "--layout", "nan,30"], ["nan,30"]),
    ("nan-bits-json", [*PLAN, "--variant", "bits_nan.json"], ["non-finite"]),
    ("inf-bits-toml", ["quantize", "bits_inf.toml", "-m", "tiny-model"], ["inf"]),
    ("nan-budget", ["plan", "--budget", "nanb", "--variant", "fp32", "--budgets", "nan_budget.toml"], ["var_scale", "finite"]),
    ("inf-budget", ["plan", "--budget", "infb", "--variant", "fp32", "--budgets", "inf_budget.toml"], ["samples"]),
    ("nan-study", ["study", "run", "nan_study.toml"], ["episodes", "nan"]),
    ("nan-outcomes-strict", ["import", "outcomes", "nan_outcomes.csv", "--strict"], ["line 2", "not a finite number"]),
    ("nan-outcomes", ["import", "outcomes", "nan_outcomes.csv"], ["nothing to import"]),
    # typos that must not make anything new; sizes that must be refused before any work
    ("unknown-goal-set-plan", [*PLAN, "--variant", "fp32", "--goals", "wal"],
     ["unknown goal set 'wal'", "valid: wall", "mbq goals --name wal --seeds 1 --episodes 3"]),
    ("goals-too-many", ["goals", "--seeds", "10000", "--episodes", "100000"], ["1,000,000,000 goals", "ask for fewer"]),
    ("plan-too-many", ["plan", "--budget", "tiny", "--variant", "fp32", "--seeds", "10000", "-n", "100000"],
     ["1,000,000,000 goals"]),
    ("goals-empty-name", ["goals", "--name", ""], ["--name must not be empty"]),
    # output paths that cannot be written: refused before any work, nothing printed
    ("report-out-proc", ["report", "--markdown", "--out", "/proc/nope"], ["--out /proc/nope cannot be written"]),
    ("report-out-under-a-file", ["report", "--out", "/dev/null/x"], ["/dev/null is not a folder"]),
    ("frontier-out-under-a-file", ["frontier", "--out", "/dev/null/x"], ["--out /dev/null/x cannot be written", "/dev/null is not a folder"]),
    ("quantize-out-proc", ["quantize", "e6p4", "-m", "tiny-model", "--out", "/proc/nope"], ["--out /proc/nope cannot be written"]),
    ("quantize-registry-in-proc", ["quantize", "e6p4", "-m", "tiny-model", "--db", "/proc/mbq.db"],
     ["--out /proc/mbq-artifacts/variants cannot be written"]),
    ("render-out-under-a-file", ["env", "render", "--start", "10,10", "--goal", "50,10", "--out", "/dev/null/x.png"],
     ["/dev/null is not a folder"]),
    ("export-out-proc", ["export", "episodes", "--out", "/proc/x.csv"], ["--out /proc/x.csv cannot be written"]),
    ("train-out-proc", ["train", "--preset", "tiny", "--out", "/proc/nope"], ["--out /proc/nope cannot be written"]),
    # external outcomes CSV with missing columns
    ("outcomes-missing-column", ["import", "outcomes", "no_success.csv"], ["missing column success"]),
    ("outcomes-unknown-format", ["import", "outcomes", "not_outcomes.csv"], ["episode_id", "success_rate"]),
]


# known names without results: not 'unknown', so not an error (exit 0: "no runs match", tests/test_filters.py
# has the rule), and the command that makes them
NO_MATCH_CASES = [
    ("known-variant-no-results", ["stats", "paired", "mixed_int4", "fp32"],
     ["variant 'mixed_int4' is known but has no results", "mbq plan --variant mixed_int4 --budget tiny"]),
    ("known-budget-no-results", ["stats", "paired", "fp32", "uniform_int4", "--budget", "bB"],
     ["budget 'bB' is known but has no results", "(budgets with results: tiny)", "mbq plan --variant fp32 --budget bB"]),
    ("known-budget-no-results-frontier", ["frontier", "--budget", "slow"], ["budget 'slow' is known but has no results"]),
]


@pytest.mark.parametrize("argv, needles", [pytest.param(a, n, id=i) for i, a, n in NO_MATCH_CASES])
def test_a_known_name_without_results_is_no_match_exit_0(cwd, argv, needles):
    before = _digests(cwd)
    r = runner.invoke(app, argv)
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("no runs match: "), r.output
    for n in needles:
        assert n in lines[0], lines[0]
    assert _digests(cwd) == before


def _digests(d: Path) -> dict[str, str]:
    out = {"mbq.db": logical_digest(d / "mbq.db")}
    for name in ("not_sqlite.db", "truncated.db", "newer.db"):
        out[name] = file_digest(d / name)
    return out


def _artifacts(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if "artifacts" in p.name or p.name.startswith("study-"))


@pytest.mark.parametrize("argv, needles", [pytest.param(a, n, id=i) for i, a, n in CASES])
def test_bad_input_is_one_line_exit_1_and_changes_nothing(cwd, argv, needles):
    before, files_before = _digests(cwd), _artifacts(cwd)
    r = runner.invoke(app, argv)
    assert isinstance(r.exception, SystemExit), f"unhandled {type(r.exception).__name__}: {r.exception}\n{r.output}"
    assert r.exit_code == 1, r.output
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.output
    assert not r.stdout.strip(), f"printed before the error: {r.stdout}"
    for n in needles:
        assert n in err[0], err[0]
    assert _digests(cwd) == before, "the registry (or a damaged registry file) changed"
    assert _artifacts(cwd) == files_before, "a failed command left files behind"


def test_the_real_outcomes_header_minus_one_column_names_it(cwd):
    """The shared CSV of the original study with one column cut out: the error names that column."""
    src = _SHARED / "dino-mbquant_episode_outcomes_transition_run_v2.csv"
    if not src.exists():
        pytest.skip(f"shared test data not found at {src}")
    lines = src.read_text().splitlines()[:20]
    header = lines[0].split(",")
    for col in ("success", "seed", "episode_id"):
        i = header.index(col)
        cut = [",".join(f for j, f in enumerate(ln.split(",")) if j != i) for ln in lines]
        (cwd / "cut.csv").write_text("\n".join(cut) + "\n")
        before = _digests(cwd)
        r = runner.invoke(app, ["import", "outcomes", "cut.csv"])
        assert isinstance(r.exception, SystemExit) and r.exit_code == 1, r.output
        (line,) = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert line.startswith("error: ") and col in line, line
        assert _digests(cwd) == before


def test_a_bad_input_in_a_real_process_is_one_line_on_stderr(cwd):
    """The same contract outside CliRunner: a real `mbq` process, its real stderr and exit status."""
    import os
    import subprocess
    import sys

    before = file_digest(cwd / "not_sqlite.db")
    r = subprocess.run(
        [sys.executable, "-m", "mbq", "plan", "--budget", "tiny", "--variant", "fp32", "--db", "not_sqlite.db"],
        capture_output=True, text=True, timeout=120, env=dict(os.environ), cwd=cwd,
    )
    assert r.returncode == 1
    assert [ln for ln in r.stderr.splitlines() if ln.strip()] == [
        "error: not_sqlite.db is not an mbq registry (not a SQLite database); point --db / MBQ_DB at another file"
    ]
    assert file_digest(cwd / "not_sqlite.db") == before
