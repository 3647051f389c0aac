"""`mbq stats`: paired statistics over the registry's results (the numbers come from mbq.stats)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import Enum
from typing import Annotated, Any, Optional

import typer
from rich.markup import escape
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, console, known_budget, known_variant, no_results, pick_source
from mbq.errors import InputError, UnknownNameError

stats_app = typer.Typer(
    name="stats",
    help="Paired statistics: deltas with score and bootstrap CIs and sign tests, matchups, difficulty bins, "
         "mechanism, the noise split, power.",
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
LevelOpt = Annotated[
    float,
    typer.Option("--level", min=0.5, max=0.999, help="Confidence level of every interval (e.g. 0.9, 0.95, 0.99)."),
]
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
    devices: dict | None = None  # (variant hash, budget) -> the kinds of device its runs were planned on


def _one_of(kind: str, option: str, found: set[str], wanted: str | None) -> None:
    """Statistics pair units of one model and one goal set; ask for a choice when there are several."""
    if wanted is None and len(found) > 1:
        raise InputError(
            f"this registry's own results come from several {kind}s ({', '.join(sorted(found))}); "
            f"units of different {kind}s are not comparable, so choose one with {option}"
        )


def _load(
    db, source: str | None, budget: str, *, runs: bool = False, model: str | None = None, goals: str | None = None,
    all_reps: bool = False,
) -> _Data:
    from mbq.db import open_registry
    from mbq.stats import VariantIndex, budgets_of

    path = db if db is not None else DEFAULT_DB
    reg = open_registry(path, readonly=True)
    try:
        present = list(reg.sources())
        src = pick_source(present, source)
        filters: dict[str, Any] = {"source": src}
        devices: dict = {}
        if src == "mbq":
            from mbq.device import device_kind

            done = [r for r in reg.run_summaries() if r.n_done > 0]
            for r in done:
                devices.setdefault((r.variant_hash, r.budget), set()).update(
                    device_kind(m) for m in r.run.machines)
            _one_of("model", "--model", {r.model for r in done}, model)
            _one_of("goal set", "--goals", {r.goal_set for r in done}, goals)
            filters.update(model=model, goal_set=goals)
        elif model is not None or goals is not None:
            raise InputError("--model and --goals select among this registry's own runs (--source mbq)")
        eps = reg.episode_records(**filters, noise_rep=None if all_reps else 0)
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
            if known_budget(budget):
                raise no_results("budget", budget, src, budgets, f"mbq plan --variant fp32 --budget {budget}")
            raise UnknownNameError("budget", budget, ["all", *budgets], hint=f"budgets with results in {src}")
        budgets = [budget]
    return _Data(src, eps, rr, index, budgets, devices)


def _variant(d: _Data, name: str):
    """The variant with results called `name`; a known variant without results says how to plan it."""
    try:
        return d.index.resolve(name)
    except UnknownNameError:
        if known_variant(name):
            b = d.budgets[0] if len(d.budgets) == 1 else "bA"
            raise no_results("variant", name, d.source, d.index.names(), f"mbq plan --variant {name} --budget {b}") from None
        raise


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


def _lv(level: float) -> str:
    return f"{100 * level:g}%"


def _paired_table(title: str, results, level: float, a_label: str = "A", b_label: str = "B",
                  powers=None) -> Table:
    t = Table(title=title)
    for c, j in (
        ("budget", "left"), ("pairs", "right"), (f"success {a_label}", "right"), (f"success {b_label}", "right"),
        ("delta", "right"), (f"{_lv(level)} CI (score)", "right"), ("bootstrap CI", "right"), ("sign p", "right"),
        ("A-only", "right"), ("B-only", "right"), ("both", "right"), ("neither", "right"),
        *((("power", "right"),) if powers is not None else ()),
    ):
        t.add_column(c, justify=j)
    for i, r in enumerate(results):
        s = r.stats
        t.add_row(
            escape(r.budget), str(s.n_units), _f(s.success_a), _f(s.success_b),
            "-" if s.delta is None else f"{s.delta:+.3f}", _ci(s.ci_low, s.ci_high),
            _ci(s.boot_low, s.boot_high) if s.boot_low is not None or not s.n_units else "none*",
            _p(s.p_sign), str(s.a_only), str(s.b_only), str(s.both), str(s.neither),
            *((f"{powers[i].power:.0%}" + ("" if powers[i].adequate else " (low)"),) if powers is not None else ()),
            style="bold" if r.budget == "pooled" else None,
        )
    return t


def _power_notes(results, powers) -> None:
    """The power line under a paired table, and a sentence for every row under 80 %."""
    p0 = powers[0] if powers else None
    if p0 is None:
        return
    src = "declared with --delta/--discordance" if p0.declared else "the default (mbq.stats.power.DEFAULT_DELTA/DEFAULT_DISCORDANCE)"
    console.print(escape(f"power: exact sign-test power of each row's pairs to detect a {p0.delta:g} difference at "
                         f"discordance {p0.discordance:g}, alpha {p0.alpha:g} ({src}); not the power of what was seen"))
    for r, pw in zip(results, powers):
        if not pw.adequate:
            console.print(escape(f"{r.budget}: {pw.words()}"))


def _meta(d: _Data, seed: int | None = None, resamples: int | None = None, level: float | None = None) -> dict:
    from mbq.stats import DUPLICATE_RULE

    m: dict[str, Any] = {"source": d.source, "budgets": d.budgets, "duplicate_rule": DUPLICATE_RULE}
    if level is not None:
        m["level"] = level
    if seed is not None:
        m["bootstrap"] = {"seed": seed, "resamples": resamples, "method": "percentile", "level": level}
    return m


def _boot_note(seed: int, resamples: int, level: float) -> str:
    from mbq.stats import PAIRED_BOOT, PAIRED_SCORE

    return (f"pairs: the (seed, episode) units both variants have (only those are compared); "
            f"CI: {_lv(level)} {PAIRED_SCORE} (keeps its coverage with few discordant pairs); "
            f"bootstrap CI: {PAIRED_BOOT}, {resamples} resamples, seed {seed} (none*: it would have zero width, "
            "as with no discordant pair; the score CI stands); "
            "sign test: exact two-sided binomial on discordant pairs")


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
    level: LevelOpt = 0.95,
    delta: Annotated[
        Optional[float],
        typer.Option("--delta", min=0.001, max=1.0,
                     help="Smallest difference of interest the power column is for [default: 0.2, with discordance 0.25]."),
    ] = None,
    discordance: Annotated[
        Optional[float],
        typer.Option("--discordance", min=0.001, max=1.0,
                     help="Prior discordance rate for the power column (with --delta)."),
    ] = None,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Paired delta A - B with a score CI, a bootstrap CI and the exact sign test, per budget and pooled."""
    from mbq.stats import compare_paired
    from mbq.stats.power import row_power

    if (delta is None) != (discordance is None):
        raise InputError("give --delta and --discordance together (the power column is for that difference at that "
                         "discordance rate)")
    if delta is not None and delta > discordance:
        raise InputError(f"--delta {delta} cannot exceed --discordance {discordance}")

    d = _load(db, source, budget, model=model, goals=goals)
    a, b = _variant(d, variant_a), _variant(d, variant_b)
    if a.content_hash == b.content_hash:
        raise InputError(f"{variant_a} and {variant_b} are one configuration (content hash {a.content_hash[:12]})")
    comp = compare_paired(d.episodes, a, b, budgets=d.budgets, pooled=len(d.budgets) > 1, seed=seed,
                          n_resamples=resamples, level=level)
    powers = [row_power(r.stats.n_units, delta, discordance) for r in comp.results]
    if as_json:
        _emit_json({**_meta(d, seed, resamples, level), **comp.to_dict(),
                    "power": [{"budget": r.budget, **pw.to_dict(), "adequate": pw.adequate, "words": pw.words()}
                              for r, pw in zip(comp.results, powers)]})
        return
    console.print(_paired_table(escape(f"{a.name} (A) vs {b.name} (B)  [{d.source}]"), comp.results, level,
                                powers=powers))
    console.print(_boot_note(seed, resamples, level))
    _power_notes(comp.results, powers)
    _unpaired_notes(comp.results)
    _rules_note(d.episodes, [r.budget for r in comp.per_budget])
    _device_note(d, [a, b])


def _device_note(d: _Data, variants) -> None:
    """Say so when the compared episodes were planned on more than one kind of device (CPU and GPU
    answers differ by summation order, so such a pair is not the same computation twice)."""
    kinds = {}
    for v in variants:
        for b in d.budgets:
            got = (d.devices or {}).get((v.content_hash, b), set())
            if got:
                kinds[f"{v.name}/{b}"] = got
    every = set().union(*kinds.values()) if kinds else set()
    if len(every) > 1:
        console.print(escape("note: these episodes were planned on more than one kind of device ("
                             + "; ".join(f"{k}: {', '.join(sorted(x))}" for k, x in sorted(kinds.items()))
                             + "); a CPU's and a GPU's outcomes differ by summation order, so pairs across "
                               "devices mix two computations: plan both variants on one device to compare them"))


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
    a, b = _variant(d, variant_a), _variant(d, variant_b)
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
        info = _variant(d, v)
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
    level: LevelOpt = 0.95,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Spearman rho between success and each divergence signal: over runs, and over episodes with a cluster bootstrap over seeds."""
    from mbq.stats import mechanistic

    d = _load(db, source, budget, runs=True, model=model, goals=goals)
    from mbq.stats.mech import MIN_CLUSTERS

    res = mechanistic(d.runs or [], d.episodes, budgets=d.budgets, seed=seed, n_resamples=resamples, level=level)
    if as_json:
        _emit_json({**_meta(d, seed, resamples, level), **res.to_dict()})
        return
    lv = _lv(level)
    t = Table(title=escape(f"success vs divergence at {', '.join(d.budgets)}  [{d.source}]"))
    for c in ("signal", "runs", "run-level rho", f"{lv} CI", "p", "episodes", "seeds", "episode rho",
              f"{lv} CI (seeds)"):
        t.add_column(c, justify="left" if c == "signal" else "right")
    for r in res.rows:
        name = f"{r.signal} (definitional)" if r.definitional else r.signal
        t.add_row(name, str(r.n_points), _f(r.rho), _ci(r.ci_low, r.ci_high), _p(r.p_value), str(r.n_episodes),
                  str(r.n_clusters), _f(r.ep_rho),
                  _ci(r.ep_ci_low, r.ep_ci_high) if r.ep_rho is None or r.n_clusters >= MIN_CLUSTERS
                  else f"none (< {MIN_CLUSTERS} seeds)",
                  style="dim" if r.definitional else None)
    console.print(t)
    console.print(
        f"runs: (variant, budget, seed) points, identical configurations once ({res.n_duplicates_dropped} duplicate "
        f"points dropped), CI a percentile bootstrap over points; episode rho: over every episode (success 0/1), CI a "
        f"cluster bootstrap over seeds (whole seeds resampled; none with fewer than {MIN_CLUSTERS} seeds, too few "
        f"distinct resamples); {resamples} resamples, seed {seed}. "
        "definitional: success is defined from this signal (final distance below the success radius), so its "
        "correlation is guaranteed and says nothing about a mechanism."
    )


@stats_app.command("all")
def all_cmd(
    budget: BudgetOpt = "all",
    source: SourceOpt = None,
    model: ModelSel = None,
    goals: GoalsSel = None,
    seed: SeedOpt = 0,
    resamples: ResamplesOpt = 4000,
    level: LevelOpt = 0.95,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """The study's default comparisons (mixed vs uniform per bit width, asymmetric vs INT4) with Holm p."""
    from mbq.stats import study_table

    d = _load(db, source, budget, model=model, goals=goals)
    tab = study_table(d.episodes, d.index, budgets=d.budgets, seed=seed, n_resamples=resamples, level=level)
    if as_json:
        _emit_json({**_meta(d, seed, resamples, level), **tab.to_dict()})
        return
    if not tab.rows:
        console.print("no default comparison is possible: need mixed_intB with uniform_intB, or eEpP with uniform_int4/mixed_int4, at one budget")
        return
    t = Table(title=escape(f"default comparisons  [{d.source}]"))
    for c in ("A", "B", "budget", "pairs", "success A", "success B", "delta", f"{_lv(level)} CI (score)", "sign p", "Holm p"):
        t.add_column(c, justify="left" if c in ("A", "B", "budget") else "right")
    for row in tab.rows:
        r, s = row.result, row.result.stats
        t.add_row(escape(r.variant_a), escape(r.variant_b), escape(r.budget), str(s.n_units), _f(s.success_a), _f(s.success_b),
                  "-" if s.delta is None else f"{s.delta:+.3f}", _ci(s.ci_low, s.ci_high), _p(s.p_sign), _p(row.p_holm))
    console.print(t)
    console.print(_boot_note(seed, resamples, level) + f"; Holm adjustment over the {len(tab.rows)} rows")


@stats_app.command("variance")
def variance_cmd(
    variant: Annotated[str, typer.Argument(metavar="A", help="The variant (name, alias or content hash).")],
    budget: BudgetOpt = "all",
    source: SourceOpt = None,
    model: ModelSel = None,
    goals: GoalsSel = None,
    n_floor: Annotated[int, typer.Option("--at", min=1, help="Episodes at which to quote the sds of a success rate.")] = 50,
    seed: SeedOpt = 0,
    resamples: ResamplesOpt = 4000,
    level: LevelOpt = 0.95,
    as_json: JsonOpt = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Split the variance of A's success into goal sampling and planner noise (needs `mbq plan --noise-reps K`)."""
    from mbq.stats import variance_split

    d = _load(db, source, budget, model=model, goals=goals, all_reps=True)
    a = d.index.resolve(variant)
    budgets = [b for b in d.budgets if any(r.budget == b and r.variant_hash == a.content_hash for r in d.episodes)]
    if not budgets:
        raise InputError(f"{variant} has no episodes at {', '.join(d.budgets)}")
    res = [variance_split(d.episodes, a.content_hash, b, n_floor=n_floor, seed=seed, n_resamples=resamples,
                          level=level) for b in budgets]
    if as_json:
        _emit_json({**_meta(d, seed, resamples, level), "splits": [r.to_dict() for r in res]})
        return
    lv = _lv(level)
    t = Table(title=escape(f"variance of success of {a.name}: goal sampling vs planner noise  [{d.source}]"))
    for c in ("budget", "goals", "reps", "success", "var goal", "var noise", "noise share", f"{lv} CI",
              f"noise sd at {n_floor}", f"total sd at {n_floor}"):
        t.add_column(c, justify="left" if c == "budget" else "right")
    for r in res:
        t.add_row(escape(r.budget), str(r.n_goals), str(r.n_reps), _f(r.success), _f(r.var_goal, 4), _f(r.var_noise, 4),
                  _f(r.share_noise, 2), _ci(r.share_noise_low, r.share_noise_high), _f(r.noise_sd_at_n),
                  _f(r.total_sd_at_n))
    console.print(t)
    console.print(
        "one-way random-effects ANOVA over the goals planned with every rep: var noise = within-goal mean square "
        "(the planner's noise with the goal fixed), var goal = (between - within) / reps; sd at n: of a success "
        f"rate over n episodes, one rep each; CI: bootstrap over goals, {resamples} resamples, seed {seed}"
    )
    for r in res:
        if r.n_goals_left_out:
            console.print(escape(f"{r.budget}: {r.n_goals_left_out} goals with fewer than {r.n_reps} reps left out"))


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
