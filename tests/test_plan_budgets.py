"""Budgets: built-ins, validation, content hash, TOML loading and its error messages."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mbq.errors import ConfigError, UnknownNameError
from mbq.plan import BUILTIN_BUDGETS, Budget, get_budget, load_budgets, parse_budgets


def test_builtins_match_the_protocol():
    want = {"bA": (9, 2, 2), "bB": (12, 3, 3), "bB_light": (12, 2, 2), "dinowm": (5, 10, 10), "pusht": (5, 30, 10),
            "pusht_study": (5, 10, 6)}
    assert set(BUILTIN_BUDGETS) == set(want)
    for name, (h, opt, it) in want.items():
        b = get_budget(name)
        assert (b.name, b.goal_H, b.opt_steps, b.max_iter) == (name, h, opt, it)
        samples, topk = (100, 10) if name == "pusht_study" else (300, 30)
        assert (b.samples, b.topk, b.var_scale, b.alpha, b.oracle_stop, b.frameskip) == (samples, topk, 1.0, 1.0, True, 5)
    assert len({b.content_hash for b in BUILTIN_BUDGETS.values()}) == 6


def test_content_hash_ignores_the_name_and_int_vs_float():
    a = Budget("one", goal_H=3, opt_steps=2, max_iter=1, var_scale=1)
    b = Budget("two", goal_H=3, opt_steps=2, max_iter=1, var_scale=1.0)
    assert a.content_hash == b.content_hash and len(a.content_hash) == 64
    assert Budget("one", goal_H=3, opt_steps=2, max_iter=2).content_hash != a.content_hash
    assert Budget("one", goal_H=3, opt_steps=2, max_iter=1, oracle_stop=False).content_hash != a.content_hash


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(goal_H=0), "goal_H must be in"),
        (dict(goal_H=2.5), "goal_H must be an integer"),
        (dict(samples=True), "samples must be an integer"),
        (dict(samples=10, topk=11), "must not exceed samples"),
        (dict(topk=1), "topk must be >= 2"),
        (dict(var_scale=0.0), "var_scale must be > 0"),
        (dict(alpha=-1.0), "alpha must be >= 0"),
        (dict(alpha=float("nan")), "alpha must be finite"),
        (dict(oracle_stop=1), "oracle_stop must be true or false"),
    ],
)
def test_invalid_budgets_raise_config_error(kw, msg):
    base = dict(goal_H=2, opt_steps=1, max_iter=1)
    base.update(kw)
    with pytest.raises(ConfigError, match=msg):
        Budget("x", **base)


def test_bad_name():
    with pytest.raises(ConfigError, match="budget name"):
        Budget("no spaces", goal_H=1, opt_steps=1, max_iter=1)


def test_load_budgets_from_toml(tmp_path):
    p = tmp_path / "b.toml"
    p.write_text(
        "[budgets.tiny]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 16\ntopk = 4\n\n"
        "[budgets.noisy]\ngoal_H = 3\nopt_steps = 2\nmax_iter = 2\nvar_scale = 2\noracle_stop = false\n"
    )
    got = load_budgets(p)
    assert list(got) == ["tiny", "noisy"]
    assert got["tiny"] == Budget("tiny", goal_H=2, opt_steps=1, max_iter=1, samples=16, topk=4)
    assert got["noisy"].var_scale == 2.0 and got["noisy"].oracle_stop is False
    assert get_budget("tiny", extra=got) is got["tiny"]
    # top-level tables work too
    assert parse_budgets("[t]\ngoal_H = 1\nopt_steps = 1\nmax_iter = 1\n")["t"].goal_H == 1


def test_toml_syntax_error_names_the_line(tmp_path):
    p = tmp_path / "b.toml"
    p.write_text("[budgets.a]\ngoal_H = 2\nopt_steps = = 1\n")
    with pytest.raises(ConfigError, match=r"b\.toml: malformed budget file: .*line 3"):
        load_budgets(p)


def test_unknown_key_names_the_table_line_and_valid_keys():
    text = "[budgets.a]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\n\n[budgets.b]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsampels = 3\n"
    with pytest.raises(ConfigError, match=r"f\.toml:6: \[budgets\.b\]: unknown key\(s\) sampels; valid: goal_H"):
        parse_budgets(text, source="f.toml")


def test_missing_and_invalid_values_in_toml():
    with pytest.raises(ConfigError, match=r"\[budgets\.a\]: missing required key\(s\) max_iter"):
        parse_budgets("[budgets.a]\ngoal_H = 2\nopt_steps = 1\n")
    with pytest.raises(ConfigError, match=r"\[budgets\.a\]: topk \(40\) must not exceed samples \(30\)"):
        parse_budgets("[budgets.a]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 30\ntopk = 40\n")
    with pytest.raises(ConfigError, match="no budgets defined"):
        parse_budgets("")
    with pytest.raises(ConfigError, match="outside a budget table"):
        parse_budgets("goal_H = 3\n")


def test_unreadable_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read budget file"):
        load_budgets(tmp_path / "missing.toml")


def test_unknown_budget_lists_valid_names():
    with pytest.raises(UnknownNameError) as ei:
        get_budget("bC", extra={"mine": Budget("mine", goal_H=1, opt_steps=1, max_iter=1)})
    assert ei.value.valid == ["bA", "bB", "bB_light", "dinowm", "pusht", "pusht_study", "mine"]
    assert "bA, bB, bB_light, dinowm, pusht, pusht_study, mine" in str(ei.value)


def test_user_budget_may_not_redefine_a_builtin():
    fake = {"bA": Budget("bA", goal_H=1, opt_steps=1, max_iter=1)}
    with pytest.raises(ConfigError, match="redefines the built-in"):
        get_budget("bA", extra=fake)
    same = {"bA": Budget("bA", goal_H=9, opt_steps=2, max_iter=2)}
    assert get_budget("bA", extra=same) == BUILTIN_BUDGETS["bA"]


def test_core_import_stays_lean_and_hash_is_stable_across_processes():
    code = (
        "import sys, mbq.plan\n"
        "bad = [m for m in ('typer', 'rich', 'sqlmodel', 'sqlalchemy', 'matplotlib', 'mbq.db') if m in sys.modules]\n"
        "print(','.join(bad) or 'clean', mbq.plan.get_budget('bA').content_hash)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["clean", get_budget("bA").content_hash]
