"""Budgets: built-ins, validation, content hash, TOML loading and its error messages."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mbq.errors import ConfigError, UnknownNameError
from mbq.plan import BUILTIN_BUDGETS, Budget, get_budget, load_budgets, parse_budgets

PINNED_BA = "d050a6a6860f9454f550780ba2e0290be4bec664e1372ed8524db599784df323"


def test_builtins_match_the_protocol():
    want = {"bA": (9, 2, 2), "bB": (12, 3, 3), "bB_light": (12, 2, 2), "dinowm": (5, 10, 10)}
    rules = {"": ("iteration_end", "batch"), "_nooracle": ("iteration_end", "none"), "_anystep": ("any_step", "episode")}
    pusht = {"pusht": (5, 30, 10, 300, 30), "pusht_study": (5, 10, 6, 100, 10)}
    assert set(BUILTIN_BUDGETS) == {n + s for n in want for s in rules} | set(pusht)
    for name, (h, opt, it, samples, topk) in pusht.items():
        b = get_budget(name)
        assert (b.goal_H, b.opt_steps, b.max_iter, b.samples, b.topk) == (h, opt, it, samples, topk)
        assert (b.var_scale, b.alpha, b.frameskip, b.rules) == (1.0, 1.0, 5, "iteration_end/batch")
    for name, (h, opt, it) in want.items():
        for suffix, (sa, orc) in rules.items():
            b = get_budget(name + suffix)
            assert (b.name, b.goal_H, b.opt_steps, b.max_iter) == (name + suffix, h, opt, it)
            assert (b.samples, b.topk, b.var_scale, b.alpha, b.frameskip) == (300, 30, 1.0, 1.0, 5)
            assert (b.success_at, b.oracle_stop, b.rules) == (sa, orc, f"{sa}/{orc}")
    assert len({b.content_hash for b in BUILTIN_BUDGETS.values()}) == 14


def test_user_budgets_default_to_iteration_end_without_oracle():
    b = Budget("u", goal_H=1, opt_steps=1, max_iter=1)
    assert (b.success_at, b.oracle_stop) == ("iteration_end", "none")


def test_hash_version_2_is_pinned_and_later_fields_at_their_default_leave_it_alone(monkeypatch):
    import mbq.plan.budgets as budgets

    b = get_budget("bA")
    # pinned: changing the hash payload would silently split every stored budget from its runs
    assert b.content_hash == PINNED_BA
    before = {n: x.content_hash for n, x in BUILTIN_BUDGETS.items()}
    # a setting added later, held at its default, is left out of the payload
    monkeypatch.setattr(budgets, "_ADDED_LATER", {"future_knob": 0})
    assert budgets.settings_hash({**b.settings(), "future_knob": 0}) == before["bA"]
    assert budgets.settings_hash({**b.settings(), "future_knob": 1}) != before["bA"]


def test_legacy_settings_map_the_old_bool_to_any_step():
    from mbq.plan import legacy_settings, rules_of

    old = {"goal_H": 9, "opt_steps": 2, "max_iter": 2, "samples": 300, "topk": 30, "var_scale": 1.0, "alpha": 1.0,
           "oracle_stop": True, "frameskip": 5}
    new = legacy_settings(old)
    assert (new["success_at"], new["oracle_stop"]) == ("any_step", "episode")
    assert Budget("x", **new).content_hash == get_budget("bA_anystep").content_hash
    assert rules_of({**old, "oracle_stop": False}) == "any_step/none"
    assert legacy_settings(get_budget("bA").settings()) == get_budget("bA").settings()
    assert rules_of(get_budget("bA").settings()) == "iteration_end/batch"


def test_content_hash_ignores_the_name_and_int_vs_float():
    a = Budget("one", goal_H=3, opt_steps=2, max_iter=1, var_scale=1)
    b = Budget("two", goal_H=3, opt_steps=2, max_iter=1, var_scale=1.0)
    assert a.content_hash == b.content_hash and len(a.content_hash) == 64
    assert Budget("one", goal_H=3, opt_steps=2, max_iter=2).content_hash != a.content_hash
    assert Budget("one", goal_H=3, opt_steps=2, max_iter=1, oracle_stop="batch").content_hash != a.content_hash
    assert Budget("one", goal_H=3, opt_steps=2, max_iter=1, success_at="any_step").content_hash != a.content_hash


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
        (dict(oracle_stop=1), "oracle_stop must be one of none, batch, episode"),
        (dict(oracle_stop=True), "the old `true` meant"),
        (dict(oracle_stop="all"), "oracle_stop must be one of"),
        (dict(success_at="end"), "success_at must be one of iteration_end, any_step"),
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
        "[budgets.noisy]\ngoal_H = 3\nopt_steps = 2\nmax_iter = 2\nvar_scale = 2\noracle_stop = \"episode\"\n"
    )
    got = load_budgets(p)
    assert list(got) == ["tiny", "noisy"]
    assert got["tiny"] == Budget("tiny", goal_H=2, opt_steps=1, max_iter=1, samples=16, topk=4)
    assert got["noisy"].var_scale == 2.0 and got["noisy"].oracle_stop == "episode"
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
    assert ei.value.valid == [*BUILTIN_BUDGETS, "mine"] and ei.value.valid[:4] == ["bA", "bB", "bB_light", "dinowm"]
    assert "bA, bB, bB_light, dinowm, bA_nooracle" in str(ei.value) and "dinowm_anystep, pusht, pusht_study, mine" in str(ei.value)


def test_user_budget_may_not_redefine_a_builtin():
    fake = {"bA": Budget("bA", goal_H=1, opt_steps=1, max_iter=1)}
    with pytest.raises(ConfigError, match="redefines the built-in"):
        get_budget("bA", extra=fake)
    same = {"bA": Budget("bA", goal_H=9, opt_steps=2, max_iter=2, oracle_stop="batch")}
    assert get_budget("bA", extra=same) == BUILTIN_BUDGETS["bA"]
    with pytest.raises(ConfigError, match="redefines the built-in"):  # the same numbers under other rules
        get_budget("bA", extra={"bA": Budget("bA", goal_H=9, opt_steps=2, max_iter=2)})


def test_core_import_stays_lean_and_hash_is_stable_across_processes():
    code = (
        "import sys, mbq.plan\n"
        "bad = [m for m in ('typer', 'rich', 'sqlmodel', 'sqlalchemy', 'matplotlib', 'mbq.db') if m in sys.modules]\n"
        "print(','.join(bad) or 'clean', mbq.plan.get_budget('bA').content_hash)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["clean", get_budget("bA").content_hash]
