"""Statistics never pool episodes judged under different rules (success_at / oracle_stop)."""

from __future__ import annotations

import pytest

from mbq.errors import InputError
from mbq.records import EpisodeRecord, VariantInfo
from mbq.stats import compare_paired, matchups, mixed_rules, paired_units

A = VariantInfo("mixed_int4", "a" * 64, "mixed")
B = VariantInfo("uniform_int4", "b" * 64, "uniform")


def _eps(rules_of_budget):
    out = []
    for bud, rules in rules_of_budget.items():
        for v, ok in ((A, (1, 1, 0, 1)), (B, (0, 1, 0, 0))):
            for e, s in enumerate(ok):
                out.append(EpisodeRecord(v.name, v.content_hash, bud, 1, e, bool(s), 30.0, rules=rules))
    return out


def test_budgets_under_one_rule_set_are_pooled():
    eps = _eps({"bA": "iteration_end/batch", "bB": "iteration_end/batch"})
    comp = compare_paired(eps, A, B, n_resamples=200)
    assert comp.pooled is not None and comp.pooled.stats.n_units == 8
    assert [r.budget for r in matchups(eps, A, B).rows] == ["bA", "bB", "pooled"]
    assert mixed_rules(eps) is None


def test_budgets_under_different_rules_are_never_pooled():
    eps = _eps({"bA": "iteration_end/batch", "bA_anystep": "any_step/episode"})
    comp = compare_paired(eps, A, B, n_resamples=200)
    assert comp.pooled is None and [r.budget for r in comp.results] == ["bA", "bA_anystep"]
    assert [r.budget for r in matchups(eps, A, B).rows] == ["bA", "bA_anystep"]
    assert mixed_rules(eps) == {"bA": "iteration_end/batch", "bA_anystep": "any_step/episode"}
    with pytest.raises(InputError, match="different rules are not pooled"):
        paired_units(eps, A.content_hash, B.content_hash, None)
    # one budget alone is still compared
    assert compare_paired(eps, A, B, budgets=["bA"], pooled=False, n_resamples=200).per_budget[0].stats.n_units == 4
