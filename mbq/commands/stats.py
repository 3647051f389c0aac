"""`mbq stats`: paired statistics over the registry's results (the numbers come from mbq.stats)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import Enum
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, console
from mbq.errors import InputError, UnknownNameError

stats_app = typer.Typer(
    name="stats",
    help="Paired statistics: deltas with bootstrap CIs and sign tests, matchups, difficulty bins, mechanism, power.",
    no_args_is_help=True,
)

BudgetOpt = Annotated[str, typer.Option("--budget", "-b", help="A budget name (e.g. bA, bB) or 'all'.")]
SourceOpt = Annotated[
    str | None,
    typer.Option(
        "--source",
        help="Whose results: 'mbq' (this registry's own runs) or an imported source ('import:NAME' or NAME). "
        "Needed only when the registry holds several.",
    ),
]
SeedOpt = Annotated[int, typer.Option("--seed", help="Seed of the bootstrap (recorded in the output).")]
ResamplesOpt = Annotated[int, typer.Option("--resamples", min=1, help="Bootstrap resamples.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of tables.")]
ModelSel = Annotated[
    str | None, typer.Option("--model", "-m", help="This registry's runs of one model (name or weight hash), if it has several.")
]
GoalsSel = Annotated[str | None, typer.Option("--goals", help="This registry's runs on one goal set, if it has several.")]


class BinsChoice(str, Enum):
    auto = "auto"
    tertiles = "tertiles"
    halves = "halves"


# --------------------------------------------------------------------------------------------------
# loading (the only place this module touches the registry)


@dataclass
class _Data:
    source: str
    episodes: list
    runs: list | None
    index: Any  # mbq.stats.VariantIndex
    budgets: list[str]


def _pick_source(present: list[str], wanted: str | None) -> str:
    if wanted is not None:
        cand = [wanted, f"import:{wanted}"]
        for c in cand:
            if c in present:
                return c
        raise UnknownNameError("source", wanted, present, hint="sources with results in the registry")
    if not present:
        raise InputError("the registry has no results yet; run `mbq plan` or `mbq import outcomes FILE.csv` first")
    if len(present) > 1:
        raise InputError(
            f"the registry holds results of several sources ({', '.join(present)}); choose one with --source"
        )
    return present[0]


def _one_of(kind: str, option: str, found: set[str], wanted: str | None) -> None:
    """Statistics pair units of one model and one goal set; ask for a choice when there are several."""
    if wanted is None and len(found) > 1:
        raise InputError(
            f"this registry's own results come from several {kind}s ({', '.join(sorted(found))}); "
            f"units of different {kind}s are not comparable, so choose one with {option}"
        )


def _load(
    db, source: str | None, budget: str, *, runs: bool = False, model: str | None = None, goals: str | None = None
) -> _Data:
    from mbq.db import open_registry
    from mbq.stats import VariantIndex, budgets_of

    path = db if db is not None else DEFAULT_DB
    reg = open_registry(path, readonly=True)
    try:
        present = list(reg.sources())
        src = _pick_source(present, source)
        filters: dict[str, Any] = {"source": src}
        if src == "mbq":
            done = [r for r in reg.run_summaries() if r.n_done > 0]
            _one_of("model", "--model", {r.model for r in done}, model)
            _one_of("goal set", "--goals", {r.goal_set for r in done}, goals)
            filters.update(model=model, goal_set=goals)
        elif model is not None or goals is not None:
            raise InputError("--model and --goals select among this registry's own runs (--source mbq)")
        eps = reg.episode_records(**filters)
        rr = reg.run_records(**filters) if runs else None
        infos = reg.variant_infos(model=model) if src == "mbq" else reg.variant_infos(source=src)
    finally:
        close = getattr(reg, "close", None)
        if close:
            close()
    have = {r.variant_hash for r in eps} | {r.variant_hash for r in (rr or [])}
    index = VariantIndex.build([v for v in infos if v.content_hash in have], eps)
    budgets = sorted(set(budgets_of(eps)) | {r.budget for r in (rr or [])})
    if budget != "all":
        if budget not in budgets:
            raise UnknownNameError("budget", budget, ["all", *budgets], hint=f"budgets with results in {src}")
        budgets = [budget]
    return _Data(src, eps, rr, index, budgets)


# --------------------------------------------------------------------------------------------------
# formatting


def _f(x: float | None, nd: int = 3) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def _p(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.2e}" if x < 1e-3 else f"{x:.4f}"


def _ci(lo: float | None, hi: float | None) -> str:
    return "-" if lo is None or hi is None else f"[{lo:+.3f}, {hi:+.3f}]"


def _emit_json(payload: dict) -> None:
    typer.echo(json.dumps(payload, indent=2, sort_keys=False))


def _paired_table(title: str, results, a_label: str = "A", b_label: str = "B") -> Table:
    t = Table(title=title)
    for c, j in (
        ("budget", "left"), ("n", "right"), (f"success {a_label}", "right"), (f"success {b_label}", "right"),
        ("delta", "right"), ("95% CI", "right"), ("sign p", "right"), ("A-only", "right"), ("B-only", "right"),
        ("both", "right"), ("neither", "right"),
    ):
        t.add_column(c, justify=j)
    for r in results:
        s = r.stats
        t.add_row(
            escape(r.budget), str(s.n_units), _f(s.success_a), _f(s.success_b),
            "-" if s.delta is None else f"{s.delta:+.3f}", _ci(s.ci_low, s.ci_high), _p(s.p_sign),
            str(s.a_only), str(s.b_only), str(s.both), str(s.neither),
            style="bold" if r.budget == "pooled" else None,
        )
    return t


def _meta(d: _Data, seed: int | None = None, resamples: int | None = None) -> dict:
    from mbq.stats import DUPLICATE_RULE

    m: dict[str, Any] = {"source": d.source, "budgets": d.budgets, "duplicate_rule": DUPLICATE_RULE}
    if seed is not None:
        m["bootstrap"] = {"seed": seed, "resamples": resamples, "method": "percentile", "level": 0.95}
    return m


def _boot_note(seed: int, resamples: int) -> str:
    return f"95% percentile bootstrap over paired units, {resamples} resamples, seed {seed}; sign test: exact two-sided binomial on discordant pairs"


# --------------------------------------------------------------------------------------------------
# commands


@stats_app.command("paired")
def paired(
    variant_a: Annotated[str, typer.Argument(metavar="A", help="Variant A (name, alias or content hash).")],
    variant_b: Annotated[str, typer.Argument(metavar="B", help="Variant B.")],
    budget: BudgetOpt = "all",
    source: SourceOpt = None,
    model: ModelSel = None,
    goals: GoalsSel = None,
    seed: SeedOpt = 0,
    resamples: ResamplesOpt = 4000,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Paired delta A - B with a bootstrap CI and the exact sign test, per budget and pooled."""
    from mbq.stats import compare_paired

    d = _load(db, source, budget, model=model, goals=goals)
    a, b = d.index.resolve(variant_a), d.index.resolve(variant_b)
    if a.content_hash == b.content_hash:
        raise InputError(f"{variant_a} and {variant_b} are one configuration (content hash {a.content_hash[:12]})")
    comp = compare_paired(d.episodes, a, b, budgets=d.budgets, pooled=len(d.budgets) > 1, seed=seed, n_resamples=resamples)
    if as_json:
        _emit_json({**_meta(d, seed, resamples), **comp.to_dict()})
        return
    console.print(_paired_table(escape(f"{a.name} (A) vs {b.name} (B)  [{d.source}]"), comp.results))
    console.print(_boot_note(seed, resamples))
    _unpaired_notes(comp.results)
    _rules_note(d.episodes, [r.budget for r in comp.per_budget])


def _rules_note(episodes, budgets) -> None:
    """Say why there is no pooled row when the budgets judge success under different rules."""
    from mbq.stats import mixed_rules

    mixed = mixed_rules(episodes, budgets) if len(budgets) > 1 else None
    if mixed:
        console.print(escape("not pooled: the budgets judge success under different rules (success_at/oracle_stop): "
                             + ", ".join(f"{b} {r or 'unrecorded'}" for b, r in sorted(mixed.items()))))


def _unpaired_notes(results) -> None:
    for r in results:
        if r.n_unpaired_a or r.n_unpaired_b:
            console.print(escape(
                f"{r.budget}: {r.n_unpaired_a} units only {r.variant_a} has and {r.n_unpaired_b} only "
                f"{r.variant_b} has are left out (no partner)"
            ))
        if r.n_duplicates_dropped:
            console.print(escape(f"{r.budget}: {r.n_duplicates_dropped} duplicate episode results dropped (first occurrence kept)"))


@stats_app.command("matchups")
def matchups_cmd(
    variant_a: Annotated[str, typer.Argument(metavar="A", help="Variant A.")],
    variant_b: Annotated[str, typer.Argument(metavar="B", help="Variant B.")],
    budget: BudgetOpt = "all",
    source: SourceOpt = None,
    model: ModelSel = None,
    goals: GoalsSel = None,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Contingency table (A-only wins, B-only wins, both succeed, both fail) per budget and pooled."""
    from mbq.stats import matchups

    d = _load(db, source, budget, model=model, goals=goals)
    a, b = d.index.resolve(variant_a), d.index.resolve(variant_b)
    if a.content_hash == b.content_hash:
        raise InputError(f"{variant_a} and {variant_b} are one configuration (content hash {a.content_hash[:12]})")
    tab = matchups(d.episodes, a, b, budgets=d.budgets)
    if as_json:
        _emit_json({**_meta(d), **tab.to_dict()})
        return
    t = Table(title=escape(f"matchups: {a.name} (A) vs {b.name} (B)  [{d.source}]"))
    for c in ("budget", "paired episodes", "A-only wins", "B-only wins", "both win", "both fail", "sign p"):
        t.add_column(c, justify="left" if c == "budget" else "right")
    for r in tab.rows:
        t.add_row(escape(r.budget), str(r.n_units), str(r.a_only), str(r.b_only), str(r.both), str(r.neither), _p(r.p_sign),
                  style="bold" if r.budget == "pooled" else None)
    console.print(t)
    _rules_note(d.episodes, [r.budget for r in tab.rows if r.budget != "pooled"])


@stats_app.command("bins")
def bins_cmd(
    variants: Annotated[list[str], typer.Argument(metavar="VARIANT...", help="Variants to compare (one or more).")],
    bins: Annotated[
        BinsChoice,
        typer.Option("--bins", help="auto = the protocol's tertiles at bA and halves at bB (tertiles elsewhere)."),
    ] = BinsChoice.auto,
    budget: BudgetOpt = "all",
    source: SourceOpt = None,
    model: ModelSel = None,
    goals: GoalsSel = None,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Success per variant by start-goal distance quantile bins (edges shared by all variants)."""
    from mbq.stats import difficulty_bins

    d = _load(db, source, budget, model=model, goals=goals)
    infos = []
    for v in variants:
        info = d.index.resolve(v)
        if info.content_hash not in {i.content_hash for i in infos}:
            infos.append(info)
    n = {BinsChoice.auto: None, BinsChoice.tertiles: 3, BinsChoice.halves: 2}[bins]
    hashes = {i.content_hash for i in infos}
    budgets = [b for b in d.budgets if any(r.budget == b and r.variant_hash in hashes for r in d.episodes)]
    if not budgets:
        raise InputError(f"none of {', '.join(variants)} has results at {', '.join(d.budgets)}")
    results = [difficulty_bins(d.episodes, infos, b, n) for b in budgets]
    if as_json:
        _emit_json({**_meta(d), "bins": [r.to_dict() for r in results]})
        return
    for r in results:
        t = Table(title=escape(f"difficulty bins at {r.budget} ({r.n_bins} quantile bins of the start-goal distance, {r.n_units} units)  [{d.source}]"))
        t.add_column("variant")
        for i in range(r.n_bins):
            lo, hi = r.edges[i], r.edges[i + 1]
            t.add_column(f"bin {i + 1}: {'[' if i == 0 else '('}{lo:.1f}, {hi:.1f}]", justify="right")
        for info in infos:
            cells = [c for c in r.cells if c.variant_hash == info.content_hash]
            t.add_row(escape(info.name), *(f"{_f(c.success, 2)} ({c.successes}/{c.n})" for c in cells))
        console.print(t)


@stats_app.command("mech")
def mech_cmd(
    budget: BudgetOpt = "all",
    source: SourceOpt = None,
    model: ModelSel = None,
    goals: GoalsSel = None,
    seed: SeedOpt = 0,
    resamples: ResamplesOpt = 4000,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Spearman rho between run-level success and each run-level divergence signal, with bootstrap CIs."""
    from mbq.stats import mechanistic

    d = _load(db, source, budget, runs=True, model=model, goals=goals)
    res = mechanistic(d.runs or [], budgets=d.budgets, seed=seed, n_resamples=resamples)
    if as_json:
        _emit_json({**_meta(d, seed, resamples), **res.to_dict()})
        return
    t = Table(title=escape(f"success vs divergence over {res.n_points} (variant, budget, seed) points at {', '.join(res.budgets)}  [{d.source}]"))
    for c in ("signal", "points", "Spearman rho", "95% CI", "p"):
        t.add_column(c, justify="left" if c == "signal" else "right")
    for r in res.rows:
        t.add_row(r.signal, str(r.n_points), _f(r.rho), _ci(r.ci_low, r.ci_high), _p(r.p_value))
    console.print(t)
    console.print(
        f"identical configurations count once ({res.n_duplicates_dropped} duplicate points dropped); "
        f"CI: percentile bootstrap over points, {resamples} resamples, seed {seed}"
    )


@stats_app.command("all")
def all_cmd(
    budget: BudgetOpt = "all",
    source: SourceOpt = None,
    model: ModelSel = None,
    goals: GoalsSel = None,
    seed: SeedOpt = 0,
    resamples: ResamplesOpt = 4000,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """The study's default comparisons (mixed vs uniform per bit width, asymmetric vs INT4) with Holm p."""
    from mbq.stats import study_table

    d = _load(db, source, budget, model=model, goals=goals)
    tab = study_table(d.episodes, d.index, budgets=d.budgets, seed=seed, n_resamples=resamples)
    if as_json:
        _emit_json({**_meta(d, seed, resamples), **tab.to_dict()})
        return
    if not tab.rows:
        console.print("no default comparison is possible: need mixed_intB with uniform_intB, or eEpP with uniform_int4/mixed_int4, at one budget")
        return
    t = Table(title=escape(f"default comparisons  [{d.source}]"))
    for c in ("A", "B", "budget", "n", "success A", "success B", "delta", "95% CI", "sign p", "Holm p"):
        t.add_column(c, justify="left" if c in ("A", "B", "budget") else "right")
    for row in tab.rows:
        r, s = row.result, row.result.stats
        t.add_row(escape(r.variant_a), escape(r.variant_b), escape(r.budget), str(s.n_units), _f(s.success_a), _f(s.success_b),
                  "-" if s.delta is None else f"{s.delta:+.3f}", _ci(s.ci_low, s.ci_high), _p(s.p_sign), _p(row.p_holm))
    console.print(t)
    console.print(_boot_note(seed, resamples) + f"; Holm adjustment over the {len(tab.rows)} rows")


@stats_app.command("power")
def power_cmd(
    delta: Annotated[float, typer.Option("--delta", help="Success difference to detect, P(A only) - P(B only).")],
    discordance: Annotated[
        float, typer.Option("--discordance", help="Share of units where exactly one variant succeeds.")
    ],
    alpha: Annotated[float, typer.Option("--alpha", help="Two-sided significance level.")] = 0.05,
    power: Annotated[float, typer.Option("--power", help="Wanted power.")] = 0.8,
    max_units: Annotated[int, typer.Option("--max-units", min=1, help="Search limit.")] = 20_000,
    as_json: JsonOpt = False,
) -> None:
    """Paired units an exact two-sided sign test needs to detect DELTA, computed exactly."""
    from mbq.stats import required_units

    res = required_units(delta, discordance, alpha=alpha, power=power, max_units=max_units)
    if as_json:
        _emit_json(res.to_dict())
        return
    console.print(
        f"[bold]{res.n_units}[/bold] paired units (exact power {res.achieved_power:.4f} >= {power} at alpha {alpha}, "
        f"two-sided), about {res.expected_discordant:.0f} discordant pairs; "
        f"P(A only) = {res.p_a_only:.3f}, P(B only) = {res.p_b_only:.3f}"
    )
    console.print(f"note: {res.note}")


def register(app: typer.Typer) -> None:
    """Add `mbq stats` to the root app."""
    app.add_typer(stats_app, name="stats")
