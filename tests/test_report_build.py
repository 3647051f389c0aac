"""The whole report from a small synthetic registry (a real SQLite file through the registry API):
LaTeX compiled with pdflatex, Markdown with 300-dpi PNGs, one piece alone, missing data, the CLI."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import pytest
from typer.testing import CliRunner

import helpers.report_synth as S
from mbq.cli import app
from mbq.db import open_registry

runner = CliRunner()
HAVE_PDFLATEX = shutil.which("pdflatex") is not None


def make_registry(path, names=None, source="synthetic", n_episodes=6):
    reg = open_registry(path)
    try:
        reg.import_external(source, S.episodes(n_episodes=n_episodes, names=names), [], S.variant_infos(names))
    finally:
        reg.close()
    return path


@pytest.fixture(scope="module")
def full_db(tmp_path_factory):
    return make_registry(tmp_path_factory.mktemp("reg") / "mbq.db")


@pytest.fixture(scope="module")
def own_db(tmp_path_factory):
    """The synthetic study stored as this registry's own runs (source "mbq"), as `mbq plan` stores them."""
    return S.own_registry(tmp_path_factory.mktemp("own") / "mbq.db", n_episodes=4, noise_reps=3)


def mbq(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_report_core_is_pure():
    code = ("import sys, mbq.report.build, mbq.report.frontier, mbq.report.figures, mbq.report.tables; "
            "bad = [m for m in ('typer', 'rich', 'sqlmodel', 'sqlalchemy', 'mbq.db') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_full_latex_report_compiles(own_db, tmp_path):
    if not HAVE_PDFLATEX:
        pytest.skip("pdflatex not installed here (CI installs TeX Live and runs this test)")
    out = tmp_path / "tex"
    r = mbq("report", "--latex", "--out", out, "--compile", "--resamples", 200, "--db", own_db)
    assert r.exit_code == 0, r.output
    tex = (out / "main.tex").read_text()
    assert "Not available" not in tex  # the synthetic study has every piece
    for key in ("core-outcomes", "frontier-table", "paired-effects", "episodes-needed", "noise-split", "size-fairness",
                "matchups", "difficulty-bins"):
        assert rf"\input{{tables/{key}.tex}}" in tex
        assert r"\toprule" in (out / "tables" / f"{key}.tex").read_text()
    noise = (out / "tables" / "noise-split.tex").read_text()
    # 12 goals at bA with 3 reps each, in the report's variant order
    assert noise.index("bA & fp32 & $12$ & $3$") < noise.index("bA & uniform\\_int4 & $12$ & $3$")
    needed = (out / "tables" / "episodes-needed.tex").read_text()
    assert "paired episodes" in needed and "power" in needed
    figs = re.findall(r"\\includegraphics\[[^]]*\]\{figures/([a-z-]+)\.pdf\}", tex)
    assert sorted(figs) == sorted(["baseline-forest", "frontier", "budget-sensitivity", "retention", "difficulty",
                                   "mechanistic", "bit-ladder", "allocation-map", "forest"])
    for f in figs:
        assert (out / "figures" / f"{f}.pdf").stat().st_size > 3000
    assert r"\section{Provenance}" in tex
    prov = tex.split(r"\section{Provenance}")[1].replace(r"\allowbreak{}", "").replace(r"\texttt{", "")
    for fact in ("synthetic-wm (weights sha256 " + "ab" * 32 + "})", "0.1.0+synthetic", "goal\\_H=9, max\\_iter=2",
                 "goal\\_H=12", "wall (wall; seeds 1, 2, 3; 12 start-goal pairs)", "268 paired episodes, 67 runs",
                 "200 resamples, seed 0", "source mbq"):
        assert fact in prov, fact
    assert r"uniform\_int4" in (out / "tables" / "core-outcomes.tex").read_text()
    pdf = out / "main.pdf"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    if shutil.which("pdfinfo"):
        info = subprocess.run(["pdfinfo", str(pdf)], capture_output=True, text=True).stdout
        assert int(re.search(r"Pages:\s+(\d+)", info).group(1)) >= 5
    log = (out / "main.log").read_text(errors="replace")
    assert "undefined references" not in log and "Float too large" not in log
    assert "Overfull \\hbox" not in log  # nothing runs into the margin (long hashes break)


def test_markdown_report_with_png_figures(full_db, tmp_path):
    import matplotlib.image as mpimg

    out = tmp_path / "md"
    r = mbq("report", "--markdown", "--out", out, "--resamples", 100, "--db", full_db)
    assert r.exit_code == 0, r.output
    md = (out / "report.md").read_text()
    imgs = re.findall(r"!\[[^]]*\]\((figures/[a-z-]+\.png)\)", md)
    assert len(imgs) == 9  # the baseline forest plot first
    for rel in imgs:
        png = out / rel
        assert png.stat().st_size > 5000
        assert mpimg.imread(png).shape[1] >= 3.5 * 300  # 300 dpi: at least 3.5 in wide
    assert "## Provenance" in md and "| mixed\\_int4 |" in md


def test_provenance_states_each_budgets_judging_rules(own_db, tmp_path):
    out = tmp_path / "md"
    r = mbq("report", "--markdown", "--out", out, "--resamples", 100, "--db", own_db)
    assert r.exit_code == 0, r.output
    prov = (out / "report.md").read_text().split("## Provenance")[1]
    assert prov.count("success judged at iteration\\_end, oracle stop batch") == 2  # bA and bB


def test_one_table_to_stdout_for_pasting(full_db):
    r = mbq("report", "--only", "paired-effects", "--latex", "--resamples", 100, "--db", full_db)
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith(r"\begin{table}") and r"\bottomrule" in r.stdout
    assert "wrote" not in r.stdout
    md = mbq("report", "--only", "difficulty-bins", "--markdown", "--db", full_db)
    assert md.exit_code == 0 and md.stdout.startswith("**Difficulty bins.**")


def test_one_figure_alone(full_db, tmp_path):
    r = mbq("report", "--only", "forest", "--markdown", "--out", tmp_path / "one", "--resamples", 100, "--db", full_db)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "one" / "figures").iterdir()) == ["forest.pdf", "forest.png"]
    assert not (tmp_path / "one" / "report.md").exists()


def test_bad_invocations_give_one_line_errors(full_db, tmp_path):
    r = mbq("report", "--only", "nope", "--latex", "--db", full_db)
    assert r.exit_code == 1 and "unknown report piece 'nope'" in r.output and "paired-effects" in r.output
    r = mbq("report", "--latex", "--markdown", "--db", full_db)
    assert r.exit_code == 1 and "choose one format" in r.output
    r = mbq("report", "--markdown", "--compile", "--db", full_db)
    assert r.exit_code == 1 and "--compile needs --latex" in r.output
    r = mbq("report", "--latex", "--budget", "bZ", "--db", full_db)
    assert r.exit_code == 1 and "unknown budget 'bZ'" in r.output
    r = mbq("report", "--latex", "--db", tmp_path / "absent.db")
    assert r.exit_code == 1 and "no registry" in r.output
    assert "Traceback" not in r.output


def test_missing_sections_are_skipped_with_the_command_to_run(tmp_path):
    db = make_registry(tmp_path / "small.db", names={"fp32", "uniform_int4", "mixed_int4"}, n_episodes=4)
    out = tmp_path / "small"
    args = ["report", "--latex", "--out", out, "--resamples", 50, "--budget", "bA", "--db", db]
    if HAVE_PDFLATEX:
        args.append("--compile")
    r = mbq(*args)
    assert r.exit_code == 0, r.output
    tex = (out / "main.tex").read_text()
    skipped = dict(re.findall(r"\\paragraph\{Not available: ([a-z-]+)\.\} (.*)", tex))
    # fp, uniform and mixed still fill the allocation map; no two of the three are near in size
    assert set(skipped) == {"budget-sensitivity", "retention", "size-fairness", "noise-split"}
    assert "-{}-{}noise-{}reps 3" in skipped["noise-split"]
    # commands are typewriter text whose double hyphens stay two hyphens (no en dash, no curly quotes)
    assert "\\texttt{mbq plan -{}-{}variant ret25\\_tail" in skipped["retention"]
    assert "-{}-{}budget bB" in skipped["budget-sensitivity"]
    assert "`" not in skipped["retention"]
    # the size-fairness note names the nearest pair and how far apart it is, not a variant outside the tolerance
    assert "e8p4" not in skipped["size-fairness"] and "apart" in skipped["size-fairness"]
    assert "skipped retention" in r.output
    assert (out / "figures" / "frontier.pdf").exists() and not (out / "figures" / "retention.pdf").exists()
    if HAVE_PDFLATEX:
        assert (out / "main.pdf").exists()
        if shutil.which("pdftotext"):
            import subprocess

            text = subprocess.run(["pdftotext", str(out / "main.pdf"), "-"], capture_output=True, text=True).stdout
            assert "mbq plan --variant ret25_tail" in " ".join(text.split())


def test_several_sources_need_a_choice(tmp_path):
    db = make_registry(tmp_path / "two.db", names={"fp32", "uniform_int4"}, n_episodes=2)
    make_registry(db, names={"fp32", "mixed_int4"}, source="other", n_episodes=2)
    r = mbq("report", "--markdown", "--out", tmp_path / "x", "--db", db)
    assert r.exit_code == 1 and "--source" in r.output
    r = mbq("report", "--markdown", "--out", tmp_path / "x", "--source", "other", "--resamples", 20, "--db", db)
    assert r.exit_code == 0, r.output
    md = (tmp_path / "x" / "report.md").read_text()
    assert "mixed\\_int4" in md and "uniform\\_int4" not in md


def test_frontier_command(full_db, tmp_path):
    r = mbq("frontier", "--budget", "bB", "--json", "--db", full_db)
    assert r.exit_code == 0, r.output
    pts = json.loads(r.stdout)["points"]
    assert {p["budget"] for p in pts} == {"bB"} and len(pts) == len(S.BB_VARIANTS)
    assert any(p["pareto"] for p in pts) and not all(p["pareto"] for p in pts)
    r = mbq("frontier", "--out", tmp_path / "fr", "--db", full_db)
    assert r.exit_code == 0, r.output
    assert "★" in r.output
    for name in ("frontier.pdf", "frontier.png", "frontier-table.tex", "frontier-table.md"):
        assert (tmp_path / "fr" / name).stat().st_size > 0


def test_piece_catalog_matches_the_built_pieces():
    from mbq.report.build import PIECES
    from mbq.report.catalog import FIGURES, TABLES

    assert sorted(TABLES) == sorted(p.key for p in PIECES if p.kind == "table")
    assert sorted(FIGURES) == sorted(p.key for p in PIECES if p.kind == "figure")
