"""Pareto flags on hand-made point sets, and the frontier points built from records."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mbq.report.frontier import frontier_order, pareto_flags


def test_simple_frontier():
    # (size, success): the middle point is bigger and worse than the first, so dominated
    assert pareto_flags([10, 20, 30], [0.5, 0.4, 0.9]) == [True, False, True]


def test_bigger_and_better_points_are_all_on_the_frontier():
    assert pareto_flags([1, 2, 3, 4], [0.1, 0.2, 0.3, 0.4]) == [True, True, True, True]


def test_smallest_and_best_dominates_everything():
    assert pareto_flags([5, 1, 3], [0.2, 0.9, 0.5]) == [False, True, False]


def test_identical_points_do_not_dominate_each_other():
    assert pareto_flags([2, 2, 3], [0.5, 0.5, 0.4]) == [True, True, False]


def test_ties_in_one_coordinate():
    # same size: only the more successful one survives; same success: only the smaller one
    assert pareto_flags([4, 4], [0.3, 0.6]) == [False, True]
    assert pareto_flags([4, 6], [0.6, 0.6]) == [True, False]


def test_points_without_size_are_never_flagged_and_dominate_nothing():
    assert pareto_flags([None, 10, float("nan")], [1.0, 0.2, 1.0]) == [False, True, False]


def test_length_mismatch_is_an_error():
    with pytest.raises(ValueError):
        pareto_flags([1, 2], [0.5])


def test_frontier_order_joins_flagged_points_by_size():
    sizes, scores = [30, 10, 20, 15], [0.9, 0.5, 0.4, 0.7]
    flags = pareto_flags(sizes, scores)
    assert flags == [True, True, False, True]
    assert frontier_order(sizes, scores, flags) == [1, 3, 0]


def _dominates(a, b):
    return a[0] <= b[0] and a[1] >= b[1] and (a[0] < b[0] or a[1] > b[1])


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 12), st.integers(0, 10)), min_size=1, max_size=14))
def test_flags_match_the_definition(points):
    sizes = [float(s) for s, _ in points]
    scores = [y / 10 for _, y in points]
    flags = pareto_flags(sizes, scores)
    pts = list(zip(sizes, scores))
    for i, f in enumerate(flags):
        dominated = any(_dominates(pts[j], pts[i]) for j in range(len(pts)) if j != i)
        assert f == (not dominated)
    # the frontier is never empty and every dominated point is dominated by a frontier point
    assert any(flags)
    for i, f in enumerate(flags):
        if not f:
            assert any(flags[j] and _dominates(pts[j], pts[i]) for j in range(len(pts)))
    # along the frontier (by size) success strictly rises, or ties repeat an identical point
    front = [pts[i] for i in frontier_order(sizes, scores, flags)]
    for (s0, y0), (s1, y1) in zip(front, front[1:]):
        assert (s0, y0) == (s1, y1) or (s1 > s0 and y1 > y0)


def test_points_from_records_use_stats_run_level_ci():
    import helpers.report_synth as S

    from mbq.report.data import ReportData, ReportInputs
    from mbq.stats import run_level_summary, runs_from_episodes

    eps = S.episodes(n_episodes=4)
    d = ReportData(ReportInputs(episodes=eps, variants=S.variant_infos()))
    pts = {(p.variant, p.budget): p for p in d.points}
    ref = {(r.variant, r.budget): r for r in run_level_summary(runs_from_episodes(eps))}
    assert set(pts) == set(ref)
    for k, r in ref.items():
        p = pts[k]
        assert (p.success, p.ci_low, p.ci_high, p.n_seeds) == (r.mean, r.ci_low, r.ci_high, r.n_seeds)
    # Pareto flags are computed within each budget
    for b in ("bA", "bB"):
        here = [p for p in d.points if p.budget == b]
        assert [p.pareto for p in here] == pareto_flags([p.size_mib for p in here], [p.success for p in here])
    fp = pts[("fp32", "bA")]
    assert math.isclose(fp.size_mib, 143.2) and fp.disk_mib is not None
