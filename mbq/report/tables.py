"""The report's tables, built from mbq.stats results and rendered by mbq.report.render.

Every number in a cell is a field of a stats result (or a size recorded with the variant); nothing
is recomputed here. Each builder returns a `Table` (LaTeX via `.to_latex()`, Markdown via `.to_markdown()`).
"""

from __future__ import annotations

from typing import Any, Sequence

from mbq.report.frontier import FrontierPoint
from mbq.report.render import Interval, Num, Table

TABLE_KEYS = ("core-outcomes", "paired-effects", "size-fairness", "matchups", "difficulty-bins", "frontier-table")

RUN_CI_NOTE = "Success: mean of run-level success over seeds; CI: mean ± 1.96 sd/√seeds, clipped to [0, 1]."


def _budgets(points: Sequence[Any]) -> list[str]:
    from mbq.report.figures import budget_sort_key

    return sorted({p.budget for p in points}, key=budget_sort_key)


def _mib(x: float | None) -> Num | None:
    return None if x is None else Num(x, kind="size")


def _without_empty(table: Table, column: str) -> Table:
    """The table without `column` when no row has a value in it (e.g. no artifact was written)."""
    from dataclasses import replace

    j = list(table.columns).index(column)
    if any(r[j] is not None for r in table.rows):
        return table
    align = table.alignment
    return replace(table, columns=[c for k, c in enumerate(table.columns) if k != j],
                   rows=[[c for k, c in enumerate(r) if k != j] for r in table.rows], align=align[:j] + align[j + 1:],
                   notes=tuple(n for n in table.notes if not n.startswith("Disk")))


def core_outcomes_table(points: Sequence[FrontierPoint]) -> Table:
    """Success per budget (run-level mean and CI) and size per variant, one row per variant."""
    from mbq.report.figures import variant_sort_key

    budgets = _budgets(points)
    by_var: dict[str, dict[str, FrontierPoint]] = {}
    first: dict[str, FrontierPoint] = {}
    for p in points:
        by_var.setdefault(p.variant_hash, {})[p.budget] = p
        first.setdefault(p.variant_hash, p)
    cols = ["Variant", "Family", "Size (MiB)", "Disk (MiB)"]
    for b in budgets:
        cols += [f"{b} success", f"{b} 95% CI", f"{b} seeds"]
    rows = []
    for h in sorted(by_var, key=lambda h: variant_sort_key(first[h])):
        p0 = first[h]
        row: list[Any] = [p0.variant, p0.family, _mib(p0.size_mib), _mib(p0.disk_mib)]
        for b in budgets:
            p = by_var[h].get(b)
            row += [None, None, None] if p is None else [Num(p.success), Interval(p.ci_low, p.ci_high), p.n_seeds]
        rows.append(row)
    return _without_empty(Table(
        key="core-outcomes",
        title="Core outcomes",
        caption="Planning success per budget and model size per variant.",
        columns=cols,
        rows=rows,
        align="ll" + "r" * (len(cols) - 2),
        notes=(RUN_CI_NOTE, "Size: the paper's idealised packed-size convention.", "Disk: bytes of mbq's packed artifact."),
    ), "Disk (MiB)")


def frontier_table(points: Sequence[FrontierPoint]) -> Table:
    """The frontier per budget: size (paper and disk), success, run-level CI and the Pareto flag."""
    from mbq.report.figures import budget_sort_key

    pts = sorted(points, key=lambda p: (budget_sort_key(p.budget), p.size_mib if p.size_mib is not None else 1e18, p.variant))
    rows, rules = [], set()
    for i, p in enumerate(pts):
        rows.append([p.budget, p.variant, p.family, _mib(p.size_mib), _mib(p.disk_mib), Num(p.success),
                     Interval(p.ci_low, p.ci_high), p.n_seeds, bool(p.pareto)])
        if i + 1 < len(pts) and pts[i + 1].budget != p.budget:
            rules.add(i)
    return _without_empty(Table(
        key="frontier-table",
        title="Success-size frontier",
        caption="Variants by size within each budget; Pareto marks the non-dominated points (smaller and more successful).",
        columns=["Budget", "Variant", "Family", "Size (MiB)", "Disk (MiB)", "Success", "95% CI", "Seeds", "Pareto"],
        rows=rows,
        align="lllrrrrrc",
        rules_after=frozenset(rules),
        notes=(RUN_CI_NOTE, "Variants without a recorded size are never on the frontier."),
    ), "Disk (MiB)")


def paired_effects_table(study_rows: Sequence[Any], extra: Sequence[Any] = ()) -> Table:
    """Paired effects: n pairs, success of A and B, delta, bootstrap CI, sign-test p (raw and Holm).

    Args:
        study_rows: mbq.stats.study.StudyRow objects (the study's default comparisons, Holm over all).
        extra: further mbq.stats.paired.PairedResult objects (declared comparisons), Holm over them.
    """
    from mbq.stats.multiple import holm  # noqa: PLC0415

    rows, rules = [], set()
    # the declared comparisons are their own family: Holm over them together
    extra_holm = holm([r.stats.p_sign for r in extra]) if extra else []
    entries = [(r.result, r.p_holm) for r in study_rows] + list(zip(extra, extra_holm))
    for i, (res, p_holm) in enumerate(entries):
        s = res.stats
        rows.append([
            res.budget, res.variant_a, res.variant_b, s.n_units, Num(s.success_a), Num(s.success_b),
            Num(s.delta, 3), Interval(s.ci_low, s.ci_high, 3), s.a_only, s.b_only, Num(s.p_sign, kind="p"),
            None if p_holm is None else Num(p_holm, kind="p"),
        ])
        if i + 1 < len(entries) and entries[i + 1][0].budget != res.budget:
            rules.add(i)
    seeds = {r.stats.seed for r, _ in entries}
    reps = {r.stats.n_resamples for r, _ in entries}
    notes = [
        "Delta = mean over paired units (seed, episode) of success(A) - success(B); CI: percentile bootstrap over "
        f"units ({', '.join(map(str, sorted(reps)))} resamples, seed {', '.join(map(str, sorted(seeds)))}); "
        "p: exact two-sided sign test on discordant pairs.",
        "Holm: adjusted over all default comparisons together.",
    ]
    if extra:
        notes.append("Comparisons declared by the study (after the default ones) are a family of their own: "
                     "their Holm values are adjusted over the declared comparisons together.")
    return Table(
        key="paired-effects",
        title="Paired effects",
        caption="Paired success differences between variants on shared start-goal pairs.",
        columns=["Budget", "A", "B", "Pairs", "Succ. A", "Succ. B", "Delta", "95% CI", "A only", "B only", "p", "p (Holm)"],
        rows=rows,
        align="lll" + "r" * 9,
        rules_after=frozenset(rules),
        notes=tuple(notes),
    )


def size_fairness_table(pairs: Sequence[tuple[FrontierPoint, FrontierPoint, Any]], tolerance: float) -> Table:
    """Near-size variants side by side: each pair's sizes, success and the paired delta (A - B).

    Args:
        pairs: (A, B, PairedResult or None) per pair, A the smaller model, from near_size_pairs.
        tolerance: the size tolerance used to form the pairs (fraction of the larger size).
    """
    rows, rules = [], set()
    for i, (a, b, res) in enumerate(pairs):
        s = res.stats if res is not None else None
        rows.append([
            a.budget, a.variant, _mib(a.size_mib), Num(a.success), b.variant, _mib(b.size_mib), Num(b.success),
            Num(b.size_mib / a.size_mib, 2) if a.size_mib else None,  # a ratio, not a size
            None if s is None else Num(s.delta, 3), None if s is None else Interval(s.ci_low, s.ci_high, 3),
            None if s is None else s.n_units,
        ])
        if i + 1 < len(pairs) and pairs[i + 1][0].budget != a.budget:
            rules.add(i)
    return Table(
        key="size-fairness",
        title="Size fairness",
        caption=f"Variants of different families within {tolerance:.0%} of each other's size, side by side.",
        columns=["Budget", "A (smaller)", "Size A", "Succ. A", "B", "Size B", "Succ. B", "B/A size", "Delta A-B",
                 "95% CI", "Pairs"],
        rows=rows,
        align="ll" + "rr" + "l" + "r" * 6,
        rules_after=frozenset(rules),
        notes=("Sizes in MiB (paper convention); success is run-level; delta and CI are paired over shared units "
               "(percentile bootstrap).",),
    )


def matchups_table(tables: Sequence[Any]) -> Table:
    """Contingency counts per comparison, per budget and pooled (mbq.stats.paired.MatchupTable objects)."""
    rows, rules = [], set()
    # a pooled row equal to the only budget's row says nothing new
    flat = [(t, r) for t in tables for r in t.rows if not (r.budget == "pooled" and len(t.rows) == 2)]
    for i, (t, r) in enumerate(flat):
        rows.append([f"{t.variant_a} vs {t.variant_b}", r.budget, r.n_units, r.a_only, r.b_only, r.both, r.neither,
                     Num(r.p_sign, kind="p")])
        if i + 1 < len(flat) and flat[i + 1][0] is not t:
            rules.add(i)
    return Table(
        key="matchups",
        title="Strict-replication matchups",
        caption="Paired episodes of each comparison: which variant alone succeeded, both, or neither.",
        columns=["Comparison (A vs B)", "Budget", "Paired", "A only", "B only", "Both", "Neither", "p"],
        rows=rows,
        align="llrrrrrr",
        rules_after=frozenset(rules),
        notes=("Pooled: units (budget, seed, episode) over the budgets listed; p: exact two-sided sign test.",),
    )


def difficulty_bins_table(bins: Sequence[Any]) -> Table:
    """Success per variant per start-goal distance bin (mbq.stats.bins.BinsResult per budget)."""
    from mbq.report.figures import _bin_name, budget_sort_key

    bins = sorted(bins, key=lambda b: budget_sort_key(b.budget))
    k = max(b.n_bins for b in bins)
    rows, rules = [], set()
    for b in bins:
        rows.append([b.budget, "distance (px)"] + [
            f"{b.edges[i]:.1f}-{b.edges[i + 1]:.1f} (n={b.units_per_bin[i]})" if i < b.n_bins else None for i in range(k)
        ])
        names = []
        for c in b.cells:
            if c.variant not in names:
                names.append(c.variant)
        for name in names:
            cells = {c.bin: c for c in b.cells if c.variant == name}
            rows.append(["", name] + [
                (f"{Num(cells[i].success).text()} ({cells[i].successes}/{cells[i].n})" if cells[i].success is not None else None)
                if i in cells else None for i in range(k)
            ])
        rules.add(len(rows) - 1)
    return Table(
        key="difficulty-bins",
        title="Difficulty bins",
        caption="Success by start-goal distance quantile bin; edges are shared by every variant of a budget.",
        columns=["Budget", "Variant"] + [_bin_name(i, k) if all(b.n_bins == k for b in bins) else f"bin {i + 1}" for i in range(k)],
        rows=rows,
        align="ll" + "r" * k,
        rules_after=frozenset(rules),
        notes=("Bins are quantiles of the initial distance over the union of the variants' units "
               "(first bin closed at the minimum); cells: success (successes/episodes).",),
    )
