"""Every label of the frontier sits by its own point (issue 34): measured from the figure's own artists.

The demo study's frontier once put "e8p4" beside uniform_int4's marker and "uniform_int4" nearest
e4p8's: the points below are that frontier's (sizes and success counts of `mbq study run demo`)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest
from matplotlib.text import Text

from mbq.records import EpisodeRecord, VariantInfo
from mbq.report import figures as F
from mbq.report.data import ReportData, ReportInputs

# budget, variant, family, paper MiB, successes of 16 episodes (2 seeds x 8)
DEMO = [
    ("demoA", "e4p8", "asymmetric", 0.8667, 7), ("demoA", "e8p4", "asymmetric", 0.8693, 1),
    ("demoA", "fp32", "full", 2.8745, 7), ("demoA", "mixed_int4", "mixed", 1.7987, 1),
    ("demoA", "mixed_int8", "mixed", 1.9544, 7), ("demoA", "ret25_tail", "retention", 0.983, 1),
    ("demoA", "ret50_tail", "retention", 1.2549, 1), ("demoA", "ret75_tail", "retention", 1.5268, 1),
    ("demoA", "uniform_int4", "uniform", 0.7111, 1), ("demoA", "uniform_int8", "uniform", 1.0249, 7),
    ("demoB", "e8p4", "asymmetric", 0.8693, 3), ("demoB", "fp32", "full", 2.8745, 14),
    ("demoB", "mixed_int4", "mixed", 1.7987, 3), ("demoB", "uniform_int4", "uniform", 0.7111, 2),
]
# a PushT-like panel: one point far below a crowd near the top
PUSHT = [
    ("bP", "fp32", "full", 2.87, 6), ("bP", "mixed_int8", "mixed", 1.95, 6), ("bP", "uniform_int8", "uniform", 1.02, 5),
    ("bP", "mixed_int4", "mixed", 1.80, 5), ("bP", "e8p4", "asymmetric", 0.87, 5), ("bP", "e4p8", "asymmetric", 0.866, 6),
    ("bP", "uniform_int4", "uniform", 0.711, 0),
]


BITS = {"e4p8": (4, 8), "e8p4": (8, 4), "fp32": (None, None), "mixed_int4": (None, 4), "mixed_int8": (None, 8),
        "uniform_int4": (4, 4), "uniform_int8": (8, 8)}


def _data(spec) -> ReportData:
    eps, infos = [], {}
    for budget, name, fam, mib, k in spec:
        h = "h-" + name
        e, p = BITS.get(name, (None, 4))
        infos[name] = VariantInfo(name=name, content_hash=h, family=fam, size_mib=mib, encoder_bits=e,
                                  predictor_bits=p)
        for i in range(16):
            eps.append(EpisodeRecord(variant=name, variant_hash=h, budget=budget, seed=1 + i // 8, episode=i % 8,
                                     success=i < k, init_dist=20.0, final_dist=1.0 if i < k else 9.0))
    return ReportData(ReportInputs(episodes=eps, variants=list(infos.values()), n_resamples=50))


def label_report(fig) -> list[tuple[str, float, str, float]]:
    """(label, distance from its text box to its own marker, nearest other marker, its distance) in pixels."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    out = []
    for ax in fig.axes:
        pts = {}
        for ln in ax.get_lines():
            gid = ln.get_gid() or ""
            if gid.startswith("point:"):
                pts[gid[len("point:"):]] = tuple(ax.transData.transform((ln.get_xdata()[0], ln.get_ydata()[0])))
        for t in ax.texts:
            names = [n.strip() for n in t.get_text().split("/")]
            if not names or not all(n in pts for n in names):
                continue
            b = Text.get_window_extent(t, r)

            def dist(p, b=b):
                qx, qy = min(max(p[0], b.x0), b.x1), min(max(p[1], b.y0), b.y1)
                return ((qx - p[0]) ** 2 + (qy - p[1]) ** 2) ** 0.5

            own = min(dist(pts[n]) for n in names)
            others = sorted((dist(p), n) for n, p in pts.items() if n not in names)
            out.append((t.get_text(), own, others[0][1] if others else "", others[0][0] if others else float("inf")))
    return out


@pytest.mark.parametrize("spec", [DEMO, PUSHT], ids=["demo", "pusht"])
def test_every_frontier_label_is_nearest_its_own_point(spec):
    d = _data(spec)
    fig = F.frontier_figure(d.sized_points(), interval=d.interval)
    pt = fig.dpi / 72
    rep = label_report(fig)
    plt.close(fig)
    labelled = {n.strip() for t, *_ in rep for n in t.split("/")}
    assert labelled == {name for _, name, *_ in spec}  # every variant is labelled
    for text, own, other, d_other in rep:
        assert own < d_other, f"{text!r} is {own:.0f} px from its point but {d_other:.0f} px from {other}'s"
        assert own <= 16 * pt, f"{text!r} sits {own / pt:.0f} pt from its point"


def test_allocation_map_prints_the_success_in_each_cell():
    d = _data(DEMO)
    fig = F.allocation_map_figure(d.points)
    values = sorted(t.get_text() for ax in fig.axes for t in ax.texts if t.get_gid() == "cell-value")
    want = sorted(f"{p.success:.2f}" for p in d.points if p.family != "retention")
    assert values == want and "0.06" in values and "0.12" in values
    plt.close(fig)


def test_mechanism_scatter_spreads_runs_that_coincide():
    from mbq import stats

    d = _data(DEMO)
    # the retention ladder and uniform_int4 have one success rate at demoA; give them one signal value too
    runs = [r for r in stats.dedupe_runs(d.runs)[0]]
    from dataclasses import replace

    runs = [replace(r, signals={**r.signals, "div_visual_emb": 3.0 if r.success_rate < 0.1 else 9.0 + i})
            for i, r in enumerate(runs)]
    mech = stats.mechanistic(runs, [], n_resamples=50, signals=("div_visual_emb",))
    fig = F.mechanistic_figure(mech, runs, d.families)
    ax = fig.axes[0]
    fig.canvas.draw()
    pos = [tuple(ax.transData.transform(o)) for c in ax.collections if (c.get_gid() or "").startswith("points:")
           for o in c.get_offsets()]
    assert len(pos) == len(runs)
    close = [(a, b) for i, a in enumerate(pos) for b in pos[i + 1:]
             if abs(a[0] - b[0]) < 3 and abs(a[1] - b[1]) < 3]
    assert not close, f"{len(close)} pairs of markers drawn on top of each other"
    plt.close(fig)
