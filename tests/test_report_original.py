"""The report on the original study's released outcomes (imported with `mbq import outcomes`) carries
the paired-effects and difficulty tables with exactly the numbers `mbq stats` prints."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbq.cli import app

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "testdata"
EPISODES = DATA / "dino-mbquant_episode_outcomes_transition_run_v2.csv"
SUMMARY = DATA / "dino-mbquant_summary_transition_run_v2.csv"
MECH = DATA / "dino-mbquant_mechanistic_metrics.csv"

runner = CliRunner()
pytestmark = pytest.mark.skipif(not EPISODES.exists(), reason=f"original-study files not found under {DATA}")


def mbq(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    base = tmp_path_factory.mktemp("orig")
    db = base / "mbq.db"
    mbq("import", "outcomes", EPISODES, "--summary", SUMMARY, "--mech", MECH, "--db", db)
    out = base / "report"
    r = mbq("report", "--markdown", "--out", out, "--resamples", 1000, "--db", db)
    return db, (out / "report.md").read_text(), r.output


def table_rows(md: str, title: str) -> list[list[str]]:
    """Body rows of the Markdown table that follows '**title.**', cells unescaped."""
    lines = md.split(f"**{title}.**", 1)[1].splitlines()[2:]  # skip the caption's line and the blank one
    table = []
    for ln in lines:
        if not ln.startswith("| "):
            break
        table.append(ln)
    return [[c.strip().replace("\\_", "_") for c in ln.strip().strip("|").split(" | ")] for ln in table[2:]]


def fmt(x, nd=3):
    s = f"{x:.{nd}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s


def fmt_p(p):
    return "<0.001" if p < 0.001 else f"{p:.3f}"


def test_paired_effects_match_mbq_stats_all(imported):
    db, md, _ = imported
    stats = json.loads(mbq("stats", "all", "--json", "--resamples", 1000, "--db", db).stdout)
    want = stats["rows"]
    assert want, "the imported study has default comparisons (mixed vs uniform at 8/4/3 bits)"
    got = table_rows(md, "Paired effects")
    assert len(got) == len(want)
    for row, w in zip(got, want):
        r, s = w["result"], w["result"]["stats"]
        assert row[:4] == [r["budget"], r["variant_a"], r["variant_b"], str(s["n_units"])]
        assert row[6] == fmt(s["delta"])
        assert row[7] == f"[{fmt(s['ci_low'])}, {fmt(s['ci_high'])}]"
        assert row[8:10] == [str(s["a_only"]), str(s["b_only"])]
        assert row[10] == fmt_p(s["p_sign"]) and row[11] == fmt_p(w["p_holm"])
    # one number checked by hand: mixed_int4 vs uniform_int4 at bA wins 8 to 2 over 30 pairs
    m4 = next(r for r in got if r[:3] == ["bA", "mixed_int4", "uniform_int4"])
    assert m4[3] == "30" and m4[8:10] == ["8", "2"] and m4[6] == "0.200"


def test_difficulty_bins_match_mbq_stats_bins(imported):
    db, md, _ = imported
    rows = table_rows(md, "Difficulty bins")
    blocks: dict[str, list[list[str]]] = {}
    current = None
    for r in rows:
        if r[0]:
            current = r[0]
        blocks.setdefault(current, []).append(r)
    assert set(blocks) == {"bA", "bB"}
    for budget, block in blocks.items():
        names = [r[1] for r in block[1:]]
        res = json.loads(mbq("stats", "bins", *names, "--budget", budget, "--json", "--db", db).stdout)["bins"][0]
        assert res["n_bins"] == (3 if budget == "bA" else 2)
        edges, per = res["edges"], res["units_per_bin"]
        header = block[0][2:2 + res["n_bins"]]
        assert header == [f"{edges[i]:.1f}-{edges[i + 1]:.1f} (n={per[i]})" for i in range(res["n_bins"])]
        for r in block[1:]:
            cells = sorted((c for c in res["cells"] if c["variant"] == r[1]), key=lambda c: c["bin"])
            assert r[2:2 + res["n_bins"]] == [f"{c['success']:.2f} ({c['successes']}/{c['n']})" for c in cells]
    # encfp16_0 is uniform_int4: counted once, under one name
    assert "encfp16_0" not in md and sum(1 for r in blocks["bA"] if r[1] == "uniform_int4") == 1


def test_the_rest_of_the_report_is_built_or_skipped_with_a_reason(imported):
    _, md, output = imported
    for title in ("Core outcomes", "Strict-replication matchups"):
        assert f"**{title}.**" in md
    for fig in ("frontier", "bit-ladder", "budget-sensitivity", "retention", "forest", "difficulty", "mechanistic"):
        assert f"(figures/{fig}.png)" in md, fig
    skipped = re.findall(r"> \*\*Not available: ([a-z-]+)\.\*\* (.*)", md)
    for _key, note in skipped:
        assert "`mbq " in note  # each skipped piece names the command that would produce it
    assert "import:dino-mbquant_episode_outcomes_transition_run_v2.csv" in md.replace("\\_", "_")
