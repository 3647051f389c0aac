"""The report's tables, built from mbq.stats results and rendered by mbq.report.render.

Every number in a cell is a field of a stats result (or a size recorded with the variant); nothing
is recomputed here. Each builder returns a `Table` (LaTeX via `.to_latex()`, Markdown via `.to_markdown()`).
"""

from __future__ import annotations

from typing import Any, Sequence

from mbq.report.frontier import FrontierPoint
from mbq.report.render import Interval, Num, Table

TABLE_KEYS = ("baseline-effects", "core-outcomes", "paired-effects", "size-fairness", "matchups", "difficulty-bins", "frontier-table",
              "episodes-needed", "noise-split")

def level_text(level: float) -> str:
    """95 % as "95%" (the level every CI header and note names)."""
    return f"{100 * level:g}%"


def run_ci_note(level: float) -> str:
    """What the success columns of the outcome tables are (one sentence each, shared by the tables)."""
    lv = level_text(level)
    return (f"Success: mean of the seeds' success rates; n: episodes/seeds behind it. CI seeds: {lv} t-interval over "
            "the seed means with seeds − 1 degrees of freedom (* where every seed had the same rate: the Wilson "
            f"interval over the pooled episodes stands in, never a zero-width interval). CI episodes: {lv} Wilson "
            "score interval over the pooled episodes, the right one when seeds only draw start-goal pairs "
            "(mbq's own runs).")


def _n(p) -> str:
    return f"{p.n_episodes}/{p.n_seeds}"


def _seed_ci(p) -> Interval:
    return Interval(p.ci_low, p.ci_high, mark="*" if p.seeds_agree else "")


def _ep_ci(p) -> Interval:
    return Interval(p.ep_low, p.ep_high)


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
        cols += [f"{b} success", f"{b} n", f"{b} CI seeds", f"{b} CI episodes"]
    rows = []
    level = points[0].level if points else 0.95
    for h in sorted(by_var, key=lambda h: variant_sort_key(first[h])):
        p0 = first[h]
        row: list[Any] = [p0.variant, p0.family, _mib(p0.size_mib), _mib(p0.disk_mib)]
        for b in budgets:
            p = by_var[h].get(b)
            row += [None] * 4 if p is None else [Num(p.success), _n(p), _seed_ci(p), _ep_ci(p)]
        rows.append(row)
    return _without_empty(Table(
        key="core-outcomes",
        title="Core outcomes",
        caption="Planning success per budget and model size per variant.",
        columns=cols,
        rows=rows,
        align="ll" + "r" * (len(cols) - 2),
        notes=(run_ci_note(level), "Each variant's own episodes: where variants have different n, compare them "
               "in the paired-effects table, which uses shared units only.",
               "Size: the paper's idealised packed-size convention.", "Disk: bytes of mbq's packed artifact."),
    ), "Disk (MiB)")


def frontier_table(points: Sequence[FrontierPoint]) -> Table:
    """The frontier per budget: size (paper and disk), success, run-level CI and the Pareto flag."""
    from mbq.report.figures import budget_sort_key

    pts = sorted(points, key=lambda p: (budget_sort_key(p.budget), p.size_mib if p.size_mib is not None else 1e18, p.variant))
    rows, rules = [], set()
    for i, p in enumerate(pts):
        rows.append([p.budget, p.variant, p.family, _mib(p.size_mib), _mib(p.disk_mib), Num(p.success),
                     p.n_episodes, p.n_seeds, _seed_ci(p), _ep_ci(p), bool(p.pareto)])
        if i + 1 < len(pts) and pts[i + 1].budget != p.budget:
            rules.add(i)
    return _without_empty(Table(
        key="frontier-table",
        title="Success-size frontier",
        caption="Variants by size within each budget; Pareto marks the non-dominated points (smaller and more successful).",
        columns=["Budget", "Variant", "Family", "Size (MiB)", "Disk (MiB)", "Success", "Episodes", "Seeds",
                 "CI seeds", "CI episodes", "Pareto"],
        rows=rows,
        align="lllrrrrrrrc",
        rules_after=frozenset(rules),
        notes=(run_ci_note(pts[0].level if pts else 0.95).replace("n: episodes/seeds behind it. ", ""),
               "Variants without a recorded size are never on the frontier."),
    ), "Disk (MiB)")


def paired_note(level: float, reps: Sequence[int] = (), seeds: Sequence[int] = ()) -> str:
    """What the paired columns are: the shared units, the score CI and the bootstrap beside it.

    Table notes name commands without backticks: a table is meant to be pasted into a paper, where a
    typewriter font at note size may not exist as a vector font (pdflatex would render it with METAFONT).
    """
    boot = ""
    if reps:
        boot = (f" (the percentile bootstrap over units, {', '.join(map(str, sorted(set(reps))))} resamples, seed "
                f"{', '.join(map(str, sorted(set(seeds))))}, is in the output of mbq stats paired)")
    return ("Pairs: the (seed, episode) units both variants have; success of A and B, delta and CI use these "
            f"shared units only. CI: {level_text(level)} Tango score interval for a paired difference of "
            "proportions, which keeps its coverage when discordant pairs are few and is never zero-width"
            f"{boot}; p: exact two-sided sign test on the discordant pairs.")


def _power_cell(n_units: int) -> str:
    """The power a row's pairs had (mbq.stats.power.row_power at its stated default), '(low)' under 80 %."""
    from mbq.stats.power import row_power  # noqa: PLC0415

    pw = row_power(n_units)
    return f"{pw.power:.0%}" + ("" if pw.adequate else " (low)")


def power_note(n_units: Sequence[int]) -> str:
    """What the Power column is, and in words which rows could not have shown the default difference."""
    from mbq.stats.power import ADEQUATE_POWER, DEFAULT_DELTA, DEFAULT_DISCORDANCE, row_power  # noqa: PLC0415

    low = sorted({n for n in n_units if not row_power(n).adequate})
    text = (f"Power: exact sign-test power of the row's pairs to detect a {DEFAULT_DELTA:g} difference in success "
            f"at discordance {DEFAULT_DISCORDANCE:g} (a stated default, not the power of what was seen).")
    if low:
        text += (f" Rows marked (low) had under {ADEQUATE_POWER:.0%} power ({', '.join(map(str, low))} pairs): "
                 "there 'not significant' does not mean no effect; the study could not have told.")
    return text


def paired_effects_table(study_rows: Sequence[Any], extra: Sequence[Any] = (),
                         declared: Sequence[tuple[str, str]] = ()) -> Table:
    """Paired effects: n pairs, success of A and B on them, delta, score CI, sign-test p (raw and Holm), power.

    Args:
        study_rows: mbq.stats.study.StudyRow objects (the study's default comparisons, Holm over all).
        extra: further mbq.stats.paired.PairedResult objects (declared comparisons), Holm over them.
        declared: (A, B) pairs the study declared; a default row among them is marked declared too, every
            other default row exploratory.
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
            None if p_holm is None else Num(p_holm, kind="p"), _power_cell(s.n_units),
            "declared" if i >= len(study_rows) or (res.variant_a, res.variant_b) in set(map(tuple, declared))
            else "exploratory",
        ])
        if i + 1 < len(entries) and entries[i + 1][0].budget != res.budget:
            rules.add(i)
    level = entries[0][0].stats.level if entries else 0.95
    notes = [
        paired_note(level, [r.stats.n_resamples for r, _ in entries], [r.stats.seed for r, _ in entries]),
        "Holm: adjusted over all default comparisons together.",
        power_note([r.stats.n_units for r, _ in entries]),
        "Question: declared by the study file before it ran, or exploratory (every other comparison shown).",
    ]
    if extra:
        notes.append("Comparisons declared by the study (after the default ones) are a family of their own: "
                     "their Holm values are adjusted over the declared comparisons together.")
    return Table(
        key="paired-effects",
        title="Paired effects",
        caption="Paired success differences between variants on shared start-goal pairs.",
        columns=["Budget", "A", "B", "Pairs", "Succ. A", "Succ. B", "Delta", f"{level_text(level)} CI", "A only",
                 "B only", "p", "p (Holm)", "Power", "Question"],
        rows=rows,
        align="lll" + "r" * 10 + "l",
        rules_after=frozenset(rules),
        notes=tuple(notes),
    )


def baseline_effects_table(study_rows: Sequence[Any], baseline: str = "fp32") -> Table:
    """Every variant against the baseline on shared start-goal pairs: the report's first answer.

    Args:
        study_rows: mbq.stats.study.StudyRow objects of kind "vs_baseline" (A = the variant, B = the
            baseline), Holm-adjusted over these rows together.
        baseline: the baseline's name, for the header and notes.
    """
    rows, rules = [], set()
    for i, row in enumerate(study_rows):
        res, s = row.result, row.result.stats
        rows.append([
            res.budget, res.variant_a, s.n_units, Num(s.success_a), Num(s.success_b), Num(s.delta, 3),
            Interval(s.ci_low, s.ci_high, 3), s.a_only, s.b_only, Num(row.p_holm, kind="p"), _power_cell(s.n_units),
        ])
        if i + 1 < len(study_rows) and study_rows[i + 1].result.budget != res.budget:
            rules.add(i)
    level = study_rows[0].result.stats.level if study_rows else 0.95
    return Table(
        key="baseline-effects",
        title=f"Against {baseline}",
        caption=f"What each variant costs against {baseline}: paired success differences on the start-goal pairs "
                f"both have.",
        columns=["Budget", "Variant", "Pairs", "Success", f"{baseline}", f"Delta (variant - {baseline})",
                 f"{level_text(level)} CI", "Variant only", f"{baseline} only", "p (Holm)", "Power"],
        rows=rows,
        align="ll" + "r" * 9,
        rules_after=frozenset(rules),
        notes=(paired_note(level), f"p (Holm): the sign-test p adjusted over every comparison of this table "
               f"together (each variant against {baseline} at each budget); a negative delta is what "
               "quantizing costs.", power_note([r.result.stats.n_units for r in study_rows])),
    )


def size_fairness_table(pairs: Sequence[tuple[FrontierPoint, FrontierPoint, Any]], tolerance: float) -> Table:
    """Near-size variants side by side: sizes, then success of each and the delta on their shared units.

    Every success number of a row is computed on the same paired units (a row never mixes units); a
    pair without shared units shows its sizes only.

    Args:
        pairs: (A, B, PairedResult or None) per pair, A the smaller model, from near_size_pairs.
        tolerance: the size tolerance used to form the pairs (fraction of the larger size).
    """
    rows, rules = [], set()
    level = 0.95
    for i, (a, b, res) in enumerate(pairs):
        s = res.stats if res is not None else None
        if s is not None:
            level = s.level
        rows.append([
            a.budget, a.variant, _mib(a.size_mib), b.variant, _mib(b.size_mib),
            Num(b.size_mib / a.size_mib, 2) if a.size_mib else None,  # a ratio, not a size
            None if s is None else s.n_units, None if s is None else Num(s.success_a),
            None if s is None else Num(s.success_b), None if s is None else Num(s.delta, 3),
            None if s is None else Interval(s.ci_low, s.ci_high, 3),
        ])
        if i + 1 < len(pairs) and pairs[i + 1][0].budget != a.budget:
            rules.add(i)
    return Table(
        key="size-fairness",
        title="Size fairness",
        caption=f"Variants of different families within {tolerance:.0%} of each other's size, side by side.",
        columns=["Budget", "A (smaller)", "Size A", "B", "Size B", "B/A size", "Pairs", "Succ. A", "Succ. B",
                 "Delta A-B", f"{level_text(level)} CI"],
        rows=rows,
        align="ll" + "r" + "l" + "r" * 7,
        rules_after=frozenset(rules),
        notes=("Sizes in MiB (paper convention). " + paired_note(level),
               "A row without pairs has no shared units: plan both variants on the same goals and seeds."),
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


POWER_DELTAS = (0.10, 0.20)


def episodes_needed_table(rows: Sequence[tuple[str, int, int, float]], deltas: Sequence[float] = POWER_DELTAS,
                          alpha: float = 0.05, power: float = 0.8) -> Table:
    """Paired episodes an exact sign test needs for a given difference, at each budget's discordance rate.

    Args:
        rows: (budget, discordant pairs, pairs, discordance rate) from ReportData.episodes_needed.
    """
    from mbq.errors import MbqError
    from mbq.stats import required_units

    out = []
    for budget, k, n, q in rows:
        cells: list[Any] = [budget, f"{k}/{n}", Num(q)]
        for dlt in deltas:
            if dlt > q:
                cells.append(None)  # a difference larger than the discordance cannot occur
                continue
            try:
                cells.append(required_units(dlt, q, alpha=alpha, power=power).n_units)
            except MbqError:
                cells.append(None)
        out.append(cells)
    first = rows[0]
    eg = out[0][3] if out[0][3] is not None else None
    sentence = (f"At {first[0]}, where {first[3]:.0%} of the shared pairs were discordant, detecting a "
                f"{deltas[0]:.0%}-point difference with {power:.0%} power needs {eg} paired episodes."
                if eg is not None else "")
    return Table(
        key="episodes-needed",
        title="Episodes a difference needs",
        caption="How many paired episodes an exact two-sided sign test needs (alpha 0.05, power 80%) to detect a "
                "difference, at the discordance rate seen in this study's comparisons.",
        columns=["Budget", "Discordant/pairs", "Discordance"] + [f"n for {d:.0%}" for d in deltas],
        rows=out,
        align="lrr" + "r" * len(deltas),
        notes=(sentence + " Discordance: share of the shared pairs of the report's comparisons (each variant against "
               "the baseline, then the others) where exactly one variant "
               "succeeded; n: the smallest number of paired episodes whose exact power reaches 80% "
               "(mbq stats power --delta D --discordance Q); – where the difference exceeds the discordance.",),
    )


def noise_split_table(splits: Sequence[Any]) -> Table:
    """Goal-sampling and planner-noise variance of success (mbq.stats.variance.VarianceSplit objects)."""
    rows = []
    level = splits[0].level if splits else 0.95
    n_at = splits[0].n_floor if splits else 50
    for r in splits:
        rows.append([r.budget, r.variant, r.n_goals, r.n_reps, Num(r.success), Num(r.var_goal, 4),
                     Num(r.var_noise, 4), Num(r.share_noise), Interval(r.share_noise_low, r.share_noise_high),
                     Num(r.noise_sd_at_n, 3), Num(r.total_sd_at_n, 3)])
    return Table(
        key="noise-split",
        title="Noise split",
        caption="Variance of success split into goal sampling and planner noise, from the same goals planned "
                "with several planner noise seeds.",
        columns=["Budget", "Variant", "Goals", "Reps", "Success", "Var goal", "Var noise", "Noise share",
                 f"{level_text(level)} CI", f"Noise sd ({n_at} ep.)", f"Total sd ({n_at} ep.)"],
        rows=rows,
        align="ll" + "r" * 9,
        notes=("One-way random-effects ANOVA over the goals planned with every rep: var noise is the within-goal "
               "mean square (planner noise with the goal fixed), var goal (between - within) / reps. Sd at n: of a "
               "success rate over n episodes, one rep each; the noise sd is what rerunning the same goals with "
               "other noise seeds moves. CI: percentile bootstrap over goals.",),
    )
