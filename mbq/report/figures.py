"""The report's eight figures. Each takes result objects (never the database), an optional axes (or
sequence of axes for multi-panel figures), and returns the matplotlib Figure.

The numbers drawn come from mbq.stats results (run-level CIs, paired deltas, bins, Spearman rho);
the only arithmetic here is layout, plus the least-squares line of the mechanistic scatter, which is a
visual guide and is labelled as such (the statistic reported is rho).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from mbq.report import palette
from mbq.report.frontier import FrontierPoint, frontier_order, pareto_flags
from mbq.report.labels import place_labels

from matplotlib import patheffects
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

BUDGET_ORDER = ("bA", "bB", "bB_light", "dinowm")
FIGURE_KEYS = (
    "frontier",
    "budget-sensitivity",
    "retention",
    "difficulty",
    "mechanistic",
    "bit-ladder",
    "allocation-map",
    "forest",
)

MAX_WIDTH_IN = 7.0

_FAMILY_ORDER = {f: i for i, f in enumerate(palette.FAMILY_STYLES)}


def budget_sort_key(name: str):
    """Known budgets in protocol order, others alphabetically after them."""
    return (BUDGET_ORDER.index(name), "") if name in BUDGET_ORDER else (len(BUDGET_ORDER), name)


def variant_sort_key(p) -> tuple:
    """Display order of variants: family, then bits from high to low, then name."""
    bits = p.predictor_bits if getattr(p, "predictor_bits", None) is not None else 99
    enc = p.encoder_bits if getattr(p, "encoder_bits", None) is not None else 99
    ret = getattr(p, "retention_pct", None)
    return (_FAMILY_ORDER.get(p.family, 99), -bits, -enc, ret if ret is not None else -1, p.variant)


def _panels(n: int, axes, width_per: float = 3.4, height: float = 2.9, sharey: bool = True):
    """A row of n panels, or the caller's axes."""
    if axes is not None:
        axes = list(np.atleast_1d(axes))
        if len(axes) < n:
            raise ValueError(f"need {n} axes, got {len(axes)}")
        return axes[0].figure, axes[:n]
    # a page is about 6.5 in wide: wider figures would be shrunk and their fonts with them
    width_per = min(width_per, MAX_WIDTH_IN / n)
    fig, ax = palette.subplots(1, n, figsize=(max(width_per * n, 3.6), height), sharey=sharey, squeeze=False,
                           layout="constrained")
    return fig, list(ax[0])


def _fit_width(fig, make, ncol: int):
    """The legend `make(ncol)` draws, remade with fewer columns until it is no wider than `fig` (a
    one-panel figure is narrow). Measured with the figure's renderer, so the fonts' real widths count."""
    renderer = fig.canvas.get_renderer()
    while True:
        legend = make(ncol)
        if ncol <= 1 or legend.get_window_extent(renderer).width <= fig.bbox.width:
            return legend
        legend.remove()
        ncol -= 1


def _family_legend(ax, families: Sequence[str], *, pareto: bool = False, loc="lower right", hollow=False, **kw):
    handles = [
        Line2D([], [], linestyle="none", marker=palette.family_style(f).marker, color=palette.family_style(f).color,
               markerfacecolor="none" if hollow else palette.family_style(f).color,
               label=palette.family_style(f).label, markersize=5)
        for f in sorted(set(families), key=lambda f: _FAMILY_ORDER.get(f, 99))
    ]
    if pareto:
        handles.append(Line2D([], [], linestyle="--", marker="o", color="#222222", markerfacecolor="none",
                              markersize=9, lw=0.8, label="Pareto frontier"))
    fig = ax if isinstance(ax, Figure) else ax.figure
    ncol = kw.pop("ncol", 1)
    return _fit_width(fig, lambda n: ax.legend(handles=handles, loc=loc, frameon=False, ncol=n, **kw), ncol)


def _errorbar(ax: Axes, x, y, lo, hi, *, color, marker, size=5.0, gid=None, **kw):
    """One point with its CI bar; `gid` tags the marker line only (tests count points by it)."""
    yerr = np.array([[max(y - lo, 0.0)], [max(hi - y, 0.0)]])
    cont = ax.errorbar([x], [y], yerr=yerr, fmt=marker, color=color, markersize=size, capsize=2,
                       elinewidth=0.8, markeredgewidth=0.6, markeredgecolor="white", **kw)
    if gid is not None:
        cont.lines[0].set_gid(gid)
    return cont


def _success_axis(ax: Axes, label: str = "success rate"):
    ax.set_ylim(-0.04, 1.06)
    ax.set_ylabel(label)


def _by_budget(points: Sequence[Any]) -> dict[str, list]:
    out: dict[str, list] = {}
    for p in points:
        out.setdefault(p.budget, []).append(p)
    return {b: out[b] for b in sorted(out, key=budget_sort_key)}


def _span(values: Sequence[int]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


def n_text(points: Sequence[Any]) -> str:
    """How many episodes and seeds stand behind each plotted success value, e.g. "n = 30 episodes, 3 seeds"."""
    eps = [p.n_episodes for p in points if getattr(p, "n_episodes", 0)]
    seeds = [p.n_seeds for p in points]
    if not seeds:
        return ""
    ep = f"{_span(eps)} episodes, " if eps else ""
    return f"n = {ep}{_span(seeds)} seed{'s' if max(seeds) > 1 else ''} per point"


def _title(ax: Axes, title: str, points: Sequence[Any]) -> None:
    ax.set_title(title, fontsize=9, loc="center", pad=12)
    ax.text(0.5, 1.01, n_text(points), transform=ax.transAxes, ha="center", va="bottom", fontsize=6.5,
            color="#444444", gid="n-text")


# --- (1) frontier ---------------------------------------------------------------------------------


def frontier_figure(points: Sequence[FrontierPoint], axes=None, *, interval: str = "episodes") -> Figure:
    """Success against paper-convention size, one panel per budget, every point labelled.

    CI bars (interval: "episodes" = Wilson over the pooled episodes, "seeds" = t over seed means), rings
    around the non-dominated points (behind their dots, so no dot is hidden), the frontier joined in size
    order, n per point under each title. Points without a size are left out (the table lists them).
    Panels are stacked, each the width of the page, so every variant's label has room.
    """
    pts = [p for p in points if p.size_mib is not None]
    if not pts:
        raise ValueError("frontier figure: no point has a size")
    groups = _by_budget(pts)
    with palette.report_style():
        if axes is None:
            fig, ax_grid = palette.subplots(len(groups), 1, figsize=(MAX_WIDTH_IN, 3.0 * len(groups) + 0.5),
                                        squeeze=False, layout="constrained")
            axs = list(ax_grid[:, 0])
        else:
            fig, axs = _panels(len(groups), axes)
        for ax, (budget, ps) in zip(axs, groups.items()):
            for p in ps:
                st = palette.family_style(p.family)
                lo, hi = p.bar(interval)
                _errorbar(ax, p.size_mib, p.success, lo, hi, color=st.color, marker=st.marker,
                          zorder=3, gid=f"point:{p.variant}")
            flags = [p.pareto for p in ps]
            order = frontier_order([p.size_mib for p in ps], [p.success for p in ps], flags)
            front = [ps[i] for i in order]
            if front:
                ax.plot([p.size_mib for p in front], [p.success for p in front], color="#222222", lw=0.8,
                        ls="--", zorder=2, gid="frontier-line")
                ax.scatter([p.size_mib for p in front], [p.success for p in front], gid="pareto-stars",
                           **palette.PARETO_RING)
            _title(ax, f"budget {budget}", ps)
            ax.set_xlabel("model size (MiB, packed convention)")
            _success_axis(ax)
            lo, hi = min(p.size_mib for p in ps), max(p.size_mib for p in ps)
            pad = 0.08 * (hi - lo) if hi > lo else max(1.0, 0.1 * hi)
            ax.set_xlim(lo - pad, hi + pad * 2.2)
        _family_legend(fig, [p.family for p in pts], pareto=True, loc="outside lower center",
                       ncol=min(4, len({p.family for p in pts}) + 1))
        fig.canvas.draw()  # fix the layout before labels are placed in display coordinates
        for ax, ps in zip(axs, groups.values()):
            place_labels(ax, [p.size_mib for p in ps], [p.success for p in ps], [p.variant for p in ps],
                         avoid_bars=[(p.size_mib, *p.bar(interval)) for p in ps], fontsize=6.0)
    return fig


# --- (2) budget sensitivity -------------------------------------------------------------------------


def budget_sensitivity_figure(points: Sequence[FrontierPoint], ax: Axes | None = None, *,
                              interval: str = "episodes") -> Figure:
    """Success of each variant under each budget, side by side (variants run under two or more budgets)."""
    budgets_of: dict[str, set] = {}
    for p in points:
        budgets_of.setdefault(p.variant_hash, set()).add(p.budget)
    pts = [p for p in points if len(budgets_of[p.variant_hash]) >= 2]
    if not pts:
        raise ValueError("budget sensitivity: no variant was run under two budgets")
    budgets = sorted({p.budget for p in pts}, key=budget_sort_key)
    variants = []
    for p in sorted(pts, key=variant_sort_key):
        if p.variant not in variants:
            variants.append(p.variant)
    with palette.report_style():
        if ax is None:
            fig, ax = palette.subplots(figsize=(min(MAX_WIDTH_IN, max(3.6, 0.8 * len(variants) + 1.0)), 3.2),
                                   layout="constrained")
        fig = ax.figure
        width = 0.7 / len(budgets)
        fam = {p.variant: p.family for p in pts}
        for j, b in enumerate(budgets):
            color = palette.series_color(j)
            xs, ys = [], []
            for p in pts:
                if p.budget != b:
                    continue
                x = variants.index(p.variant) + (j - (len(budgets) - 1) / 2) * width
                _errorbar(ax, x, p.success, *p.bar(interval), color=color,
                          marker=palette.family_style(p.family).marker, zorder=3, gid=f"point:{b}:{p.variant}")
                xs.append(x)
                ys.append(p.success)
        ax.set_xticks(range(len(variants)))
        # 90 degrees once the labels' slanted boxes would run into each other
        slant = len(variants) <= 8
        ax.set_xticklabels(variants, rotation=30 if slant else 90, ha="right" if slant else "center",
                           rotation_mode="anchor" if slant else "default")
        for lab in ax.get_xticklabels():
            lab.set_color(palette.family_style(fam[lab.get_text()]).color)
        ax.set_xlim(-0.6, len(variants) - 0.4)
        ax.grid(axis="x", visible=False)
        _success_axis(ax)
        ax.set_title(n_text(pts), fontsize=6.5, color="#444444")
        fig.legend(handles=[Line2D([], [], ls="none", marker="o", color=palette.series_color(j), label=f"budget {b}")
                            for j, b in enumerate(budgets)], frameon=False, loc="outside upper center",
                   ncol=len(budgets))
    return fig


# --- (3) encoder retention ---------------------------------------------------------------------------


def retention_level(p) -> int | None:
    """Percent of encoder blocks kept at full precision, for points on the INT4 retention ladder.

    0 % is uniform INT4 and 100 % is predictor-only INT4 (mbq recognises those as the same
    configurations as ret0/ret100), so those two variants are the ladder's ends for every order.
    """
    if p.retention_pct is not None:
        return p.retention_pct
    if p.family == "uniform" and p.encoder_bits == 4 and p.predictor_bits == 4:
        return 0
    if p.family == "mixed" and p.predictor_bits == 4:
        return 100
    return None


def retention_figure(points: Sequence[FrontierPoint], ax: Axes | None = None, *,
                     interval: str = "episodes") -> Figure:
    """Success against the share of encoder blocks kept at full precision (INT4 elsewhere), with CI."""
    ladder = [p for p in points if retention_level(p) is not None]
    if not any(p.family == "retention" for p in ladder):
        raise ValueError("retention curve: no retention variant")
    orders = sorted({p.retention_order or "tail" for p in ladder if p.family == "retention"})
    budgets = sorted({p.budget for p in ladder if p.family == "retention"}, key=budget_sort_key)
    with palette.report_style():
        if ax is None:
            fig, ax = palette.subplots(figsize=(3.8, 3.0), layout="constrained")
        fig = ax.figure
        k = 0
        handles = []
        for b in budgets:
            for order in orders:
                series = sorted(
                    (p for p in ladder if p.budget == b and (p.family != "retention" or (p.retention_order or "tail") == order)),
                    key=retention_level,
                )
                if not any(p.family == "retention" for p in series):
                    continue
                color = palette.series_color(k)
                dx = (k - 0.5 * (len(budgets) * len(orders) - 1)) * 2.5  # keep overlapping bars apart
                xs = [retention_level(p) + dx for p in series]
                ys = [p.success for p in series]
                ls = "-" if order == "tail" else ":"
                ax.plot(xs, ys, color=color, ls=ls, lw=1.2, zorder=2)
                for x, p in zip(xs, series):
                    _errorbar(ax, x, p.success, *p.bar(interval), color=color,
                              marker=palette.family_style("retention").marker, zorder=3,
                              gid=f"point:{b}:{order}:{retention_level(p)}")
                label = f"{b}, {order}-first" if len(orders) > 1 or len(budgets) > 1 else f"{order}-first"
                handles.append(Line2D([], [], color=color, ls=ls, marker=palette.family_style("retention").marker,
                                      label=label, markersize=5))
                k += 1
        ax.set_xticks([0, 25, 50, 75, 100])
        ax.set_xlim(-8, 108)
        ax.set_xlabel("encoder blocks kept at full precision (%)")
        _success_axis(ax)
        ax.set_title(n_text(ladder), fontsize=6.5, color="#444444")
        _fit_width(fig, lambda n: fig.legend(handles=handles, frameon=False, loc="outside lower center", ncol=n),
                   min(3, len(handles)))
    return fig


# --- (6) bit ladder ------------------------------------------------------------------------------------


def bit_ladder_figure(points: Sequence[FrontierPoint], axes=None, *, interval: str = "episodes") -> Figure:
    """Uniform and mixed success over bit widths (high to low), one panel per budget; fp as a band."""
    ladder = [p for p in points if p.family in ("uniform", "mixed") and p.predictor_bits is not None]
    if not ladder:
        raise ValueError("bit ladder: no uniform or mixed variant")
    groups = _by_budget(ladder)
    full = {b: [p for p in points if p.family == "full" and p.budget == b] for b in groups}
    all_bits = sorted({p.predictor_bits for p in ladder}, reverse=True)
    with palette.report_style():
        fig, axs = _panels(len(groups), axes, width_per=3.2, height=2.9)
        for ax, (b, ps) in zip(axs, groups.items()):
            for fp in full[b][:1]:
                ax.axhspan(*fp.bar(interval), color="#000000", alpha=0.08, lw=0)
                ax.axhline(fp.success, color="#000000", lw=0.9, ls="--", label=f"{fp.variant}")
            for fam in ("uniform", "mixed"):
                series = sorted((p for p in ps if p.family == fam), key=lambda p: -p.predictor_bits)
                if not series:
                    continue
                st = palette.family_style(fam)
                off = -0.08 if fam == "uniform" else 0.08
                xs = [all_bits.index(p.predictor_bits) + off for p in series]
                ax.plot(xs, [p.success for p in series], color=st.color, lw=1.2, zorder=2)
                for x, p in zip(xs, series):
                    _errorbar(ax, x, p.success, *p.bar(interval), color=st.color, marker=st.marker, zorder=3,
                              gid=f"point:{b}:{p.variant}")
            ax.set_xticks(range(len(all_bits)))
            ax.set_xticklabels([f"{bits}" for bits in all_bits])
            ax.set_xlim(-0.5, len(all_bits) - 0.5)
            ax.set_xlabel("bits (predictor; encoder too for uniform)")
            _title(ax, f"budget {b}", ps + full[b][:1])
            _success_axis(ax)
        handles = [Line2D([], [], color=palette.family_style(f).color, marker=palette.family_style(f).marker,
                          label=palette.family_style(f).label, markersize=5) for f in ("uniform", "mixed")]
        if any(full.values()):
            handles.append(Line2D([], [], color="#000000", ls="--", label="full precision (band: CI)"))
        _fit_width(fig, lambda n: fig.legend(handles=handles, frameon=False, loc="outside lower center", ncol=n), len(handles))
    return fig


# --- (7) asymmetric allocation map ---------------------------------------------------------------------


def _group_bits(bits: int | None, family: str, group: str) -> float | None:
    """Bits of one group for the map; full-precision groups sit on the 'fp' row/column."""
    if bits is not None:
        return float(min(bits, 32))
    fp_groups = {"full": ("encoder", "predictor"), "mixed": ("encoder",)}
    return 32.0 if group in fp_groups.get(family, ()) else None


def allocation_map_figure(points: Sequence[FrontierPoint], axes=None) -> Figure:
    """Encoder bits against predictor bits; colour = success, marker area = size, stars on Pareto points.

    Only variants with one bit width per group are placed (retention ladders and custom maps are not).
    """
    cells = []
    for p in points:
        e = _group_bits(p.encoder_bits, p.family, "encoder")
        q = _group_bits(p.predictor_bits, p.family, "predictor")
        if e is not None and q is not None and p.family != "retention":
            cells.append((p, e, q))
    if not cells:
        raise ValueError("allocation map: no variant with per-group bit widths")
    budgets = sorted({p.budget for p, _, _ in cells}, key=budget_sort_key)
    ticks = sorted({e for _, e, _ in cells} | {q for _, _, q in cells})
    pos = {t: i for i, t in enumerate(ticks)}
    names = ["fp" if t >= 16 and t == 32 else ("fp16" if t == 16 else f"{int(t)}") for t in ticks]
    sizes = [p.size_mib for p, _, _ in cells if p.size_mib is not None]
    smax = max(sizes) if sizes else 1.0

    def area(s):
        return 40.0 if s is None else 30.0 + 320.0 * (s / smax)

    with palette.report_style():
        fig, axs = _panels(len(budgets), axes, width_per=3.3, height=3.2, sharey=True)
        sc = None
        for ax, b in zip(axs, budgets):
            here = [(p, e, q) for p, e, q in cells if p.budget == b]
            sc = ax.scatter([pos[e] for _, e, _ in here], [pos[q] for _, _, q in here],
                            c=[p.success for p, _, _ in here], s=[area(p.size_mib) for p, _, _ in here],
                            cmap="viridis", vmin=0, vmax=1, edgecolors="#333333", linewidths=0.5, zorder=3,
                            gid="cells")
            # the value in each cell: colour alone cannot tell 0.06 from 0.12
            shown: dict[tuple[float, float], list[float]] = {}
            for p, e, q in here:
                shown.setdefault((e, q), []).append(p.success)
            for (e, q), vals in shown.items():
                ax.text(pos[e], pos[q], "/".join(f"{v:.2f}" for v in vals), ha="center", va="center", fontsize=6,
                        color="white" if max(vals) < 0.55 else "#111111", zorder=4, gid="cell-value",
                        path_effects=[patheffects.withStroke(linewidth=1.2,
                                                             foreground="#111111" if max(vals) < 0.55 else "white")])
            star = [(p, e, q) for p, e, q in here if p.pareto]
            if star:  # a ring just outside the cell's own disc: the colour stays visible
                ax.scatter([pos[e] for _, e, _ in star], [pos[q] for _, _, q in star],
                           s=[(math.sqrt(area(p.size_mib)) + 5) ** 2 for p, _, _ in star], facecolor="none",
                           edgecolors="#111111", linewidths=1.0, zorder=2.5, gid="pareto-stars")
            ax.set_xticks(range(len(ticks)))
            ax.set_xticklabels(names)
            ax.set_yticks(range(len(ticks)))
            ax.set_yticklabels(names)
            ax.set_xlim(-0.6, len(ticks) - 0.4)
            ax.set_ylim(-0.6, len(ticks) - 0.4)
            ax.set_xlabel("encoder bits")
            _title(ax, f"budget {b}", [p for p, _, _ in here])
            ax.set_aspect("equal", adjustable="box")
        axs[0].set_ylabel("predictor bits")
        cb = fig.colorbar(sc, ax=axs, shrink=0.85, pad=0.02)
        cb.set_label("success rate")
        handles = [Line2D([], [], ls="none", marker="o", markersize=math.sqrt(area(s)), markerfacecolor="#bbbbbb",
                          markeredgecolor="#333333", markeredgewidth=0.5, label=f"{_mib_label(s)} MiB")
                   for s in size_ticks(smax)]
        handles.append(Line2D([], [], ls="none", marker="o", markersize=9, markerfacecolor="none",
                              markeredgecolor="#111111", label="Pareto (ring)"))
        _fit_width(fig, lambda n: fig.legend(handles=handles, frameon=False, loc="outside lower center", ncol=n,
                                             fontsize=7.5, columnspacing=1.6), len(handles))
    return fig


def size_ticks(smax: float) -> list[float]:
    """Up to three distinct round sizes (1, 2 or 5 x 10^k) for a marker-area legend, the largest <= smax."""
    if not smax > 0:
        return []
    out: list[float] = []
    k = math.floor(math.log10(smax))
    cands = sorted({m * 10.0 ** e for e in range(k - 2, k + 1) for m in (1, 2, 5) if m * 10.0 ** e <= smax})
    for c in reversed(cands):
        if not out or c <= out[-1] / 2:  # clearly different areas, never two equal labels
            out.append(c)
        if len(out) == 3:
            break
    return sorted(out)


def _mib_label(x: float) -> str:
    return f"{x:g}"


# --- (4) difficulty-conditioned success -----------------------------------------------------------------


def difficulty_figure(bins: Sequence[Any], families: dict[str, str] | None = None, axes=None) -> Figure:
    """Grouped bars: success per variant in each start-goal distance bin, one panel per budget.

    Args:
        bins: mbq.stats.bins.BinsResult per budget.
        families: variant hash -> family, for the colours (unknown hashes draw as custom).
    """
    bins = [b for b in bins if b.cells]
    if not bins:
        raise ValueError("difficulty figure: no bins")
    families = families or {}
    bins = sorted(bins, key=lambda b: budget_sort_key(b.budget))
    order: list[tuple[str, str]] = []
    for b in bins:
        for c in b.cells:
            if (c.variant, families.get(c.variant_hash, "custom")) not in order:
                order.append((c.variant, families.get(c.variant_hash, "custom")))
    colors = palette.variant_colors(order)
    with palette.report_style():
        fig, axs = _panels(len(bins), axes, width_per=3.4, height=3.0)
        for ax, b in zip(axs, bins):
            names = []
            for c in b.cells:
                if c.variant not in names:
                    names.append(c.variant)
            w = 0.8 / max(len(names), 1)
            for j, name in enumerate(names):
                cells = sorted((c for c in b.cells if c.variant == name), key=lambda c: c.bin)
                xs = [c.bin + (j - (len(names) - 1) / 2) * w for c in cells]
                ys = [c.success if c.success is not None else 0.0 for c in cells]
                ax.bar(xs, ys, width=w * 0.92, color=colors[name], edgecolor="white", linewidth=0.4,
                       label=name, gid=f"bars:{b.budget}:{name}")
                lo = [y - (c.ci_low if c.ci_low is not None else y) for y, c in zip(ys, cells)]
                hi = [(c.ci_high if c.ci_high is not None else y) - y for y, c in zip(ys, cells)]
                ax.errorbar(xs, ys, yerr=[lo, hi], fmt="none", ecolor="#333333", elinewidth=0.7, capsize=1.5,
                            zorder=3, gid=f"ci:{b.budget}:{name}")
                for x, c in zip(xs, cells):
                    if c.success == 0:  # a zero-height bar is invisible: say it is a measured zero
                        ax.text(x, -0.005, "0", ha="center", va="top", fontsize=6, color=colors[name])
            ax.set_xticks(range(b.n_bins))
            ax.set_xticklabels([f"{_bin_name(i, b.n_bins)}\n{b.edges[i]:.0f}–{b.edges[i + 1]:.0f} px\nn={b.units_per_bin[i]}"
                                for i in range(b.n_bins)])
            ax.grid(axis="x", visible=False)
            ax.set_title(f"budget {b.budget}", pad=12)
            ax.text(0.5, 1.01, "n: episodes per variant in the bin; bars: Wilson CI", transform=ax.transAxes,
                    ha="center", va="bottom", fontsize=6.5, color="#444444")
            ax.set_xlabel("start-goal distance bin")
            ax.set_ylim(-0.05, 1.08)
            ax.set_ylabel("success rate")
        handles, labels = [], []
        for ax in axs:
            for h, l in zip(*ax.get_legend_handles_labels()):
                if l not in labels:
                    handles.append(h)
                    labels.append(l)
        _fit_width(fig, lambda n: fig.legend(handles, labels, loc="outside lower center", ncol=n, frameon=False),
                   min(len(labels), 5))
    return fig


def _bin_name(i: int, k: int) -> str:
    if k == 2:
        return ("near", "far")[i]
    if k == 3:
        return ("near", "middle", "far")[i]
    return f"bin {i + 1}"


# --- (5) mechanistic scatter ------------------------------------------------------------------------------

SIGNAL_LABELS = {
    "final_dist": "final state distance (px)",
    "div_visual_emb": "visual-embedding divergence",
    "div_proprio_emb": "proprio-embedding divergence",
}


def mechanistic_figure(
    mech: Any,
    runs: Sequence[Any],
    families: dict[str, str] | None = None,
    *,
    signals: Sequence[str] | None = None,
    axes=None,
) -> Figure:
    """Run-level success against each divergence signal, with the run- and episode-level Spearman rho.

    Signals that define success (final distance) get no panel: their correlation is guaranteed. No line
    is fitted (the runs are not independent); the statistics printed are rho over runs (bootstrap over
    runs) and rho over episodes (cluster bootstrap over seeds), with their n. Markers are hollow, so
    points of different families at the same place stay visible.

    Args:
        mech: mbq.stats.mech.MechResult (rho, CI and n per signal are taken from it).
        runs: the run-level records the result was computed on, already deduplicated by mbq.stats.
        families: variant hash -> family.
        signals: which signals get a panel (default: every non-definitional signal with a defined rho).
    """
    from mbq.stats.mech import MIN_CLUSTERS, run_signal

    families = families or {}
    rows = {r.signal: r for r in mech.rows}
    wanted = list(signals) if signals is not None else [
        r.signal for r in mech.rows if r.rho is not None and not r.definitional]
    wanted = [s for s in wanted if s in rows]
    if not wanted:
        raise ValueError("mechanistic figure: no non-definitional signal with a defined correlation")
    budgets = set(mech.budgets)
    lv = f"{100 * mech.level:g}%"
    with palette.report_style():
        fig, axs = _panels(len(wanted), axes, width_per=3.4, height=3.1)
        fams_seen = []
        for ax, s in zip(axs, wanted):
            pts = [(run_signal(r, s), r.success_rate, families.get(r.variant_hash, "custom"))
                   for r in runs if r.budget in budgets]
            pts = _spread_coinciding([p for p in pts if p[0] is not None])
            for fam in sorted({f for _, _, f in pts}, key=lambda f: _FAMILY_ORDER.get(f, 99)):
                st = palette.family_style(fam)
                xs = [x for x, _, f in pts if f == fam]
                ys = [y for _, y, f in pts if f == fam]
                ax.scatter(xs, ys, facecolors="none", edgecolors=st.color, marker=st.marker, s=26, linewidths=0.9,
                           alpha=0.85, zorder=3, gid=f"points:{s}:{fam}")
                fams_seen.append(fam)
            row = rows[s]
            lines = []
            if row.rho is not None:
                ci = f" [{row.ci_low:.2f}, {row.ci_high:.2f}]" if row.ci_low is not None else ""
                lines.append(f"runs: ρ = {row.rho:.2f}{ci}, n = {row.n_points}")
            if row.ep_rho is not None:
                ci = f" [{row.ep_ci_low:.2f}, {row.ep_ci_high:.2f}]" if row.ep_ci_low is not None else ""
                if row.ep_ci_low is None and row.n_clusters < MIN_CLUSTERS:
                    ci = f", no CI (< {MIN_CLUSTERS} seeds)"
                lines.append(f"episodes: ρ = {row.ep_rho:.2f}{ci}")
                lines.append(f"n = {row.n_episodes} episodes, {row.n_clusters} seeds")
            ax.set_title("\n".join(lines), fontsize=6.5, loc="left", color="#222222")
            ax.set_xlabel(SIGNAL_LABELS.get(s, s))
            _success_axis(ax, "run-level success rate")
        _family_legend(fig, fams_seen, loc="outside lower center", ncol=min(3, len(set(fams_seen))), hollow=True)
        fig.text(0.0, 0.0, f"Spearman ρ, {lv} CIs: runs bootstrapped over runs; episodes over whole seeds",
                 fontsize=6, color="#444444", ha="left", va="bottom")
    return fig


_SAME_FRAC = 0.012  # markers closer than this share of each axis' range would hide one another


def _spread_coinciding(pts: list[tuple[float, float, str]]) -> list[tuple[float, float, str]]:
    """Points (x, y, family) with markers that would coincide spread sideways, symmetrically about their
    place, by a marker's width each (a deterministic jitter: every run stays visible and countable)."""
    if len(pts) < 2:
        return pts
    xs = [x for x, _, _ in pts]
    ys = [y for _, y, _ in pts]
    xr = (max(xs) - min(xs)) or max(1.0, abs(xs[0]))
    yr = (max(ys) - min(ys)) or 1.0
    groups: list[list[int]] = []
    for i in sorted(range(len(pts)), key=lambda k: (pts[k][1], pts[k][0])):
        for g in groups:
            x0, y0, _ = pts[g[0]]
            if abs(pts[i][0] - x0) < _SAME_FRAC * xr and abs(pts[i][1] - y0) < _SAME_FRAC * yr:
                g.append(i)
                break
        else:
            groups.append([i])
    out = list(pts)
    for g in groups:
        k = len(g)
        for j, i in enumerate(g):
            x, y, f = pts[i]
            out[i] = (x + (j - (k - 1) / 2) * 1.5 * _SAME_FRAC * xr, y, f)
    return out


# --- (8) forest plot ------------------------------------------------------------------------------------


def forest_figure(results: Sequence[Any], families: dict[str, str] | None = None, ax: Axes | None = None, *,
                  p_holm: Sequence[float | None] | None = None) -> Figure:
    """Paired deltas (A - B success) with their score CIs, one row per comparison and budget.

    Each CI has end caps, so a narrow one stays visible; colour follows variant A's family and a legend
    names the families; the right-hand column gives delta [CI], the p and the pairs n.

    Args:
        results: mbq.stats.paired.PairedResult objects, in display order (top to bottom).
        families: variant hash -> family (row colour follows variant A).
        p_holm: (len(results),) Holm-adjusted p per result, printed instead of the raw sign-test p (the
            report always passes them: a raw p beside many comparisons overstates the evidence).
    """
    if p_holm is not None and len(p_holm) != len(results):
        raise ValueError("forest plot: one Holm p per result")
    adj = {id(r): p for r, p in zip(results, p_holm)} if p_holm is not None else {}
    rows = [r for r in results if r.stats.delta is not None]
    if not rows:
        raise ValueError("forest plot: no comparison with paired units")
    families = families or {}
    n = len(rows)
    lv = f"{100 * rows[0].stats.level:g}%"
    with palette.report_style():
        if ax is None:
            fig, ax = palette.subplots(figsize=(MAX_WIDTH_IN, max(2.6, 0.26 * n + 1.4)), layout="constrained")
        fig = ax.figure
        ys = np.arange(n)[::-1]
        fams = []
        for y, r in zip(ys, rows):
            fam = families.get(r.hash_a, "custom")
            fams.append(fam)
            st = palette.family_style(fam)
            s = r.stats
            pooled = r.budget == "pooled"
            ax.errorbar([s.delta], [y], xerr=[[s.delta - s.ci_low], [s.ci_high - s.delta]], fmt="none",
                        ecolor=st.color, elinewidth=1.4 if pooled else 1.0, capsize=2.5, zorder=2)
            ax.scatter([s.delta], [y], color=st.color, marker="D" if pooled else st.marker, s=28 if pooled else 20,
                       edgecolors="white", linewidths=0.4, zorder=3, gid=f"delta:{r.variant_a}:{r.variant_b}:{r.budget}")
        ax.axvline(0, color="#555555", lw=0.8, zorder=1)
        for k in range(1, n):  # a faint rule between comparisons (rows of one comparison stay together)
            if (rows[k].variant_a, rows[k].variant_b) != (rows[k - 1].variant_a, rows[k - 1].variant_b):
                ax.axhline(ys[k] + 0.5, color="#dddddd", lw=0.6, zorder=0)
        ax.set_yticks(ys)
        ax.set_yticklabels([f"{r.variant_a} vs {r.variant_b} · {r.budget}" for r in rows], fontsize=7)
        ax.set_ylim(-0.7, n - 0.3)
        ax.grid(axis="y", visible=False)
        lim = max(0.25, max(max(abs(r.stats.ci_low), abs(r.stats.ci_high)) for r in rows) * 1.08)
        ax.set_xlim(-lim, lim)
        ax.set_xlabel(f"paired success difference, A − B ({lv} score CI over shared pairs)")
        # numbers as a right-hand column, outside the data area, so they never collide with whiskers
        for y, r in zip(ys, rows):
            s = r.stats
            p_txt = f"p(Holm){_p(adj[id(r)])}" if adj.get(id(r)) is not None else f"p{_p(s.p_sign)}"
            ax.annotate(f"{s.delta:+.2f} [{s.ci_low:+.2f}, {s.ci_high:+.2f}]  {p_txt}  n={s.n_units}",
                        (1.0, y), xycoords=("axes fraction", "data"), xytext=(6, 0), textcoords="offset points",
                        va="center", ha="left", fontsize=6.5, family="monospace")
        _family_legend(fig, fams, loc="outside lower center", ncol=min(4, len(set(fams))),
                       title="colour and marker: family of variant A", title_fontsize=7)
    return fig


def _p(p: float) -> str:
    return "<0.001" if p < 0.001 else f"={p:.3f}"
