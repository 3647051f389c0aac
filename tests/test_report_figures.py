"""The eight figures: files written, panels and plotted points as expected, labels that do not collide."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest
from matplotlib.colors import to_hex
from matplotlib.text import Text

import helpers.report_synth as S
from mbq.report import figures as F
from mbq.report.build import save_figure
from mbq.report.data import ReportData, ReportInputs
from mbq.report.labels import labels_overlap
from mbq.report.palette import FAMILY_STYLES

N_BA = len(S.SPECS)
N_BB = len(S.BB_VARIANTS)


@pytest.fixture(scope="module")
def data():
    d = ReportData(ReportInputs(episodes=S.episodes(), variants=S.variant_infos(), n_resamples=200))
    d.points, d.study, d.bins, d.mech  # compute once for the module
    return d


def panels(fig):
    return [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]


def points_with(ax, prefix):
    return [ln for ln in ax.lines if (ln.get_gid() or "").startswith(prefix)]


def offsets(ax, gid):
    return sum(len(c.get_offsets()) for c in ax.collections if c.get_gid() == gid)


def test_figures_draw_on_agg_without_switching_the_backend(tmp_path):
    """mbq's figures carry their own Agg canvas; importing mbq.report leaves a user's backend alone."""
    import subprocess
    import sys

    code = (
        "import matplotlib, sys; matplotlib.use('svg'); "
        "from mbq.report import palette, figures; "
        "from matplotlib.backends.backend_agg import FigureCanvasAgg; "
        "fig, ax = palette.subplots(figsize=(2, 2)); ax.plot([0, 1]); fig.savefig(sys.argv[1]); "
        "print(matplotlib.get_backend(), isinstance(fig.canvas, FigureCanvasAgg), 'matplotlib.pyplot' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "f.png")], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["svg", "True", "False"]
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_frontier_panels_points_stars_and_labels(data, tmp_path):
    fig = F.frontier_figure(data.points)
    axs = panels(fig)
    assert [ax.get_title() for ax in axs] == ["budget bA", "budget bB"]
    assert [len(points_with(ax, "point:")) for ax in axs] == [N_BA, N_BB]
    for ax, b in zip(axs, ("bA", "bB")):
        n_pareto = sum(p.pareto for p in data.points if p.budget == b)
        assert 1 <= n_pareto < len([p for p in data.points if p.budget == b])
        assert offsets(ax, "pareto-stars") == n_pareto
        line = [ln for ln in ax.lines if ln.get_gid() == "frontier-line"][0]
        assert len(line.get_xdata()) == n_pareto
        assert np.all(np.diff(line.get_xdata()) >= 0)  # joined in size order
        # every variant is labelled, not only the Pareto ones
        labels = [t for t in ax.texts if t.get_gid() != "n-text"]
        assert sorted(t.get_text() for t in labels) == sorted(p.variant for p in data.points if p.budget == b)
        (n,) = [t.get_text() for t in ax.texts if t.get_gid() == "n-text"]
        assert n == ("n = 30 episodes, 3 seeds per point" if b == "bA" else "n = 20 episodes, 2 seeds per point")
    paths = save_figure(fig, tmp_path / "frontier")
    fig.canvas.draw()  # the final layout, as a reader sees it, in screen coordinates
    renderer = fig.canvas.get_renderer()
    for ax in axs:
        labels = [t for t in ax.texts if t.get_gid() != "n-text"]
        assert not labels_overlap(labels)
        fig_box = fig.bbox
        for t in labels:
            bb = Text.get_window_extent(t, renderer)  # the label itself, without its leader line
            assert fig_box.x0 <= bb.x0 and bb.x1 <= fig_box.x1 and fig_box.y0 <= bb.y0 and bb.y1 <= fig_box.y1
    assert [p.suffix for p in paths] == [".pdf", ".png"]
    assert all(p.stat().st_size > 5000 for p in paths)
    img = matplotlib.image.imread(paths[1])
    w, h = fig.get_size_inches()
    assert img.shape[1] == pytest.approx(w * 300, abs=2) and img.shape[0] == pytest.approx(h * 300, abs=2)
    assert paths[0].read_bytes()[:5] == b"%PDF-"


def test_frontier_family_colours_and_markers(data):
    fig = F.frontier_figure(data.points)
    ax = panels(fig)[0]
    fam = {p.variant: p.family for p in data.points}
    for ln in points_with(ax, "point:"):
        st = FAMILY_STYLES[fam[ln.get_gid().split(":", 1)[1]]]
        assert to_hex(ln.get_color()) == st.color.lower()
        assert ln.get_marker() == st.marker


def test_bit_ladder(data):
    fig = F.bit_ladder_figure(data.points)
    axs = panels(fig)
    assert len(axs) == 2
    assert [len(points_with(ax, "point:")) for ax in axs] == [8, 6]
    # the same family colour as in the frontier
    uni = [ln for ln in points_with(axs[0], "point:bA:uniform")]
    assert uni and all(to_hex(ln.get_color()) == FAMILY_STYLES["uniform"].color.lower() for ln in uni)


def test_budget_sensitivity(data):
    fig = F.budget_sensitivity_figure(data.points)
    (ax,) = panels(fig)
    assert len(points_with(ax, "point:")) == 2 * N_BB
    assert [t.get_text() for t in ax.get_xticklabels()][0] == "fp32"


def test_retention_curve(data):
    fig = F.retention_figure(data.points)
    (ax,) = panels(fig)
    # tail-first ladder: uniform_int4 (0 %), 25/50/75 %, mixed_int4 (100 %); head-first: 0, 50, 100 %
    assert len(points_with(ax, "point:bA:tail:")) == 5
    assert len(points_with(ax, "point:bA:head:")) == 3
    with pytest.raises(ValueError):
        F.retention_figure([p for p in data.points if p.family != "retention"])


def test_allocation_map(data):
    fig = F.allocation_map_figure(data.points)
    axs = panels(fig)
    assert len(axs) == 2 and len(fig.axes) == 3  # two panels and the colour bar
    # fp32, four uniform, four mixed, four asymmetric at bA; fp32, three each and e8p4 at bB
    assert [offsets(ax, "cells") for ax in axs] == [13, 8]
    cells = [c for c in axs[0].collections if c.get_gid() == "cells"][0]
    areas = cells.get_sizes()
    assert areas.max() > 2 * areas.min()  # marker area follows size
    n_star = sum(p.pareto for p in data.points if p.budget == "bA" and p.family != "retention")
    assert offsets(axs[0], "pareto-stars") == n_star


def test_difficulty_bars(data):
    keep = set(data.focus_hashes())
    from dataclasses import replace

    sub = [replace(b, cells=tuple(c for c in b.cells if c.variant_hash in keep)) for b in data.bins]
    fig = F.difficulty_figure(sub, data.families)
    axs = panels(fig)
    assert len(axs) == 2
    n_a = len({c.variant for c in sub[0].cells})
    n_b = len({c.variant for c in sub[1].cells})
    assert n_a == 5 and n_b == 4
    from matplotlib.container import BarContainer, ErrorbarContainer

    bars = [[c for c in ax.containers if isinstance(c, BarContainer)] for ax in axs]
    assert sum(len(p.patches) for p in bars[0]) == 3 * n_a
    assert sum(len(p.patches) for p in bars[1]) == 2 * n_b
    heights = sorted(r.get_height() for r in bars[0][0].patches)
    first = sorted((c for c in sub[0].cells if c.variant == sub[0].cells[0].variant), key=lambda c: c.bin)
    assert heights == pytest.approx(sorted(c.success for c in first))
    # each bar has its Wilson interval
    errs = [c for c in axs[0].containers if isinstance(c, ErrorbarContainer)]
    assert len(errs) == n_a
    segs = errs[0].lines[2][0].get_segments()
    assert [v for s in segs for v in (s[0][1], s[1][1])] == pytest.approx([v for c in first for v in (c.ci_low, c.ci_high)])


def test_mechanistic_scatter(data):
    from mbq.stats import dedupe_runs

    runs, _ = dedupe_runs(data.runs)
    fig = F.mechanistic_figure(data.mech, runs, data.families)
    axs = panels(fig)
    rows = [r for r in data.mech.rows if not r.definitional]
    assert len(axs) == 2 == len(rows)  # final distance defines success: no panel for it
    assert [ax.get_xlabel() for ax in axs] == [F.SIGNAL_LABELS[r.signal] for r in rows]
    for ax, row in zip(axs, rows):
        n = sum(len(c.get_offsets()) for c in ax.collections if (c.get_gid() or "").startswith("points:"))
        assert n == row.n_points == len(runs)
        assert not ax.lines  # no line fitted through dependent runs
        title = ax.get_title(loc="left")
        assert f"{row.rho:.2f}" in title and f"{row.ep_rho:.2f}" in title
        assert f"n = {row.n_episodes} episodes, {row.n_clusters} seeds" in title


def test_forest_plot(data):
    res = [r.result for r in data.study.rows]
    fig = F.forest_figure(res, data.families)
    (ax,) = panels(fig)
    deltas = [c for c in ax.collections if (c.get_gid() or "").startswith("delta:")]
    assert len(deltas) == len(res) > 4
    xs = [c.get_offsets()[0][0] for c in deltas]
    assert xs == pytest.approx([r.stats.delta for r in res])
    assert len(ax.get_yticklabels()) == len(res)


def test_every_figure_keeps_its_text_on_the_canvas_and_apart(data):
    """Renderer extents: no title, tick label, legend entry or annotation leaves the canvas or overlaps another."""
    from mbq.report.build import PIECES
    from mbq.report.labels import text_problems

    from mbq.report.planners import NotApplicable

    built = 0
    for p in PIECES:
        if p.kind != "figure":
            continue
        try:
            fig = p.make(data)
        except NotApplicable:  # a piece for data this registry does not hold (one planner only): left out
            continue
        assert text_problems(fig) == [], p.key
        import matplotlib.pyplot as plt

        plt.close(fig)
        built += 1
    assert built == 9


def test_one_budget_figures_keep_their_legends_on_the_narrow_canvas(data):
    """With one budget a figure is one panel wide; a legend laid out in one row ran off both edges."""
    from mbq.report.labels import text_problems

    one = [p for p in data.points if p.budget == "bA"]
    for fn in (F.bit_ladder_figure, F.frontier_figure, F.allocation_map_figure):
        fig = fn(one)
        assert text_problems(fig) == [], fn.__name__
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_text_problems_sees_clipped_and_overlapping_text():
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3, 2))
    ax.text(0.5, 0.5, "first label", transform=ax.transAxes)
    ax.text(0.52, 0.5, "second label", transform=ax.transAxes)
    ax.text(0.98, 0.1, "runs off the right edge", transform=ax.transAxes)
    found = " | ".join(__import__("mbq.report.labels", fromlist=["x"]).text_problems(fig))
    assert "overlap: 'first label' and 'second label'" in found
    assert "off the canvas: 'runs off the right edge'" in found
    plt.close(fig)


def test_figures_refuse_empty_input():
    for fn in (F.frontier_figure, F.bit_ladder_figure, F.budget_sensitivity_figure, F.allocation_map_figure):
        with pytest.raises(ValueError):
            fn([])


def test_figures_draw_into_the_callers_axes(data):
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3)
    assert F.frontier_figure(data.points, axes=axs[:2]) is fig
    assert F.forest_figure([r.result for r in data.study.rows], data.families, ax=axs[2]) is fig
    assert len(points_with(axs[0], "point:")) == N_BA and len(points_with(axs[1], "point:")) == N_BB
    plt.close(fig)
