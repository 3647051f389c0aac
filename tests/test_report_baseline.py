"""The report leads with every variant against fp32 (issue 34): its first table and figure, Holm p in the
forest plots, and the episodes-needed table computed from those pairs."""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

import helpers.report_synth as S
from mbq.cli import app
from mbq.report import build as B
from mbq.report.data import ReportData, ReportInputs
from mbq.stats.multiple import holm

runner = CliRunner()
THREE = ("fp32", "uniform_int4", "mixed_int4")


@pytest.fixture(scope="module")
def three_db(tmp_path_factory):
    """A real registry with fp32, uniform_int4 and mixed_int4 planned on the same goals (as `mbq plan` stores)."""
    return S.own_registry(tmp_path_factory.mktemp("three") / "mbq.db", n_episodes=8, names=set(THREE))


def _first_table(md: str) -> list[list[str]]:
    lines = md.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip("|").split("|")])
    return rows


def test_report_opens_with_every_variant_against_fp32(three_db, tmp_path):
    r = runner.invoke(app, ["report", "--out", str(tmp_path / "rep"), "--resamples", "100", "--db", str(three_db)])
    assert r.exit_code == 0, r.output
    md = (tmp_path / "rep" / "report.md").read_text()
    first_section = re.search(r"^## (.+)$", md, re.M).group(1)
    assert first_section == "Against the baseline"
    rows = _first_table(md)
    assert rows[0][:2] == ["Budget", "Variant"] and "fp32" in rows[0][4]
    body = rows[2:]
    # both quantized variants against fp32 at each budget with results, the variant column never fp32
    assert {(row[0], row[1].replace("\\", "")) for row in body} == {(b, v) for b in ("bA", "bB")
                                                                    for v in ("uniform_int4", "mixed_int4")}
    # the first figure is the baseline forest plot, before the frontier
    figs = re.findall(r"!\[([^\]]+)\]", md)
    assert figs[0] == "baseline-forest"
    # the mixed vs uniform comparison is still in the paired-effects table, after the baseline one
    assert md.index("## Against the baseline") < md.index("## Paired effects")
    assert "episodes-needed" not in dict(_skipped(r.output))


def _skipped(output: str):
    return [(m.group(1), m.group(2)) for m in re.finditer(r"skipped (\S+): (.*)", output)]


def test_baseline_rows_use_holm_over_their_own_family():
    d = ReportData(ReportInputs(episodes=S.episodes(n_episodes=8, names=set(THREE)),
                                variants=S.variant_infos(set(THREE)), n_resamples=100))
    rows = d.baseline()
    assert [(r.result.variant_a, r.result.variant_b) for r in rows if r.result.budget == "bA"] == [
        ("uniform_int4", "fp32"), ("mixed_int4", "fp32")]
    assert [r.p_holm for r in rows] == pytest.approx(holm([r.result.stats.p_sign for r in rows]))
    # episodes needed counts the baseline pairs' discordance (the mixed/uniform pair alone would differ)
    k_base = sum(r.result.stats.a_only + r.result.stats.b_only for r in rows if r.result.budget == "bA")
    k_bA = next(k for b, k, _, _ in d.episodes_needed if b == "bA")
    assert k_bA >= k_base > 0


def test_forest_plots_print_holm_p_not_raw_p():
    d = ReportData(ReportInputs(episodes=S.episodes(n_episodes=8), variants=S.variant_infos(), n_resamples=100))
    for key in ("baseline-forest", "forest"):
        fig = B.piece(key).make(d)
        texts = [t.get_text() for ax in fig.axes for t in ax.texts]
        ps = [t for t in texts if " p" in t]
        assert ps and all("p(Holm)" in t for t in ps), key
    entries = d.paired_entries()
    # at least one comparison whose Holm p differs from its raw p, so the test can tell them apart
    assert any(p is not None and abs(p - r.stats.p_sign) > 1e-3 for r, p in entries)
    fig = B.piece("forest").make(d)
    shown = [t.get_text() for t in fig.axes[0].texts]
    for (r, p), text in zip([e for e in entries if e[0].stats.delta is not None], shown):
        assert B.F._p(p) in text


def test_no_baseline_says_how_to_plan_it():
    names = {"uniform_int4", "mixed_int4"}
    d = ReportData(ReportInputs(episodes=S.episodes(n_episodes=4, names=names), variants=S.variant_infos(names),
                                n_resamples=50))
    with pytest.raises(B.Missing, match="fp32"):
        B.piece("baseline-effects").make(d)


def test_a_study_can_declare_another_baseline():
    from mbq.errors import ConfigError
    from mbq.study.spec import parse_study

    from helpers.study_tiny import TINY_STUDY

    spec = parse_study(TINY_STUDY.replace('episodes = 2\n', 'episodes = 2\nbaseline = "mixed_int4"\n'))
    assert spec.baseline == "mixed_int4" and parse_study(TINY_STUDY).baseline == "fp32"
    with pytest.raises(ConfigError, match="baseline: 'e8p4' is not a variant of the study"):
        parse_study(TINY_STUDY.replace('episodes = 2\n', 'episodes = 2\nbaseline = "e8p4"\n'))
    d = ReportData(ReportInputs(episodes=S.episodes(n_episodes=8, names=set(THREE)),
                                variants=S.variant_infos(set(THREE)), n_resamples=100, baseline="mixed_int4"))
    rows = d.baseline()
    assert {r.result.variant_b for r in rows} == {"mixed_int4"}
    assert {r.result.variant_a for r in rows} == {"fp32", "uniform_int4"}
    t = B.piece("baseline-effects").make(d)
    assert t.title == "Against mixed_int4"
