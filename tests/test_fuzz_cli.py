"""Property-based tests (hypothesis): any study file, budget file or CLI argument list either parses and
runs or fails with an mbq error (exit code 1, one `error:` line); never an unhandled exception.

The bit-map parser and the outcomes-CSV reader have their own fuzz tests (tests/test_quant_variants.py,
tests/test_ingest_original.py); here they are reached again only through the CLI's argument handling.
Example counts are kept modest so the module runs in seconds.
"""

from __future__ import annotations

import json
import math
import re

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from helpers.fault_common import BUDGET_TOML, default_sigint
from mbq.cli import app
from mbq.errors import MbqError

runner = CliRunner()
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CLI = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# ----------------------------------------------------------------------------------------------------
# a small TOML writer for generated documents (TOML accepts JSON's string escapes, nan and inf)
# ----------------------------------------------------------------------------------------------------


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # TOML refuses JSON's surrogate-pair escapes
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_value(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    lines = [f"{_value(k)} = {_value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list)) or
             (isinstance(v, list) and not all(isinstance(x, dict) for x in v)) or v == []]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{_value(k)}]")
            lines += [f"{_value(kk)} = {_value(vv)}" for kk, vv in v.items() if not isinstance(vv, dict)]
            for kk, vv in v.items():
                if isinstance(vv, dict):
                    lines.append(f"[{_value(k)}.{_value(kk)}]")
                    lines += [f"{_value(a)} = {_value(b)}" for a, b in vv.items()]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines.append(f"[[{_value(k)}]]")
                lines += [f"{_value(a)} = {_value(b)}" for a, b in item.items()]
    return "\n".join(lines) + "\n"


def test_the_toml_writer_round_trips():
    import tomllib

    doc = {"study": {"name": "x", "episodes": 3}, "stage": [{"variants": ["a", "b"], "seeds": 2}], "budgets": {"t": {"goal_H": 1.5}}}
    assert tomllib.loads(to_toml(doc)) == doc


# ----------------------------------------------------------------------------------------------------
# study files
# ----------------------------------------------------------------------------------------------------

names = st.one_of(
    st.sampled_from(["fp32", "uniform_int4", "mixed_int4", "e6p4", "ret50_tail", "bA", "bB", "wall", "s1", "x.y-z"]),
    st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=12),
)
scalars = st.one_of(
    st.integers(-3, 200_000), st.floats(allow_nan=True, allow_infinity=True), st.booleans(), names,
)
values = st.one_of(scalars, st.lists(st.one_of(names, st.integers(-2, 12)), max_size=4))
keys = st.one_of(st.sampled_from(["name", "variants", "budgets", "seeds", "episodes", "model", "goal_set", "description",
                                  "formats", "out", "a", "b", "goal_H", "opt_steps", "max_iter", "samples", "topk"]), names)
tables = st.dictionaries(keys, values, max_size=6)
studies = st.fixed_dictionaries(
    {},
    optional={
        "study": tables,
        "stage": st.lists(tables, max_size=3),
        "budgets": st.dictionaries(names, tables, max_size=2),
        "comparison": st.lists(tables, max_size=2),
        "report": st.dictionaries(st.sampled_from(["formats", "out", "x"]),
                                  st.one_of(values, st.sampled_from(["../up", "/abs", "ok/sub", "a\\..\\..", "C:x"])), max_size=2),
        "extra": tables,
    },
)


# documents close to a valid study (most parse), so the checks on what parses get exercised too
good_names = st.sampled_from(["fp32", "uniform_int4", "mixed_int4", "e6p4", "ret50_tail", "x.y-z", "s1"])
near_valid_studies = st.fixed_dictionaries(
    {
        "study": st.fixed_dictionaries({"name": good_names}, optional={"episodes": st.integers(-1, 100_001),
                                                                       "goal_set": names, "model": names}),
        "stage": st.lists(
            st.fixed_dictionaries(
                {"variants": st.lists(good_names, min_size=1, max_size=3), "budgets": st.lists(st.sampled_from(["bA", "bB", "t"]), min_size=1, max_size=2)},
                optional={"seeds": st.one_of(st.integers(-1, 4), st.lists(st.integers(-1, 5), max_size=3)),
                          "episodes": st.integers(0, 3), "name": good_names},
            ),
            min_size=1, max_size=3,
        ),
    },
    optional={"report": st.fixed_dictionaries({}, optional={"out": st.sampled_from(["r", "a/b", "../up", "/abs", "a/../..", "", "ok\\..\\.."]),
                                                            "formats": st.lists(st.sampled_from(["markdown", "latex", "pdf"]), max_size=2)})},
)


def _check_spec(spec) -> None:
    from pathlib import PurePosixPath

    out = PurePosixPath(spec.report_out)
    assert not out.is_absolute() and ".." not in out.parts
    keys = [(c.variant, c.budget, c.seed) for c in spec.cells()]
    assert len(keys) == len(set(keys))
    assert all(c.episodes >= 1 and c.seed >= 0 for c in spec.cells())


@FAST
@given(st.one_of(studies, near_valid_studies))
def test_any_study_document_parses_or_raises_an_mbq_error(doc):
    from mbq.study.spec import parse_study

    try:
        spec = parse_study(to_toml(doc), source="fuzz.toml")
    except MbqError:
        return
    _check_spec(spec)


@FAST
@given(st.text(max_size=300))
def test_any_study_text_parses_or_raises_an_mbq_error(text):
    from mbq.study.spec import parse_study

    try:
        spec = parse_study(text, source="fuzz.toml")
    except MbqError:
        return
    _check_spec(spec)


def test_a_valid_study_passes_the_fuzzed_checks():
    from mbq.study.spec import parse_study

    doc = {"study": {"name": "ok"}, "stage": [{"variants": ["fp32", "mixed_int4"], "budgets": ["bA"], "seeds": 2}],
           "report": {"out": "r/sub"}}
    spec = parse_study(to_toml(doc))
    _check_spec(spec)
    assert len(spec.cells()) == 4


# ----------------------------------------------------------------------------------------------------
# budget files
# ----------------------------------------------------------------------------------------------------

budget_tables = st.dictionaries(
    st.sampled_from(["goal_H", "opt_steps", "max_iter", "samples", "topk", "var_scale", "alpha", "oracle_stop",
                     "success_at", "frameskip", "name", "bogus"]),
    st.one_of(st.integers(-5, 10_000), st.floats(allow_nan=True, allow_infinity=True), st.booleans(), names),
    max_size=10,
)


num = st.one_of(st.integers(-1, 400), st.floats(-1, 5), st.sampled_from([math.nan, math.inf, True]))
near_valid_budget = st.fixed_dictionaries(
    {"goal_H": st.integers(0, 6), "opt_steps": st.integers(0, 4), "max_iter": st.integers(0, 4)},
    optional={"samples": num, "topk": num, "var_scale": num, "alpha": num,
              "oracle_stop": st.one_of(st.booleans(), num, st.sampled_from(["none", "batch", "episode", "all"])),
              "success_at": st.one_of(num, st.sampled_from(["iteration_end", "any_step", "end"])), "frameskip": num},
)
budget_docs = st.one_of(
    st.dictionaries(st.sampled_from(["budgets", "t", "x"]), st.dictionaries(names, budget_tables, max_size=3), max_size=2),
    st.dictionaries(good_names, near_valid_budget, min_size=1, max_size=2).map(lambda d: {"budgets": d}),
)


@FAST
@given(budget_docs)
def test_any_budget_document_parses_or_raises_an_mbq_error(doc):
    from mbq.plan import parse_budgets

    try:
        budgets = parse_budgets(to_toml(doc), source="fuzz.toml")
    except MbqError:
        return
    for b in budgets.values():  # what parses is a usable budget
        assert b.goal_H >= 1 and b.opt_steps >= 1 and b.max_iter >= 1 and 1 <= b.topk <= b.samples
        assert math.isfinite(b.var_scale) and math.isfinite(b.alpha)
        assert b.oracle_stop in ("none", "batch", "episode") and b.success_at in ("iteration_end", "any_step")


# ----------------------------------------------------------------------------------------------------
# the CLI's argument handling
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cli_home(tmp_path_factory):
    """A folder with a tiny checkpoint, a user budget, a small registry and a file that is not SQLite."""
    from mbq.model import build_model, save_checkpoint

    d = tmp_path_factory.mktemp("fuzz-cli")
    save_checkpoint(build_model("tiny"), d / "tiny-model")
    (d / "budgets.toml").write_text(BUDGET_TOML)
    (d / "not-a-registry.db").write_text("not sqlite\n" * 10)
    (d / "map.toml").write_text('default = 4\n[bits]\n"predictor.*" = 8\n')
    env = {"MBQ_BUDGETS": str(d / "budgets.toml"), "MBQ_MODEL": str(d / "tiny-model"), "MBQ_DB": str(d / "r.db")}
    r = runner.invoke(app, ["plan", "--budget", "tiny", "-v", "fp32", "--seed", "1", "-n", "1"], env=env)
    assert r.exit_code == 0, r.output
    return d


def _invoke_ok(argv, env, cwd, monkeypatch):
    monkeypatch.chdir(cwd)
    r = runner.invoke(app, argv, env=env)
    assert r.exit_code in (0, 1, 2), (argv, r.exit_code, r.output)
    if r.exit_code:
        assert isinstance(r.exception, SystemExit), f"{argv}: unhandled {type(r.exception).__name__}: {r.exception}"
        err = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert err and err[-1].startswith("error: "), (argv, r.stderr)
        assert "Traceback" not in r.output
    return r


junk = st.sampled_from(["", "-", "--", "0", "-1", "1", "3", "1e99", "nan", "inf", "-inf", "x", "../x", "/", "fp32", "bA",
                        "tiny", "e9p4", "uniform_int4", "map.toml", "10,10", "32,30", "100,3", "nan,1", "1,2,3", "ß", "'; --"])


def _argv(options, values):
    pairs = st.lists(st.tuples(st.sampled_from(options), values), max_size=6)
    extras = st.lists(junk, max_size=2)
    return st.tuples(pairs, extras).map(lambda t: [x for kv in t[0] for x in kv] + t[1])


PLAN_OPTS = ["--variant", "-v", "--budget", "-b", "--seeds", "--seed", "--episodes", "-n", "--model", "-m", "--goals",
             "--budgets", "--bogus"]


@CLI
@given(_argv(PLAN_OPTS, junk))
def test_plan_arguments(cli_home, monkeypatch, argv):
    # Every fully valid request stops at the registry, which is not SQLite: no planning starts.
    env = {"MBQ_BUDGETS": str(cli_home / "budgets.toml"), "MBQ_MODEL": str(cli_home / "tiny-model"),
           "MBQ_DB": str(cli_home / "not-a-registry.db")}
    r = _invoke_ok(["plan", *argv], env, cli_home, monkeypatch)
    assert r.exit_code != 0 or "--help" in argv


GOALS_OPTS = ["--env", "--seeds", "--seed", "--episodes", "-n", "--name", "--layout", "--bogus"]


@CLI
@given(st.sampled_from([[], ["show"]]), _argv(GOALS_OPTS, junk))
def test_goals_arguments(cli_home, monkeypatch, sub, argv):
    env = {"MBQ_DB": str(cli_home / "not-a-registry.db")}
    _invoke_ok(["goals", *sub, *argv], env, cli_home, monkeypatch)


RUNS_OPTS = ["--variant", "-v", "--budget", "-b", "--state", "--bogus"]


@CLI
@given(st.sampled_from([["runs", "list"], ["runs", "show"], ["runs"], ["stats", "paired"], ["stats", "power"],
                        ["frontier"], ["variants", "show"], ["study", "show"]]),
       _argv(RUNS_OPTS + ["--delta", "--discordance", "--alpha", "--resamples", "--seed", "--json", "-m"], junk))
def test_read_only_command_arguments(cli_home, monkeypatch, cmd, argv):
    """Commands that only read: on a real small registry, with the tiny checkpoint as the default model."""
    env = {"MBQ_MODEL": str(cli_home / "tiny-model"), "MBQ_DB": str(cli_home / "r.db"),
           "MBQ_BUDGETS": str(cli_home / "budgets.toml")}
    _invoke_ok([*cmd, *argv], env, cli_home, monkeypatch)


coords = st.one_of(junk, st.tuples(st.one_of(st.floats(-10, 80), st.sampled_from([math.nan, math.inf])),
                                   st.floats(-10, 80)).map(lambda p: f"{p[0]},{p[1]}"))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(_argv(["--start", "--goal", "--layout", "--img-size", "--bogus"], coords))
def test_env_render_arguments(cli_home, monkeypatch, argv):
    _invoke_ok(["env", "render", *argv, "--out", str(cli_home / "fuzz.png")], {}, cli_home, monkeypatch)


# ----------------------------------------------------------------------------------------------------
# every command: random bad input, unwritable output paths, early interrupts
# ----------------------------------------------------------------------------------------------------


def _registry_bytes(d) -> dict[str, str]:
    """The registry database file byte for byte, as it lies on disk (nothing is checkpointed first: a
    command that wrote leaves its writes folded into the file when it closes the registry)."""
    from helpers.fault_common import file_digest

    db = d / "r.db"
    return {db.name: file_digest(db)} if db.exists() else {}


def _open_registry_files(d) -> list[str]:
    """Files of the registry `d/r.db` (the database, its -wal and -shm) this process still has open."""
    import os

    fd_dir = "/proc/self/fd"
    if not os.path.isdir(fd_dir):  # not Linux: nothing to look at
        return []
    out = []
    for fd in os.listdir(fd_dir):
        try:
            target = os.readlink(os.path.join(fd_dir, fd))
        except OSError:
            continue
        if target.startswith(str(d / "r.db")):
            out.append(target)
    return sorted(out)


def _strict(argv, env, cwd, monkeypatch):
    """Exit 0, or exit 1 with exactly one `error:` line, nothing before it on stdout, and no traceback;
    when refused, the registry is unchanged byte for byte."""
    before = _registry_bytes(cwd)
    monkeypatch.chdir(cwd)
    r = runner.invoke(app, argv, env=env)
    assert r.exit_code in (0, 1), (argv, r.exit_code, r.output)  # 130 (or 2) nowhere
    assert isinstance(r.exception, (SystemExit, type(None))), f"{argv}: unhandled {type(r.exception).__name__}: {r.exception}"
    assert "Traceback" not in r.output
    # every command closes the registries it opened (a lingering connection would leave a later,
    # refused command to fold this one's writes into the file)
    assert _open_registry_files(cwd) == [], f"{argv}: left the registry open"
    if r.exit_code == 1:
        err = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(err) == 1 and err[0].startswith("error: "), (argv, r.stderr)
        assert _registry_bytes(cwd) == before, f"{argv}: refused, but the registry changed"
    return r


def _leaf_commands():
    """(path, option names) of every leaf command of the CLI, walked from the click tree."""
    import typer.main

    out = []

    def walk(cmd, path):
        subs = getattr(cmd, "commands", None)
        if subs:
            if getattr(cmd, "invoke_without_command", False) and path:
                out.append((path, [o for p in cmd.params for o in p.opts if o.startswith("-")]))
            for name, sub in subs.items():
                walk(sub, [*path, name])
        else:
            out.append((path, [o for p in cmd.params for o in p.opts if o.startswith("-")]))

    walk(typer.main.get_command(app), [])
    return out


# Long work when the arguments happen to be valid (training, benchmarks, datasets, whole studies,
# planning): driven with bad input by the tests above and in tests/test_bad_input.py instead.
SLOW = {("train",), ("bench",), ("data", "wall"), ("data", "pusht"), ("study", "run"), ("import", "dinowm"), ("plan",),
        ("sensitivity",), ("allocate",), ("models", "inspect")}
LEAVES = [(p, opts) for p, opts in _leaf_commands() if tuple(p) not in SLOW]

# Slow commands fuzzed with bad input only: random options as for the others, then one of these last
# (the last occurrence of an option wins), each refused whatever came before it and before any long work.
REFUSING = {
    ("sensitivity",): [["--bits", "1"], ["--bits", "x"], ["--bits", ","], ["--budget", "nope"], ["--model", "nope"],
                       ["--metric", "bogus"], ["--out", "/proc/nope"], ["--problems", "0"], ["--samples", "3"],
                       ["--calib-episodes", "0"], ["--bogus"]],
    ("allocate",): [["--widths", "1"], ["--widths", "x"], ["--budget", "nope"], ["--model", "nope"],
                    ["--name", "a b"], ["--objective", "bogus"], ["--units", "bogus"], ["--out", "/proc/nope"],
                    ["--problems", "0"], ["--frontier", "1"], ["--bogus"]],
    ("models", "inspect"): [["--episodes", "1"], ["--steps", "0"], ["--figure", "/proc/nope/f.png"],
                            ["--figure", "f.svg"], ["--bogus"]],
    ("data", "pusht"): [["-n", "0"], ["-T", "0"], ["--img-size", "4"], ["--scripted-share", "2"],
                        ["--out", "/proc/nope/p.safetensors"], ["--seed", "-1"], ["--bogus"]],
}


def test_the_fuzzed_commands_cover_the_cli():
    paths = {tuple(p) for p, _ in _leaf_commands()}
    assert {("runs", "list"), ("runs", "show"), ("goals",), ("goals", "show"), ("variants", "list"),
            ("variants", "show"), ("export", "episodes"), ("report",), ("frontier",), ("quantize",)} <= paths
    assert len(LEAVES) >= len(paths) - len(SLOW)


@st.composite
def command_lines(draw):
    path, opts = draw(st.sampled_from(LEAVES))
    pairs = draw(st.lists(st.tuples(st.sampled_from([*opts, "--bogus"] if opts else ["--bogus"]), junk), max_size=4))
    extra = draw(st.lists(junk, max_size=2))
    return [*path, *(x for kv in pairs for x in kv if x != "--help"), *extra]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(command_lines())
def test_every_command_with_random_bad_input(cli_home, monkeypatch, argv):
    env = {"MBQ_MODEL": str(cli_home / "tiny-model"), "MBQ_DB": str(cli_home / "r.db"),
           "MBQ_BUDGETS": str(cli_home / "budgets.toml")}
    _strict(argv, env, cli_home, monkeypatch)


@st.composite
def refused_slow_lines(draw):
    path = draw(st.sampled_from(sorted(REFUSING)))
    opts = next(o for p, o in _leaf_commands() if tuple(p) == path)
    # never --db: the refusal must be judged on the fuzzed registry
    pairs = draw(st.lists(st.tuples(st.sampled_from([o for o in opts if o != "--db"]), junk), max_size=3))
    last = draw(st.sampled_from(REFUSING[path]))
    return [*path, *(x for kv in pairs for x in kv if x != "--help"), *last]


def test_the_slow_commands_are_fuzzed_with_bad_input():
    assert set(REFUSING) == SLOW & {tuple(p) for p, _ in _leaf_commands()} - {
        ("train",), ("bench",), ("data", "wall"), ("study", "run"), ("import", "dinowm"), ("plan",)}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(refused_slow_lines())
def test_slow_commands_with_bad_input_are_refused(cli_home, monkeypatch, argv):
    """sensitivity, allocate, models inspect and data pusht: refused (exit 1, one line), registry untouched."""
    env = {"MBQ_MODEL": str(cli_home / "tiny-model"), "MBQ_DB": str(cli_home / "r.db"),
           "MBQ_BUDGETS": str(cli_home / "budgets.toml")}
    r = _strict(argv, env, cli_home, monkeypatch)
    assert r.exit_code == 1, (argv, r.output)


def _unwritable_paths():
    paths = ["/proc/nope", "/proc/nope/deeper", "/dev/null/x", "/dev/null/x/y"]
    return st.sampled_from(paths)


WRITERS = [
    lambda p: ["report", "--markdown", "--out", p],
    lambda p: ["report", "--latex", "--out", p],
    lambda p: ["frontier", "--out", p],
    lambda p: ["quantize", "e6p4", "--out", p],
    lambda p: ["quantize", "fp32", "--db", f"{p}/mbq.db"],  # the default artifact folder beside that registry
    lambda p: ["env", "render", "--start", "10,10", "--goal", "50,10", "--out", f"{p}/w.png"],
    lambda p: ["export", "episodes", "--out", f"{p}/e.csv"],
    lambda p: ["export", "episodes", "-f", "jsonl", "--out", p],
    lambda p: ["train", "--preset", "tiny", "--out", p],
    lambda p: ["data", "wall", "-n", "2", "--out", f"{p}/d.safetensors"],
    lambda p: ["study", "run", "demo", "--out", p],
]


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.sampled_from(range(len(WRITERS))), _unwritable_paths())
def test_unwritable_output_paths_are_refused_before_any_work(cli_home, monkeypatch, which, path):
    env = {"MBQ_MODEL": str(cli_home / "tiny-model"), "MBQ_DB": str(cli_home / "r.db"),
           "MBQ_BUDGETS": str(cli_home / "budgets.toml")}
    argv = WRITERS[which](path)
    r = _strict(argv, env, cli_home, monkeypatch)
    assert r.exit_code == 1, (argv, r.output)
    assert not r.stdout.strip(), f"{argv}: printed before the error: {r.stdout}"
    assert "cannot be written" in r.stderr or "not a folder" in r.stderr, r.stderr


def test_a_read_only_folder_is_refused_before_any_work(cli_home, tmp_path, monkeypatch):
    """report and quantize in a folder that cannot be written (its default outputs go there)."""
    import os

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):  # root ignores the mode bits; /proc stands in for a read-only folder
            ro = type(ro)("/proc")
        env = {"MBQ_MODEL": str(cli_home / "tiny-model"), "MBQ_DB": str(cli_home / "r.db"),
               "MBQ_BUDGETS": str(cli_home / "budgets.toml")}
        for argv in (["report", "--markdown"], ["report"], ["quantize", "e6p4", "--db", str(ro / "mbq.db")]):
            before = _registry_bytes(cli_home)
            monkeypatch.chdir(ro)
            r = runner.invoke(app, argv, env=env)
            err = [ln for ln in r.stderr.splitlines() if ln.strip()]
            assert r.exit_code == 1 and len(err) == 1 and "cannot be written" in err[0], (argv, r.output)
            assert not r.stdout.strip() and _registry_bytes(cli_home) == before
    finally:
        (tmp_path / "ro").chmod(0o755)


def test_a_ctrl_c_inside_a_command_is_one_line_and_exit_1(cli_home, monkeypatch):
    """typer turns a KeyboardInterrupt raised in a command into exit code 130 and no message; mbq's
    contract is one line and exit 1 (here the Ctrl-C lands while the goals are being drawn)."""
    import mbq.execute

    def pressed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(mbq.execute, "ensure_goals", pressed)
    r = _strict(["goals", "--seeds", "1", "-n", "1"], {"MBQ_DB": str(cli_home / "r.db")}, cli_home, monkeypatch)
    assert r.exit_code == 1 and "error: interrupted" in r.stderr


EARLY = [
    ["plan", "-b", "tiny", "-v", "fp32", "-v", "uniform_int4", "--seed", "1", "--seed", "2", "-n", "2"],
    ["goals", "--seeds", "2", "-n", "3000"],
    ["quantize", "e6p4"],
    ["report", "--markdown", "--resamples", "200"],
    ["runs", "list"],
    ["export", "episodes"],
]


@settings(max_examples=int(__import__("os").environ.get("MBQ_EARLY_EXAMPLES", "6")), deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.sampled_from(range(len(EARLY))), st.floats(0.3, 2.5))
def test_an_early_ctrl_c_is_one_line_and_exit_1(cli_home, tmp_path_factory, which, delay):
    """A real process and a real SIGINT in its first seconds (start-up, imports, model loading):
    exit 1 with the documented line, or 0 if it had finished; never 130, never a traceback."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from helpers.fault_common import copy_registry

    d = tmp_path_factory.mktemp("early")
    copy_registry(cli_home / "r.db", d / "r.db")
    env = dict(os.environ, MBQ_MODEL=str(cli_home / "tiny-model"), MBQ_DB=str(d / "r.db"),
               MBQ_BUDGETS=str(cli_home / "budgets.toml"), OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-m", "mbq", *EARLY[which]], cwd=d, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    try:
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    # Before the first statement of mbq.entry has installed mbq's handler (interpreter start-up, site,
    # the console script's first lines: tens of milliseconds, more under load) Python's own Ctrl-C
    # handling applies; any traceback that passes through mbq.entry is mbq's and fails the test.
    before_mbq = "Fatal Python error: init_import_site" in err or (
        "Traceback" in err and not re.search(r'mbq[/\\]entry\.py"', err))
    assume(not before_mbq)
    assert p.returncode in (0, 1), (EARLY[which], delay, p.returncode, err)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    if p.returncode == 1:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: interrupted"), err
