"""Declared comparisons of a study file: parsing, the design (pairs needed, looks) and `mbq study show`."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.errors import ConfigError
from mbq.stats.power import required_units, row_power, sign_test_power
from mbq.study.design import plan_comparisons, study_hash
from mbq.study.runner import StudyCell
from mbq.study.spec import parse_study
from helpers.study_tiny import TINY_STUDY, make_tiny_study

DESIGNED = TINY_STUDY.replace('[[comparison]]\na = "mixed_int4"\nb = "uniform_int4"\n', """[[comparison]]
a = "mixed_int4"
b = "uniform_int4"
budget = "t1"
delta = 0.2
discordance = 0.25
alpha = 0.05
power = 0.8
looks = [2, 4, 6]
""")


def test_a_designed_comparison_is_parsed():
    (c,) = parse_study(DESIGNED).comparisons
    assert (c.a, c.b, c.budget, c.delta, c.discordance, c.looks, c.designed) == (
        "mixed_int4", "uniform_int4", "t1", 0.2, 0.25, (2, 4, 6), True)
    (plain,) = parse_study(TINY_STUDY).comparisons
    assert not plain.designed and plain.budget is None


@pytest.mark.parametrize("extra, match", [
    ("delta = 0.2\n", "together"),
    ("delta = 0.3\ndiscordance = 0.2\n", "cannot exceed"),
    ("looks = [4, 2]\n", "increase"),
    ("looks = [2, 8]\nmax_pairs = 6\n", "beyond max_pairs"),
    ('budget = "nope"\n', "not a budget"),
    ("alpha = 1.5\n", "alpha"),
    ("colour = 1\n", "unknown key"),
])
def test_bad_declarations_are_config_errors(extra, match):
    text = TINY_STUDY.replace('b = "uniform_int4"\n', 'b = "uniform_int4"\n' + extra)
    with pytest.raises(ConfigError, match=match):
        parse_study(text)


def _cells():
    out = []
    for h in ("hm", "hu"):
        for s in (1, 2):
            out.append(StudyCell(h, h, "t1", s, 2, ("f",), (h,)))
    return out


def test_plan_gives_pairs_needed_power_and_looks():
    spec = parse_study(DESIGNED)
    (p,) = plan_comparisons(spec, _cells(), {"mixed_int4": "hm", "uniform_int4": "hu", "fp32": "hf",
                                            "ret0_tail": "hu", "ret100_tail": "hm"})
    assert p.seeds == (1, 2) and p.pairs_planned == 4
    assert p.pairs_needed == required_units(0.2, 0.25).n_units
    assert p.power_planned == pytest.approx(sign_test_power(4, 0.2, 0.25))
    assert p.looks == (2, 4, 6) and p.cap == 6 and p.episodes_at(3) == 3


def test_looks_must_be_whole_episodes_per_seed():
    spec = parse_study(DESIGNED.replace("looks = [2, 4, 6]", "looks = [3, 6]"))
    with pytest.raises(ConfigError, match="multiples of 2"):
        plan_comparisons(spec, _cells(), {"mixed_int4": "hm", "uniform_int4": "hu"})


def test_default_looks_reach_the_pairs_needed():
    spec = parse_study(DESIGNED.replace("looks = [2, 4, 6]\n", ""))
    (p,) = plan_comparisons(spec, _cells(), {"mixed_int4": "hm", "uniform_int4": "hu"})
    assert len(p.looks) == 4 and p.looks[-1] >= p.pairs_needed and all(n % 2 == 0 for n in p.looks)


def test_row_power_says_when_under_80_percent():
    low, high = row_power(30), row_power(200)
    assert low.power == pytest.approx(sign_test_power(30, 0.2, 0.25)) and not low.declared
    assert "underpowered" in low.words() and "30 pairs" in low.words()
    assert high.words() == "" and high.adequate
    assert row_power(30, 0.1, 0.2).declared


def test_study_hash_is_of_the_text():
    assert study_hash("a") != study_hash("b") and len(study_hash("a")) == 64


def test_show_prints_each_declared_comparison_with_pairs_needed(tmp_path):
    path = make_tiny_study(tmp_path / "s", DESIGNED)
    r = CliRunner().invoke(app, ["study", "show", str(path), "--db", str(tmp_path / "r.db")])
    assert r.exit_code == 0, r.output
    assert "declared comparisons" in r.output and "mixed_int4 vs uniform_int4 @ t1" in r.output
    assert str(required_units(0.2, 0.25).n_units) in r.output and "under 80 %" in r.output
