"""Security: nothing unpickles untrusted data, file-supplied names cannot write outside the output folder,
and SQL is always parameterised.

The restricted unpickler itself (allow-list, a pickle that would run a shell command, damaged archives)
is tested in tests/test_safe_pickle.py and through `mbq import dinowm` in tests/test_ingest_dinowm.py;
here the whole package is checked, statically (its syntax tree) and at run time (Python's audit hooks).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from helpers.fault_common import BUDGET_TOML, query
from mbq.cli import app

PKG = Path(__file__).resolve().parents[1] / "mbq"
SAFE_PICKLE = PKG / "ingest" / "safe_pickle.py"
runner = CliRunner()


def _sources() -> dict[Path, ast.Module]:
    return {p: ast.parse(p.read_text(), filename=str(p)) for p in sorted(PKG.rglob("*.py"))}


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return "?"


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def unsafe_loads(tree: ast.Module, path: Path) -> list[str]:
    """Calls that can deserialise code: pickle / torch.load without weights_only=True / numpy with
    allow_pickle=True / yaml.load without a safe loader / marshal; and any weights_only=False."""
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        where = f"{path.name}:{node.lineno} {name}"
        last = name.rsplit(".", 1)[-1]
        root = name.split(".", 1)[0]
        wo = _kw(node, "weights_only")
        if isinstance(wo, ast.Constant) and wo.value is False:
            found.append(f"{where}(weights_only=False)")
        if root in ("pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal") and last in (
            "load", "loads", "Unpickler", "open",
        ):
            found.append(where)
        elif last == "load" and root == "torch":
            if not (isinstance(wo, ast.Constant) and wo.value is True):
                found.append(f"{where} without weights_only=True")
        elif last in ("load", "loadtxt") and root in ("np", "numpy"):
            ap = _kw(node, "allow_pickle")
            if not (ap is None or (isinstance(ap, ast.Constant) and ap.value is False)):
                found.append(f"{where}(allow_pickle=...)")
        elif root == "yaml" and last in ("load", "load_all", "unsafe_load", "full_load"):
            loader = _kw(node, "Loader")
            if last != "load" or loader is None or "Safe" not in _dotted(loader):
                found.append(where)
    return found


def test_the_detector_finds_what_it_must():
    bad = ast.parse(
        "import pickle, torch, numpy as np, yaml\n"
        "pickle.load(f)\npickle.loads(b)\ntorch.load(p)\ntorch.load(p, weights_only=False)\n"
        "np.load(p, allow_pickle=True)\nyaml.load(t)\nyaml.unsafe_load(t)\nx = pickle.Unpickler(f)\n"
    )
    assert len(unsafe_loads(bad, Path("bad.py"))) == 9
    good = ast.parse("import torch, numpy as np, yaml\ntorch.load(p, weights_only=True)\nnp.load(p)\nyaml.load(t, Loader=yaml.SafeLoader)\n")
    assert unsafe_loads(good, Path("good.py")) == []


def test_no_code_path_unpickles_untrusted_data():
    found = []
    for path, tree in _sources().items():
        hits = unsafe_loads(tree, path)
        if path == SAFE_PICKLE:
            # the restricted unpickler subclasses pickle.Unpickler: that is the one allowed use
            hits = [h for h in hits if not h.endswith("pickle.Unpickler")]
        found += hits
    assert found == [], "unsafe deserialisation: " + "; ".join(found)


def test_every_unpickler_in_the_package_restricts_find_class():
    """Any class deriving from pickle.Unpickler must override find_class (the allow-list)."""
    subclasses = []
    for path, tree in _sources().items():
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and any(_dotted(b).endswith("Unpickler") for b in node.bases):
                methods = {n.name for n in node.body if isinstance(n, ast.FunctionDef)}
                subclasses.append((path.name, node.name, "find_class" in methods))
    assert subclasses, "the restricted unpickler was not found"
    assert all(ok for _, _, ok in subclasses), subclasses
    assert {p for p, _, _ in subclasses} == {SAFE_PICKLE.name}


_AUDIT = r"""
import json, runpy, sys
events = []
def hook(event, args):
    if event == "pickle.find_class":
        events.append(["pickle.find_class", str(args[0]), str(args[1])])
    elif event in ("os.system", "os.exec", "os.posix_spawn", "os.spawn"):
        events.append([event, str(args[0])[:80]])
    elif event == "subprocess.Popen":
        exe = str(args[0])
        # code_version() asks git for the commit; matplotlib lists the system fonts once (fc-list)
        if not (exe.endswith("git") or exe.endswith("fc-list")):
            events.append([event, exe])
sys.addaudithook(hook)
from mbq.cli import app
for argv in json.loads(sys.argv[1]):
    try:
        app(argv, standalone_mode=True)
    except SystemExit as e:
        if e.code not in (0, None):
            print(json.dumps({"failed": argv, "code": e.code}), file=sys.stderr)
            raise
print(json.dumps(events))
"""


def test_a_whole_workflow_runs_without_unpickling_or_spawning_anything(tmp_path):
    """Audit hooks see every unpickler global lookup and every process start: a checkpoint, goals, a plan
    over two variants, an artifact, listing, a report's statistics and an outcomes import need none."""
    from mbq.model import build_model, save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "tiny-model")
    (tmp_path / "budgets.toml").write_text(BUDGET_TOML)
    (tmp_path / "outcomes.csv").write_text(
        "run_name,variant,budget_id,seed,opt_steps,episode_id,success,goal_distance_init\n"
        "r,fp16,bA,1,2,0,1,20.0\nr,encfp16_0,bA,1,2,0,0,20.0\n"
    )
    db = str(tmp_path / "r.db")
    steps = [
        ["goals", "--seeds", "1", "--episodes", "2", "--db", db],
        ["plan", "--budget", "tiny", "-v", "fp32", "-v", "uniform_int4", "--seed", "1", "-n", "2", "--db", db],
        ["quantize", "mixed_int4", "-m", str(ckpt), "-o", str(tmp_path / "art")],
        ["runs", "list", "--db", db],
        ["stats", "paired", "uniform_int4", "fp32", "--db", db, "--resamples", "200"],
        ["import", "outcomes", str(tmp_path / "outcomes.csv"), "--db", db],
    ]
    env = dict(os.environ, MBQ_BUDGETS=str(tmp_path / "budgets.toml"), MBQ_MODEL=str(ckpt), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", _AUDIT, json.dumps(steps)], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    events = json.loads(r.stdout.strip().splitlines()[-1])
    assert events == [], events
    assert query(Path(db), "SELECT COUNT(*) FROM episodes") == [(4,)]  # the workflow really ran


# ----------------------------------------------------------------------------------------------------
# paths from files stay inside the output folder
# ----------------------------------------------------------------------------------------------------

HOSTILE_OUT = ["../escape", "../../escape", "a/../../escape", "/tmp/mbq-escape", "C:\\escape", "..", "x/..\\..\\y", "r\x00x"]


@pytest.mark.parametrize("out", HOSTILE_OUT)
def test_a_study_report_folder_cannot_leave_the_output_folder(tmp_path, out):
    from mbq.errors import ConfigError
    from mbq.study.spec import parse_study

    text = f'[study]\nname = "s"\n[[stage]]\nvariants = ["fp32"]\nbudgets = ["bA"]\n[report]\nout = {json.dumps(out)}\n'
    with pytest.raises(ConfigError, match="inside the study's output folder"):
        parse_study(text)


def test_a_hostile_study_writes_nothing_anywhere(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    os.chdir(work)
    (work / "s.toml").write_text('[study]\nname = "s"\n[[stage]]\nvariants = ["fp32"]\nbudgets = ["bA"]\n[report]\nout = "../../escape"\n')
    (work / "v.toml").write_text('[study]\nname = "s"\n[[stage]]\nvariants = ["../../v.toml"]\nbudgets = ["bA"]\n')
    (work / "n.toml").write_text('[study]\nname = "../n"\n[[stage]]\nvariants = ["fp32"]\nbudgets = ["bA"]\n')
    before = sorted(p.name for p in tmp_path.rglob("*"))
    for f, needle in (("s.toml", "[report].out"), ("v.toml", "variants"), ("n.toml", "[study].name")):
        r = runner.invoke(app, ["study", "run", f, "--db", str(work / "r.db")])
        assert isinstance(r.exception, SystemExit) and r.exit_code == 1, r.output
        assert needle in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize("name", ["../../../escaped", "/tmp/mbq-escaped", "..", "a/../../b", "..\\..\\c"])
def test_a_bit_map_name_cannot_steer_where_the_artifact_goes(tmp_path, name):
    """The display name of a bit-map file becomes part of the artifact's folder name, never a path."""
    from mbq.model import build_model, save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "work" / "tiny-model")
    work = tmp_path / "work"
    os.chdir(work)
    (work / "map.toml").write_text(f'name = {json.dumps(name)}\ndefault = 4\n')
    arts = work / "mbq-artifacts"

    def outside():  # the registry named by --db (quantize records the artifact there) is no escape
        return ({p for p in tmp_path.rglob("*") if not p.is_relative_to(arts) and not p.name.startswith("mbq.db")}
                | set(Path("/tmp").glob("mbq-escaped*")))

    before = outside()
    r = runner.invoke(app, ["quantize", "map.toml", "-m", str(ckpt), "--db", str(work / "mbq.db")])
    assert r.exit_code == 0, r.output
    written = [p for p in (work / "mbq-artifacts").rglob("*") if p.is_file()]
    assert written, "no artifact written"
    for p in written:
        assert p.resolve().is_relative_to((work / "mbq-artifacts" / "variants").resolve()), p
    (folder,) = {p.parent for p in written}
    assert folder.parent == work / "mbq-artifacts" / "variants"
    assert outside() == before


# ----------------------------------------------------------------------------------------------------
# SQL is parameterised
# ----------------------------------------------------------------------------------------------------

_SQL_CALLS = {"execute", "executemany", "executescript", "exec_driver_sql", "text"}
# f-strings that build SQL from values that are not user data, with the reason each is safe
_ALLOWED_SQL_FSTRINGS = {
    ("connection.py", "BUSY_TIMEOUT_MS"): "a module constant (an int); PRAGMA takes no bound parameters",
    ("connection.py", "mode"): "'IMMEDIATE' or 'DEFERRED', set only by mbq's own execution option; BEGIN takes no parameters",
}


def _interpolated_sql() -> list[tuple[str, int, str]]:
    """(file, line, what is interpolated) of every SQL call whose statement is not a plain literal."""
    out = []
    for path, tree in _sources().items():
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Call) and node.args):
                continue
            if _dotted(node.func).rsplit(".", 1)[-1] not in _SQL_CALLS:
                continue
            stmt = node.args[0]
            if isinstance(stmt, ast.JoinedStr):
                for part in stmt.values:
                    if isinstance(part, ast.FormattedValue):
                        out.append((path.name, node.lineno, ast.unparse(part.value)))
            elif isinstance(stmt, ast.BinOp) or (isinstance(stmt, ast.Call) and _dotted(stmt.func).endswith(".format")):
                out.append((path.name, node.lineno, ast.unparse(stmt)))
    return out


def test_sql_statements_are_never_built_from_data():
    found = _interpolated_sql()
    unexplained = [(f, ln, what) for f, ln, what in found if (f, what) not in _ALLOWED_SQL_FSTRINGS]
    assert unexplained == [], f"SQL built by string formatting (bind parameters instead): {unexplained}"
    # the allow-list holds only what is still there
    assert {(f, what) for f, _, what in found} == set(_ALLOWED_SQL_FSTRINGS)


def test_the_sql_scan_sees_formatted_statements():
    tree = ast.parse('c.execute(f"SELECT * FROM t WHERE name = \'{name}\'")\ns.exec(text("DELETE FROM t WHERE id = %s" % i))\n')
    hits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and _dotted(node.func).rsplit(".", 1)[-1] in _SQL_CALLS and node.args:
            a = node.args[0]
            if isinstance(a, (ast.JoinedStr, ast.BinOp)):
                hits.append(node.lineno)
    assert hits == [1, 2]


HOSTILE_NAME = "x'); DROP TABLE runs; --"


def test_hostile_names_are_stored_as_data(tmp_path):
    """A goal-set name and a bit-map display name that are SQL injections are stored literally."""
    from mbq.model import build_model, save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "tiny-model")
    (tmp_path / "budgets.toml").write_text(BUDGET_TOML)
    (tmp_path / "evil.toml").write_text(f"name = {json.dumps(HOSTILE_NAME)}\ndefault = 4\n")
    env = {"MBQ_BUDGETS": str(tmp_path / "budgets.toml"), "MBQ_MODEL": str(ckpt)}
    # `mbq plan` makes only the default goal set by itself: the hostile one is made by `mbq goals`.
    r = runner.invoke(app, ["goals", "--name", HOSTILE_NAME, "--seeds", "1", "--episodes", "1"], env=env)
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["plan", "--budget", "tiny", "-v", "evil.toml", "--seed", "1", "-n", "1", "--goals", HOSTILE_NAME], env=env)
    assert r.exit_code == 0, r.output
    db = tmp_path / "mbq.db"
    assert query(db, "SELECT name FROM goal_sets") == [(HOSTILE_NAME,)]
    assert query(db, "SELECT name FROM variants") == [(HOSTILE_NAME,)]
    assert query(db, "SELECT COUNT(*) FROM runs") == [(1,)]
    r = runner.invoke(app, ["runs", "list", "--variant", HOSTILE_NAME])
    assert r.exit_code == 0 and "1/1" in r.output, r.output
    r = runner.invoke(app, ["goals", "show", "--name", HOSTILE_NAME])
    assert r.exit_code == 0 and "seed 1: 1 episodes" in r.output, r.output
