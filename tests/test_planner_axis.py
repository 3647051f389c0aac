"""The report's planner axis: success per variant per planner, paired comparisons within a planner and the
interaction of a variant's drop with the planner (with its bootstrap interval, checked by simulation)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.report_synth import vhash
from mbq.records import EpisodeRecord, VariantInfo
from mbq.stats.interaction import drop_interaction

PROB = {("fp32", "cem"): 0.8, ("uniform_int4", "cem"): 0.6, ("fp32", "gd"): 0.6, ("uniform_int4", "gd"): 0.1,
        ("fp32", "mppi"): 0.8, ("uniform_int4", "mppi"): 0.6}
BUDGETS = {"bA": "cem", "gd_bA": "gd", "mppi_bA": "mppi"}


def _inputs(budgets=BUDGETS, n=40):
    from mbq.report.data import ReportInputs

    rng = np.random.default_rng(3)
    eps = []
    for b, planner in budgets.items():
        for name in ("fp32", "uniform_int4"):
            for s in (1, 2):
                for e in range(n // 2):
                    eps.append(EpisodeRecord(name, vhash(name), b, s, e, bool(rng.random() < PROB[(name, planner)]),
                                             20.0, rules="iteration_end/batch"))
    variants = [VariantInfo("fp32", vhash("fp32"), "full"),
                VariantInfo("uniform_int4", vhash("uniform_int4"), "uniform", encoder_bits=4, predictor_bits=4)]
    fields = {b: {"goal_H": 9, "success_at": "iteration_end", "oracle_stop": "batch",
                  **({} if p == "cem" else {"planner": p})} for b, p in budgets.items()}
    return ReportInputs(episodes=eps, variants=variants, provenance={"budgets": fields}, n_resamples=500)


def test_planner_table_and_interaction_from_records():
    from mbq.report.data import ReportData
    from mbq.report.planners import interaction_figure, interaction_table, planner_table

    d = ReportData(_inputs())
    t = planner_table(d)
    assert t.columns[1] == "cem (bA) success" and t.columns[4] == "gd (gd_bA) success"
    assert [r[0] for r in t.rows] == ["fp32", "uniform_int4"]
    rates = {(r[0], i): r[1 + 3 * i].value for r in t.rows for i in range(3)}
    assert rates[("fp32", 0)] > rates[("uniform_int4", 0)] and rates[("uniform_int4", 1)] < 0.3
    assert any("gd (gd_bA), paired against fp32" in n for n in t.notes)
    it = interaction_table(d)
    rows = {row[2]: row for row in it.rows}
    assert set(rows) == {"gd (gd_bA)", "mppi (mppi_bA)"} and all(r[1] == "cem (bA)" for r in rows.values())
    gd = rows["gd (gd_bA)"]
    # the drop under gd (0.5 in the making) exceeds the drop under cem (0.2): B - A > 0 with an interval
    assert gd[5].value == pytest.approx(gd[4].value - gd[3].value) and gd[5].value > 0
    assert gd[6].low <= gd[5].value <= gd[6].high and gd[8].value == 40
    fig = interaction_figure(d)
    assert len(fig.axes) == 2 and fig.axes[1].get_title() == "Interaction (40 pairs)"
    assert [t.get_text() for t in fig.axes[0].get_yticklabels()] == ["uniform_int4"]


def test_one_planner_leaves_the_axis_out_of_the_report(tmp_path):
    from mbq.report.build import build_report
    from mbq.report.data import ReportData
    from mbq.report.planners import NotApplicable, planner_table

    one = _inputs({"bA": "cem"})
    with pytest.raises(NotApplicable):
        planner_table(ReportData(one))
    res = build_report(one, tmp_path / "one", "markdown")
    assert "planners" not in dict(res.skipped) and "## Planners" not in res.main.read_text()
    res = build_report(_inputs(), tmp_path / "three", "markdown")
    text = res.main.read_text()
    assert "## Planners" in text and "figures/planner-interaction.png" in text
    assert (tmp_path / "three" / "figures" / "planner-interaction.png").stat().st_size > 0


def test_drop_interaction_by_hand_and_its_coverage_by_simulation():
    r = drop_interaction([1, 1, 0, 1], [0, 1, 0, 1], [1, 1, 1, 0], [0, 0, 1, 0], n_resamples=200)
    # drops A: 1,0,0,0 -> 0.25; B: 1,1,0,0 -> 0.5; d = 0,1,0,0
    assert (r.drop_a, r.drop_b, r.diff, r.n_nonzero, r.n_units) == (0.25, 0.5, 0.25, 1, 4)
    assert drop_interaction([], [], [], [], n_resamples=10).diff is None
    # coverage of the 95% interval: independent success probabilities per cell, 80 units; the true
    # interaction is (0.6 - 0.1) - (0.8 - 0.6) = 0.3
    rng = np.random.default_rng(11)
    probs, truth, hits, reps = (0.8, 0.6, 0.6, 0.1), 0.3, 0, 300
    for i in range(reps):
        ys = [(rng.random(80) < p).astype(int) for p in probs]
        res = drop_interaction(*ys, seed=i, n_resamples=400)
        hits += res.ci_low <= truth <= res.ci_high
    assert 0.90 <= hits / reps <= 0.985, hits / reps
