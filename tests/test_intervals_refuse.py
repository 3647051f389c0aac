"""Intervals refuse what they cannot support (issue 34): no zero-width bootstrap interval printed by
`mbq stats paired`, no cluster bootstrap over fewer seeds than mbq.stats.mech.MIN_CLUSTERS."""

from __future__ import annotations

import re

from typer.testing import CliRunner

import helpers.report_synth as S
from mbq.cli import app
from mbq.db import open_registry
from mbq.records import EpisodeRecord

runner = CliRunner()


def _same_outcomes_registry(path):
    """Two variants with the same outcome on every shared goal: no discordant pair."""
    names = {"uniform_int4", "mixed_int4"}
    eps = []
    for name in sorted(names):
        for s in (1, 2):
            for e in range(6):
                ok = (s + e) % 3 == 0
                eps.append(EpisodeRecord(variant=name, variant_hash=S.vhash(name), budget="bA", seed=s, episode=e,
                                         success=ok, init_dist=20.0 + e, final_dist=1.0 if ok else 9.0))
    reg = open_registry(path)
    try:
        reg.import_external("same", eps, [], S.variant_infos(names))
    finally:
        reg.close()
    return path


def test_stats_paired_never_prints_a_zero_width_interval(tmp_path):
    db = _same_outcomes_registry(tmp_path / "mbq.db")
    r = runner.invoke(app, ["stats", "paired", "mixed_int4", "uniform_int4", "--db", str(db), "--resamples", "200"])
    assert r.exit_code == 0, r.output
    intervals = re.findall(r"\[([+-]\d\.\d+), ([+-]\d\.\d+)\]", r.output)
    assert intervals, r.output  # the score interval is printed
    assert all(lo != hi for lo, hi in intervals), r.output
    assert "none*" in r.output and "the score CI stands" in r.output


def test_mechanism_figure_says_why_there_is_no_cluster_interval():
    from mbq.report.data import ReportData, ReportInputs
    from mbq.report.build import piece

    # two seeds per budget: the episode-level rho has no interval
    eps = S.episodes(n_episodes=6, budgets=("bB",))
    d = ReportData(ReportInputs(episodes=eps, variants=S.variant_infos(), n_resamples=100))
    fig = piece("mechanistic").make(d)
    titles = [ax.get_title(loc="left") for ax in fig.axes if ax.get_title(loc="left")]
    assert titles and all("no CI (< 4 seeds)" in t for t in titles), titles
    assert not any(re.search(r"episodes: ρ = [-\d.]+ \[", t) for t in titles)
