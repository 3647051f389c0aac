"""`mbq import`: bring results of other pipelines into the registry as external sources.

`import_app` is the Typer sub-app; other importers (e.g. `mbq import dinowm`) add their commands to it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, console
from mbq.errors import InputError

import_app = typer.Typer(
    name="import",
    help="Import results or checkpoints produced by other pipelines.",
    no_args_is_help=True,
)

_MAX_SHOWN = 20



@import_app.command("outcomes")
def outcomes(
    file: Annotated[
        Path,
        typer.Argument(
            exists=True, dir_okay=False, readable=True, metavar="FILE.csv",
            help="A CSV of the original DINO-MBQuant pipeline (per-episode outcomes, run summaries or "
            "mechanistic metrics; the format is told from its header).",
        ),
    ],
    summary: Annotated[
        Path | None,
        typer.Option("--summary", exists=True, dir_okay=False, readable=True, help="Run-summary CSV of the same run."),
    ] = None,
    mech: Annotated[
        Path | None,
        typer.Option("--mech", exists=True, dir_okay=False, readable=True, help="Mechanistic-metrics CSV of the same run."),
    ] = None,
    name: Annotated[
        str | None, typer.Option("--name", help="Source name in the registry (default: FILE's name).")
    ] = None,
    replace: Annotated[
        bool, typer.Option("--replace", help="Replace a source of the same name imported from other content.")
    ] = False,
    strict: Annotated[bool, typer.Option("--strict", help="Import nothing if any row does not parse.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Parse and report; write nothing.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the import report as JSON.")] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Import the original pipeline's outcomes as an external source, so stats, frontier and report work on them.

    Variants are identified by content hash: encfp16_0 and uniform_int4 (and encfp16_100 and mixed_int4)
    are one configuration, so their rows for the same (budget, seed, episode) count once; the first
    occurrence in file order is kept. The original's fp16 is its full-precision (FP32) baseline: mbq fp32.
    """
    from mbq.ingest.original import load_bundle

    files: list[tuple[Path, str | None]] = [(file, None)]
    if summary is not None:
        files.append((summary, "summary"))
    if mech is not None:
        files.append((mech, "mech"))
    if len({p.resolve() for p, _ in files}) < len(files):
        raise InputError("the same file is given twice")
    bundle = load_bundle(files, source=name)
    problems = bundle.problems
    if strict and problems:
        raise InputError(
            f"{len(problems)} rows do not parse (first: {problems[0].file} line {problems[0].line}: "
            f"{problems[0].message}); nothing imported (drop --strict to import the rest)"
        )
    if not bundle.episodes and not bundle.runs:
        raise InputError("no row of the given files parses; nothing to import")
    stored = None
    if not dry_run:
        from mbq.db import open_registry

        reg = open_registry(db)
        try:
            stored = reg.import_external(
                bundle.source,
                list(bundle.episodes),
                list(bundle.runs),
                list(bundle.variants),
                file_hash=bundle.content_hash,
                path=str(file.resolve()),
                replace=replace,
                notes={"files": [f.file for f in bundle.files], "duplicate_rule": bundle.duplicate_rule,
                       "notes": list(bundle.notes)},
            )
        finally:
            close = getattr(reg, "close", None)
            if close:
                close()
    if as_json:
        out = {
            "source": f"import:{bundle.source}",
            "files": [
                {"file": f.file, "kind": f.kind, "rows": f.n_rows, "episodes": len(f.episodes), "runs": len(f.runs),
                 "duplicates": [d.to_dict() for d in f.duplicates], "problems": [p.to_dict() for p in f.problems]}
                for f in bundle.files
            ],
            "variants": [v.name for v in bundle.variants],
            "aliases": {v.name: list(v.aliases) for v in bundle.variants if v.aliases},
            "duplicate_rule": bundle.duplicate_rule,
            "notes": list(bundle.notes),
            "stored": None if stored is None else {k: getattr(stored, k) for k in ("episodes", "runs", "variants", "duplicates_dropped", "already_imported", "replaced")},
            "dry_run": dry_run,
        }
        typer.echo(json.dumps(out, indent=2))
        return
    _print_report(bundle, stored, dry_run)


def _print_report(bundle, stored, dry_run: bool) -> None:
    t = Table(title=escape(f"import:{bundle.source}"))
    for c in ("file", "format", "rows", "episodes", "runs", "duplicates dropped", "rows skipped"):
        t.add_column(c, justify="left" if c in ("file", "format") else "right")
    for f in bundle.files:
        t.add_row(escape(f.file), f.kind, str(f.n_rows), str(len(f.episodes)), str(len(f.runs)), str(len(f.duplicates)),
                  str(len(f.problems)))
    console.print(t)
    names = ", ".join(
        escape(v.name + (f" (= {', '.join(v.aliases)})" if v.aliases else "")) for v in bundle.variants
    )
    console.print(f"variants: {names}")
    for n in bundle.notes:
        console.print(escape(f"note: {n}"))
    dups = bundle.duplicates
    if dups:
        console.print(escape(f"{len(dups)} duplicate rows dropped (rule: {bundle.duplicate_rule}):"))
        groups: dict[tuple, list] = {}
        for d in dups:
            groups.setdefault((d.file, d.variant, d.kept_variant), []).append(d)
        for (fname, var, kept_var), ds in groups.items():
            lines = ", ".join(str(d.line) for d in ds[:_MAX_SHOWN]) + (" ..." if len(ds) > _MAX_SHOWN else "")
            differ = sum(not d.agrees for d in ds)
            agree = "all with the same outcome" if not differ else f"[red]{differ} with a different outcome[/red]"
            console.print(escape(f"  {fname}: {len(ds)} rows of {var} repeat rows of {kept_var} (lines {lines}); ") + agree)
    probs = bundle.problems
    if probs:
        console.print(f"[yellow]{len(probs)} rows skipped because they do not parse:[/yellow]")
        for p in probs[:_MAX_SHOWN]:
            console.print(escape(f"  {p.file} line {p.line}: {p.message}"))
        if len(probs) > _MAX_SHOWN:
            console.print(f"  ... {len(probs) - _MAX_SHOWN} more (use --json for all)")
    if dry_run:
        console.print("dry run: nothing written")
    elif stored is not None:
        if stored.already_imported:
            console.print(escape(f"import:{bundle.source} was already imported from the same content; nothing changed"))
        else:
            console.print(escape(
                f"stored import:{bundle.source}: {stored.episodes} episodes, {stored.runs} runs, {stored.variants} variants"
                + (" (replaced the earlier import)" if stored.replaced else "")
            ))
            console.print(escape(f"next: mbq stats all --source import:{bundle.source}"))


def register(app: typer.Typer) -> None:
    """Add `mbq import` (with `outcomes`) to the root app."""
    app.add_typer(import_app, name="import")
