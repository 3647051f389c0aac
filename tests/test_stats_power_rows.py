"""Power in every row: `mbq stats paired` prints the power each row's pairs had, and says so under 80 %."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.stats.power import sign_test_power

DATA = Path(__file__).resolve().parent / "data" / "original"
EPISODES = DATA / "dino-mbquant_episode_outcomes_transition_run_v2.csv"
runner = CliRunner()


@pytest.fixture(scope="module")
def db(tmp_path_factory) -> Path:
    db = tmp_path_factory.mktemp("reg") / "mbq.db"
    r = runner.invoke(app, ["import", "outcomes", str(EPISODES), "--db", str(db)])
    assert r.exit_code == 0, r.output
    return db


def test_paired_prints_power_per_row_and_words_when_low(db):
    r = runner.invoke(app, ["stats", "paired", "mixed_int4", "uniform_int4", "--resamples", "200", "--db", str(db)],
                      env={"COLUMNS": "250"})
    assert r.exit_code == 0, r.output
    # bA: 30 pairs, bB: 20 pairs, pooled 50 at the default 0.2 difference, discordance 0.25
    assert f"{sign_test_power(30, 0.2, 0.25):.0%} (low)" in r.output
    assert "underpowered: 30 pairs had" in r.output and "underpowered: 20 pairs had" in r.output
    assert "underpowered: 50 pairs" not in r.output  # 50 pairs reach 80 %
    assert "default" in r.output


def test_paired_power_for_a_declared_difference_in_json(db):
    r = runner.invoke(app, ["stats", "paired", "mixed_int4", "uniform_int4", "--resamples", "200", "--json",
                            "--delta", "0.3", "--discordance", "0.4", "--db", str(db)])
    assert r.exit_code == 0, r.output
    rows = {x["budget"]: x for x in json.loads(r.output)["power"]}
    assert rows["bA"]["power"] == pytest.approx(sign_test_power(30, 0.3, 0.4)) and rows["bA"]["declared"]
    assert rows["bA"]["adequate"] == (rows["bA"]["power"] >= 0.8)


def test_paired_delta_needs_discordance(db):
    r = runner.invoke(app, ["stats", "paired", "mixed_int4", "uniform_int4", "--delta", "0.3", "--db", str(db)])
    assert r.exit_code == 1 and "together" in r.output


def test_report_marks_declared_rows_and_the_rest_exploratory():
    import helpers.report_synth as S
    from mbq.report.build import _paired_table
    from mbq.report.data import ReportData, ReportInputs

    d = ReportData(ReportInputs(episodes=S.episodes(n_episodes=4), variants=S.variant_infos(), n_resamples=50,
                                comparisons=[("ret50_tail", "ret50_head"), ("mixed_int4", "uniform_int4")]))
    t = _paired_table(d)
    marks = {(r[1], r[2]): r[-1] for r in t.rows}
    # a declared pair that is also a default comparison is marked declared, the other defaults exploratory
    assert marks[("mixed_int4", "uniform_int4")] == "declared" and marks[("ret50_tail", "ret50_head")] == "declared"
    assert {m for k, m in marks.items() if k not in {("mixed_int4", "uniform_int4"), ("ret50_tail", "ret50_head")}} \
        == {"exploratory"}
    assert t.columns[-2:] == ["Power", "Question"] and all(isinstance(r[-2], str) and "%" in r[-2] for r in t.rows)
