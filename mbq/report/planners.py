"""The planner axis of a report: success per variant per planner, paired comparisons within a planner,
and the interaction (does a variant's drop against the baseline differ between planners?).

A budget's planner is read from its stored settings (provenance `budgets`; `planner` absent = CEM, as
every budget made before planners existed). The axis has one entry per budget, labelled with its
planner, so two budgets of one planner stay apart. The pieces raise Missing unless the records hold at
least two planners; with one, the report leaves them out (`NotApplicable`). Nothing here reads the database.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from mbq import stats
from mbq.report import palette
from mbq.report.data import Missing, ReportData
from mbq.report.render import Interval, Num, Table
from mbq.stats.interaction import InteractionResult, drop_interaction

PLANNER_ORDER = ("cem", "gd", "mppi")
class NotApplicable(Missing):
    """The records hold one planner: the planner pieces are left out of the report (not listed as missing)."""


_HINT = "plan the same variants under budgets of two planners, e.g. `mbq study run planners`"


def budget_planners(d: ReportData) -> dict[str, str]:
    """budget name -> planner ("cem" where the stored settings name none; "?" for imported budgets)."""
    known = (d.inputs.provenance or {}).get("budgets") or {}
    out = {}
    for b in sorted({r.budget for r in d.episodes}):
        fields = known.get(b)
        out[b] = str(fields.get("planner", "cem")) if isinstance(fields, dict) else "?"
    return out


@dataclass(frozen=True)
class PlannerCell:
    """One variant under one budget: pooled episodes, successes and their Wilson interval."""

    variant: str
    variant_hash: str
    budget: str
    planner: str
    n: int
    successes: int
    low: float
    high: float

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else float("nan")


class PlannerAxis:
    """The planner axis of one report's data (each part computed once)."""

    def __init__(self, d: ReportData):
        self.d = d
        planners = budget_planners(d)
        known = {b: p for b, p in planners.items() if p != "?"}
        if len(set(known.values())) < 2:
            raise NotApplicable(f"the records hold one planner only ({', '.join(sorted(set(known.values()))) or 'none'}); "
                          + _HINT)
        self.planners = known
        self.budgets = sorted(known, key=lambda b: (PLANNER_ORDER.index(known[b]) if known[b] in PLANNER_ORDER
                                                    else len(PLANNER_ORDER), b))
        base = d.index.get(d.inputs.baseline)
        if base is None:
            raise Missing(f"the baseline {d.inputs.baseline} has no episodes; " + _HINT)
        self.base = base
        # (variant hash, budget) -> {(seed, episode): success}, the first record of a unit kept
        self.outcomes: dict[tuple[str, str], dict[tuple[int, int], int]] = {}
        for r in d.episodes:
            if r.budget in known:
                self.outcomes.setdefault((r.variant_hash, r.budget), {}).setdefault((r.seed, r.episode), int(r.success))
        from mbq.report.figures import variant_sort_key

        have = {h for h, _ in self.outcomes}
        self.variants = sorted((v for v in d.index.variants if v.content_hash in have),
                               key=lambda v: variant_sort_key(_Sortable(v)))

    def label(self, budget: str) -> str:
        return f"{self.planners[budget]} ({budget})"

    @cached_property
    def cells(self) -> list[PlannerCell]:
        out = []
        for v in self.variants:
            for b in self.budgets:
                ys = self.outcomes.get((v.content_hash, b))
                if not ys:
                    continue
                n, k = len(ys), int(sum(ys.values()))
                lo, hi = stats.wilson_interval(k, n, level=self.d.inputs.level)
                out.append(PlannerCell(v.name, v.content_hash, b, self.planners[b], n, k, float(lo), float(hi)))
        return out

    @cached_property
    def within(self) -> list[tuple[str, Any, float]]:
        """(budget, PairedResult variant vs baseline, Holm p within that budget), per budget in axis order."""
        out = []
        for b in self.budgets:
            rows = []
            for v in self.variants:
                if v.content_hash == self.base.content_hash or (v.content_hash, b) not in self.outcomes:
                    continue
                if (self.base.content_hash, b) not in self.outcomes:
                    continue
                rows.append(stats.paired_result(self.d.episodes, v, self.base, b, seed=self.d.inputs.seed,
                                                n_resamples=self.d.inputs.n_resamples, level=self.d.inputs.level))
            ps = stats.holm([r.stats.p_sign for r in rows]) if rows else []
            out += [(b, r, float(p)) for r, p in zip(rows, ps)]
        return out

    @cached_property
    def interactions(self) -> list[tuple[str, str, str, InteractionResult]]:
        """(variant, budget A, budget B, interaction) for each quantized variant and each budget B of another
        planner than the first budget A of the axis (CEM's, when there is one)."""
        first = self.budgets[0]
        out = []
        for v in self.variants:
            if v.content_hash == self.base.content_hash:
                continue
            for b in self.budgets[1:]:
                if self.planners[b] == self.planners[first]:
                    continue
                keys = [(self.base.content_hash, first), (v.content_hash, first), (self.base.content_hash, b),
                        (v.content_hash, b)]
                if any(k not in self.outcomes for k in keys):
                    continue
                units = sorted(set.intersection(*(set(self.outcomes[k]) for k in keys)))
                arrs = [np.array([self.outcomes[k][u] for u in units], dtype=np.int64) for k in keys]
                res = drop_interaction(*arrs, seed=self.d.inputs.seed, n_resamples=self.d.inputs.n_resamples,
                                       level=self.d.inputs.level)
                out.append((v.name, first, b, res))
        if not out:
            raise Missing(f"no quantized variant shares its goals with {self.base.name} under two planners; " + _HINT)
        return out


class _Sortable:
    """A VariantInfo seen with the attribute names `variant_sort_key` reads."""

    def __init__(self, v):
        self.family, self.predictor_bits, self.encoder_bits = v.family, v.predictor_bits, v.encoder_bits
        self.retention_pct, self.variant = v.retention_pct, v.name


def axis_of(d: ReportData) -> PlannerAxis:
    """The report data's planner axis, built once per ReportData."""
    ax = getattr(d, "_planner_axis", None)
    if ax is None:
        ax = PlannerAxis(d)
        d._planner_axis = ax  # type: ignore[attr-defined]
    return ax


def planner_table(d: ReportData) -> Table:
    """Success per variant (rows) per budget of each planner (columns), with Wilson intervals."""
    ax = axis_of(d)
    by = {(c.variant_hash, c.budget): c for c in ax.cells}
    cols = ["variant"]
    for b in ax.budgets:
        cols += [f"{ax.label(b)} success", "interval", "n"]
    rows = []
    for v in ax.variants:
        row: list[Any] = [v.name]
        for b in ax.budgets:
            c = by.get((v.content_hash, b))
            row += [Num(c.rate, 2), Interval(c.low, c.high), Num(c.n, kind="i")] if c else [None, None, None]
        rows.append(row)
    within = {(r.hash_a, b): (r, p) for b, r, p in ax.within}
    notes = [f"interval: {100 * d.inputs.level:g}% Wilson over the pooled episodes of the variant at that budget"]
    for b in ax.budgets:
        parts = []
        for v in ax.variants:
            got = within.get((v.content_hash, b))
            if got:
                r, p = got
                parts.append(f"{v.name} {r.stats.delta:+.2f} [{r.stats.ci_low:+.2f}, {r.stats.ci_high:+.2f}], "
                             f"Holm p {p:.3g}, n {r.stats.n_units}")
        if parts:
            notes.append(f"{ax.label(b)}, paired against {ax.base.name} (variant − baseline, Tango interval, sign "
                         f"test Holm-adjusted within the planner): " + "; ".join(parts))
    return Table("planners", "Planners", "Success per variant under each planner.", cols, rows,
                 align="l" + "rlr" * len(ax.budgets), notes=notes)


def interaction_table(d: ReportData) -> Table:
    """Each variant's drop against the baseline under two planners, and their difference with its interval."""
    ax = axis_of(d)
    rows = []
    for name, a, b, r in ax.interactions:
        rows.append([name, ax.label(a), ax.label(b), Num(r.drop_a, 2), Num(r.drop_b, 2), Num(r.diff, 2),
                     Interval(r.ci_low, r.ci_high), Num(r.n_nonzero, kind="i"), Num(r.n_units, kind="i")])
    return Table("planner-interaction", "Planner interaction",
                 f"Does the drop against {ax.base.name} differ between planners?",
                 ["variant", "planner A", "planner B", "drop A", "drop B", "B − A", "interval", "units ≠ 0", "units"],
                 rows, align="lllrrrlrr",
                 notes=[f"drop: {ax.base.name} success − variant success on the start-goal pairs all four cells share; "
                        f"interval: {100 * d.inputs.level:g}% percentile bootstrap over those pairs "
                        f"({d.inputs.n_resamples} resamples, seed {d.inputs.seed}); units ≠ 0: pairs whose two drops differ"]
                 + _ste_note(ax))


def _ste_note(ax: PlannerAxis) -> list[str]:
    """The straight-through note, where a variant quantizes activations (w8a8) and a gradient planner ran."""
    ste = [v.name for v in ax.variants if "w8a8" in v.name]
    if not ste or "gd" not in ax.planners.values():
        return []
    return [f"{', '.join(ste)} quantize activations: under gd their gradients pass straight through the "
            "activation rounding (mbq.quant.w8a8), a surrogate of the true gradient, which is zero almost everywhere"]


def interaction_figure(d: ReportData, axes=None):
    """One row per quantized variant. Left: its drop (baseline − variant) under each planner with the paired
    Tango interval; right: the interaction (drop under B − drop under A, A the axis' first planner) with its
    bootstrap interval. Colours: the planners. Returns the figure."""
    ax = axis_of(d)
    inter = ax.interactions
    within = {(r.hash_a, b): r for b, r, _ in ax.within}
    names = list(dict.fromkeys(n for n, _, _, _ in inter))
    hashes = {v.name: v.content_hash for v in ax.variants}
    k = len(ax.budgets)
    offset = {b: -(j - (k - 1) / 2) * 0.22 for j, b in enumerate(ax.budgets)}  # the first planner on top
    color = {b: palette.series_color(j) for j, b in enumerate(ax.budgets)}
    with palette.report_style():
        if axes is None:
            fig, (left, right) = palette.subplots(1, 2, figsize=(6.8, 1.9 + 0.5 * max(len(names), 2)),
                                                  layout="constrained", sharey=True)
        else:
            left, right = axes
            fig = left.figure
        for i, name in enumerate(names):
            y = -i
            for b in ax.budgets:
                r = within.get((hashes[name], b))
                if r is None:
                    continue
                # drop = baseline − variant = −delta, so its interval is [−ci_high, −ci_low]
                drop, lo, hi = -r.stats.delta, -r.stats.ci_high, -r.stats.ci_low
                left.errorbar([drop], [y + offset[b]], xerr=[[drop - lo], [hi - drop]], fmt="o", color=color[b],
                              capsize=2, ms=4, label=ax.label(b) if i == 0 else None)
        for name, a, b, r in inter:
            if r.diff is None:
                continue
            y = -names.index(name) + offset[b]
            right.errorbar([r.diff], [y], xerr=[[r.diff - r.ci_low], [r.ci_high - r.diff]], fmt="s", color=color[b],
                           capsize=2, ms=4, label=f"{ax.planners[b]} − {ax.planners[a]}")
        left.set_yticks([-i for i in range(len(names))], names)
        left.set_ylim(-(len(names) - 1) - 0.5, 0.5)
        n_units = sorted({r.n_units for _, _, _, r in inter})
        pairs = f"{'/'.join(map(str, n_units))} pairs"
        for a_, title, xlabel in ((left, f"Drop against {ax.base.name}", f"{ax.base.name} − variant (success)"),
                                  (right, f"Interaction ({pairs})", "drop under B − drop under A")):
            a_.axvline(0, color="#888888", lw=0.8, ls="--")
            a_.set_xlabel(xlabel)
            a_.set_title(title)
        seen: dict[str, Any] = {}
        for a_ in (left, right):
            handles, labels = a_.get_legend_handles_labels()
            seen.update(zip(labels, handles))
        if seen and axes is None:  # one legend under both panels, where it hides no marker
            fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncols=min(len(seen), 5),
                       fontsize="small", frameon=False)
    return fig
