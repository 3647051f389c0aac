"""Table rendering (booktabs LaTeX, Markdown, escaping) and table builders fed by mbq.stats results."""

from __future__ import annotations

import shutil
import subprocess

import pytest

import helpers.report_synth as S
from mbq.report import tables as T
from mbq.report.data import ReportData, ReportInputs
from mbq.report.render import Interval, Num, Table, latex_escape, markdown_escape


@pytest.fixture(scope="module")
def data():
    d = ReportData(ReportInputs(episodes=S.episodes(), variants=S.variant_infos(), n_resamples=300))
    return d


def test_latex_escape_specials_and_unicode():
    assert latex_escape("uniform_int4") == r"uniform\_int4"
    assert latex_escape("a&b%c$d#e{f}g") == r"a\&b\%c\$d\#e\{f\}g"
    assert latex_escape("x~y^z\\") == r"x\textasciitilde{}y\textasciicircum{}z\textbackslash{}"
    assert latex_escape("± √ ρ") == r"$\pm$ $\surd$ $\rho$"
    assert latex_escape("café 漢") == "café ?"  # Latin-1 passes through (T1 fonts), the rest cannot break the compile
    assert markdown_escape("a_b|c*d") == r"a\_b\|c\*d"


def test_number_formats():
    assert Num(-0.0001).text() == "0.00"  # no sign on a rounded zero
    assert Num(-0.126, 2).text() == "-0.13"
    assert Num(0.0004, kind="p").text() == "<0.001"
    assert Num(0.01234, kind="p").text() == "0.012"
    assert Num(None).text() == ""
    assert Interval(-0.1, 0.25, 3).text() == "[-0.100, 0.250]"
    assert [Num(x, kind="size").text() for x in (143.24, 3.456, 0.04312)] == ["143.2", "3.46", "0.043"]


def test_table_rejects_ragged_rows():
    with pytest.raises(ValueError):
        Table("k", "t", "c", ["a", "b"], [[1, 2], [3]])


def test_booktabs_and_markdown_rendering():
    t = Table("demo", "Demo", "A caption with 50% and mixed_int4", ["Variant", "Delta", "CI", "Pareto"],
              [["mixed_int4", Num(-0.25, 3), Interval(-0.4, -0.1, 3), True], ["e6p4", None, None, False]],
              rules_after=frozenset({0}), notes=("note_1",))
    tex = t.to_latex()
    for piece in (r"\toprule", r"\midrule", r"\bottomrule", r"\begin{tabular}{lrrr}", r"mixed\_int4", "$-0.250$",
                  "$[-0.400, -0.100]$", r"$\star$", r"50\%", r"note\_1", r"\label{tab:demo}"):
        assert piece in tex, piece
    assert tex.count(r"\midrule") == 2  # header rule and the group rule after row 0
    md = t.to_markdown().splitlines()
    assert md[2] == r"| Variant | Delta | CI | Pareto |"
    assert md[3] == "| :--- | ---: | ---: | ---: |"
    assert md[4] == r"| mixed\_int4 | -0.250 | [-0.400, -0.100] | yes |"
    assert md[5] == r"| e6p4 | – | – |  |"


def test_paired_effects_cells_are_the_stats_results(data):
    study = data.study
    t = T.paired_effects_table(study.rows)
    assert len(t.rows) == len(study.rows) > 4
    for row, sr in zip(t.rows, study.rows):
        s = sr.result.stats
        assert row[:4] == [sr.result.budget, sr.result.variant_a, sr.result.variant_b, s.n_units]
        assert row[6].value == s.delta and (row[7].low, row[7].high) == (s.ci_low, s.ci_high)
        assert row[10].value == s.p_sign and row[11].value == sr.p_holm
    assert "300 resamples" in t.notes[0]


def test_core_outcomes_has_one_row_per_variant_and_columns_per_budget(data):
    t = T.core_outcomes_table(data.points)
    assert len(t.rows) == len(S.SPECS)
    assert t.columns[4:] == ["bA success", "bA n", "bA CI seeds", "bA CI episodes",
                             "bB success", "bB n", "bB CI seeds", "bB CI episodes"]
    fp = next(r for r in t.rows if r[0] == "fp32")
    p = next(p for p in data.points if p.variant == "fp32" and p.budget == "bB")
    assert fp[8].value == p.success and fp[9] == "20/2"  # n: episodes/seeds
    assert (fp[10].low, fp[10].high) == (p.ci_low, p.ci_high) and (fp[11].low, fp[11].high) == (p.ep_low, p.ep_high)
    e4p6 = next(r for r in t.rows if r[0] == "e4p6")
    assert e4p6[8:] == [None] * 4  # not run at bB
    assert "t-interval" in t.notes[0] and "Wilson" in t.notes[0]


def test_difficulty_table_cells(data):
    t = T.difficulty_bins_table(data.bins)
    b = data.bins[0]
    header = t.rows[0]
    assert header[1] == "distance (px)" and header[2].startswith(f"{b.edges[0]:.1f}-{b.edges[1]:.1f}")
    c = next(c for c in b.cells if c.variant == "fp32" and c.bin == 2)
    fp_row = next(r for r in t.rows[1:] if r[1] == "fp32")
    assert fp_row[4] == f"{c.success:.2f} ({c.successes}/{c.n})"
    # bB has halves: the third column is empty there
    bb_rows = t.rows[len(b.cells) // b.n_bins + 1:]
    assert bb_rows[0][0] == "bB" and bb_rows[0][4] is None


def test_matchups_and_size_fairness(data):
    mt = data.matchup_tables
    names = [(m.variant_a, m.variant_b) for m in mt]
    assert ("mixed_int4", "uniform_int4") in names and ("ret50_tail", "ret50_head") in names
    t = T.matchups_table(mt)
    m = mt[0]
    first = t.rows[0]
    assert first[2:7] == [m.rows[0].n_units, m.rows[0].a_only, m.rows[0].b_only, m.rows[0].both, m.rows[0].neither]
    # a pooled row only where a comparison spans two budgets (ret50 tail vs head was run at bA only)
    assert sum(1 for r in t.rows if r[1] == "pooled") == sum(1 for m in mt if len(m.rows) > 2) == len(mt) - 2
    assert len(t.rows) == sum(len(m.rows) if len(m.rows) > 2 else 1 for m in mt)
    pairs = data.near_size_pairs
    assert pairs
    for a, b, res in pairs:
        assert a.family != b.family and a.budget == b.budget
        assert abs(a.size_mib - b.size_mib) <= 0.15 * max(a.size_mib, b.size_mib)
        assert res is None or res.variant_a == a.variant
    # one row, one set of units: both success columns and the delta come from the shared pairs
    ft = T.size_fairness_table(pairs, 0.15)
    for row, (a, b, res) in zip(ft.rows, pairs):
        if res is not None:
            assert row[6] == res.stats.n_units
            assert row[7].value - row[8].value == pytest.approx(row[9].value)


@pytest.mark.skipif(shutil.which("pdflatex") is None, reason="pdflatex not installed (CI installs TeX Live)")
def test_every_table_compiles_with_awkward_names(tmp_path):
    from dataclasses import replace

    infos = [replace(v, name=v.name.replace("e4p6", "e4p6_my#1 & 50%")) for v in S.variant_infos()]
    eps = [replace(r, variant=r.variant.replace("e4p6", "e4p6_my#1 & 50%")) for r in S.episodes(n_episodes=4)]
    d = ReportData(ReportInputs(episodes=eps, variants=infos, n_resamples=50))
    body = "\n".join(t.to_latex() for t in (
        T.core_outcomes_table(d.points), T.frontier_table(d.points), T.paired_effects_table(d.study.rows),
        T.matchups_table(d.matchup_tables), T.difficulty_bins_table(d.bins),
        T.size_fairness_table(d.near_size_pairs, 0.15)))
    assert r"e4p6\_my\#1 \& 50\%" in body
    doc = tmp_path / "t.tex"
    doc.write_text("\\documentclass{article}\\usepackage[T1]{fontenc}\\usepackage{booktabs,graphicx}"
                   "\\begin{document}\n" + body + "\n\\end{document}\n")
    proc = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", doc.name], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:]
    assert (tmp_path / "t.pdf").stat().st_size > 1000


def test_declared_comparisons_drive_matchups_and_extend_paired_effects():
    d = ReportData(ReportInputs(episodes=S.episodes(n_episodes=4), variants=S.variant_infos(), n_resamples=50,
                                comparisons=[("ret50_tail", "ret50_head"), ("mixed_int4", "uniform_int4"),
                                             ("e4p6", "not_run_yet")]))
    assert [(m.variant_a, m.variant_b) for m in d.matchup_tables] == [("ret50_tail", "ret50_head"),
                                                                      ("mixed_int4", "uniform_int4")]
    # mixed_int4 vs uniform_int4 is a default comparison already: only the retention pair is added
    assert [(r.variant_a, r.variant_b, r.budget) for r in d.declared] == [("ret50_tail", "ret50_head", "bA")]
    t = T.paired_effects_table(d.study.rows, d.declared)
    # the declared comparisons are a Holm family of their own (one here: Holm = raw p)
    assert t.rows[-1][1:3] == ["ret50_tail", "ret50_head"] and t.rows[-1][11].value == d.declared[-1].stats.p_sign
    # power per row, and the declared comparison marked as such (the defaults are exploratory)
    assert t.rows[-1][-1] == "declared" and {r[-1] for r in t.rows[:-1]} == {"exploratory"}
    from mbq.stats.power import row_power

    assert t.rows[0][12].endswith("(low)") == (not row_power(t.rows[0][3]).adequate) and "Power:" in " ".join(t.notes)
    from mbq.report.data import Missing

    none = ReportData(ReportInputs(episodes=S.episodes(n_episodes=2), variants=S.variant_infos(),
                                   comparisons=[("a", "b")]))
    with pytest.raises(Missing, match="mbq plan --variant a --variant b"):
        none.matchup_tables
