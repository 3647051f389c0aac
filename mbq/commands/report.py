"""`mbq report`: every table and figure of the study, generated from the registry.

The only place the report touches the registry: records are read here and handed to the pure
builders in mbq.report, which compute every number through mbq.stats.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from mbq.commands.common import (DEFAULT_DB, DbOption, check_writable_dir, console, err_console, known_budget, no_results,
                                 pick_source)
from mbq.errors import ConfigError, UnknownNameError

SourceOpt = Annotated[
    str | None,
    typer.Option("--source", help="Whose results: 'mbq' (this registry's runs) or an imported source "
                                  "('import:NAME' or NAME). Needed only when the registry holds several."),
]
ModelFilterOpt = Annotated[
    str | None,
    typer.Option("--model", "-m", help="Only runs of this model (name or weight hash); sizes are of this model."),
]
LevelOpt = Annotated[
    float,
    typer.Option("--level", min=0.5, max=0.999, help="Confidence level of every interval (e.g. 0.9, 0.95, 0.99)."),
]
BudgetsOpt = Annotated[
    list[str] | None,
    typer.Option("--budget", "-b", help="Only these budgets (repeat the option); default: every budget with results."),
]


def load_inputs(db: Path | None, source: str | None, model: str | None, budgets: list[str] | None, **settings):
    """Read one source's records from the registry into ReportInputs (read-only)."""
    from mbq.db import open_registry
    from mbq.report.data import ReportInputs

    reg = open_registry(db if db is not None else DEFAULT_DB, readonly=True)
    try:
        present = reg.sources()
        src = pick_source(present, source)
        kw = {"source": src}
        if model is not None:
            if not src == "mbq":
                raise ConfigError("--model filters this registry's own runs; imported sources have no model")
            kw["model"] = model
        episodes = reg.episode_records(**kw)
        from mbq.stats import has_noise_reps

        every_rep = reg.episode_records(**kw, noise_rep=None) if src == "mbq" else []
        rep_episodes = every_rep if has_noise_reps(every_rep) else []
        runs = reg.run_records(**kw)
        variants = reg.variant_infos(model=model) if src == "mbq" else reg.variant_infos(source=src)
        prov = reg.provenance(source=src)
    finally:
        reg.close()
    have = {r.budget for r in episodes} | {r.budget for r in runs}
    for b in budgets or []:
        if b not in have:
            if known_budget(b):
                raise no_results("budget", b, src, sorted(have), f"mbq plan --variant fp32 --budget {b}")
            raise UnknownNameError("budget", b, sorted(have), hint=f"budgets with results in {src}")
    hashes = {r.variant_hash for r in episodes} | {r.variant_hash for r in runs}
    return ReportInputs(
        episodes=episodes, runs=runs, variants=[v for v in variants if v.content_hash in hashes], provenance=prov,
        budgets=budgets or None, source=src, rep_episodes=rep_episodes, model_name=model, **settings,
    )


def _piece_help() -> str:
    from mbq.report.catalog import FIGURES, TABLES  # light: keeps matplotlib out of CLI start-up

    return (f"Pieces for --only: tables {', '.join(TABLES)}; figures {', '.join(FIGURES)}.")


def _report_help() -> str:
    from mbq.report.catalog import FIGURES, TABLES

    return (f"Write the study report: {len(TABLES)} tables, {len(FIGURES)} figures and a provenance section, all "
            "from the registry (Markdown unless --latex).\n\nSections whose data is missing are skipped with a note "
            "naming the command that would produce it.\n\n" + _piece_help())


def report(
    latex: Annotated[bool, typer.Option("--latex", help="Write main.tex (booktabs tables, PDF figures).")] = False,
    markdown: Annotated[bool, typer.Option("--markdown", help="Write report.md with 300-dpi PNG figures (the default).")] = False,
    out: Annotated[Path | None, typer.Option("--out", "-o", file_okay=False,
                                             help="Output folder (default ./report). With --only TABLE and no "
                                                  "--out, the table is printed to stdout.")] = None,
    only: Annotated[str | None, typer.Option("--only", help="Build one table or figure (names in the description above).")] = None,
    compile_pdf: Annotated[bool, typer.Option("--compile", help="Compile main.tex with pdflatex (needs --latex).")] = False,
    source: SourceOpt = None,
    model: ModelFilterOpt = None,
    budget: BudgetsOpt = None,
    title: Annotated[str, typer.Option("--title", help="Report title.")] = "mbq study report",
    seed: Annotated[int, typer.Option("--seed", help="Bootstrap seed (recorded in the report).")] = 0,
    resamples: Annotated[int, typer.Option("--resamples", min=1, help="Bootstrap resamples.")] = 4000,
    level: LevelOpt = 0.95,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Write the study report (the help text is made by `_report_help`, from the catalog)."""
    from mbq.report.build import build_report, piece, render_table

    if latex and markdown:
        raise ConfigError("choose one format: --latex or --markdown (Markdown is the default)")
    fmt = "latex" if latex else "markdown"
    if only is not None:
        p = piece(only)
        if compile_pdf:
            raise ConfigError("--compile builds the whole report; drop --only")
        if p.kind == "table" and out is None:
            inputs = load_inputs(db, source, model, budget, title=title, seed=seed, n_resamples=resamples,
                                 level=level)
            sys.stdout.write(render_table(inputs, only, fmt))
            return
    out = out if out is not None else Path("report")
    check_writable_dir(out)
    inputs = load_inputs(db, source, model, budget, title=title, seed=seed, n_resamples=resamples, level=level)
    with err_console.status("building the report") as status:
        res = build_report(inputs, out, fmt, only=only, compile_pdf=compile_pdf,
                           on_piece=lambda k: status.update(f"building {k}"))
    for path in res.files:
        console.print(f"wrote {path}")
    if res.main is not None:
        console.print(f"[bold]report:[/bold] {res.main}")
    if res.pdf is not None:
        console.print(f"[bold]pdf:[/bold] {res.pdf}")
    for key, note in res.skipped:
        console.print(f"[yellow]skipped {key}:[/yellow] {note}")


def register(app: typer.Typer) -> None:
    """Add `mbq report` to the root app."""
    app.command("report", help=_report_help())(report)
