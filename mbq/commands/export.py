"""`mbq export episodes`: every stored episode with its provenance, as CSV or JSON lines (mbq.export)."""

from __future__ import annotations

import os
import sys
import tempfile
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from mbq.commands.common import DEFAULT_DB, DbOption, check_filters, check_writable_file, err_console

export_app = typer.Typer(name="export", help="Export what the registry holds, for scripts.", no_args_is_help=True)


class Format(str, Enum):
    csv = "csv"
    jsonl = "jsonl"


@export_app.command("episodes")
def episodes(
    fmt: Annotated[Format, typer.Option("--format", "-f", help="csv (a header row) or jsonl (one JSON object a line).")] = Format.csv,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", dir_okay=False,
                                                help="File to write ('-' or none: stdout).")] = None,
    budget: Annotated[Optional[str], typer.Option("--budget", "-b", help="Only this budget.")] = None,
    variant: Annotated[Optional[str], typer.Option("--variant", "-v", help="Only this variant (name, alias or hash).")] = None,
    goals: Annotated[Optional[str], typer.Option("--goals", help="Only this goal set.")] = None,
    model: Annotated[Optional[str], typer.Option("--model", "-m", help="Only this model (name or weight hash).")] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """One row per stored episode of this registry's runs, with every provenance field.

    Columns: run, model and weight hash, variant and content hash, budget with its hash and settings,
    goal set and layout, seed, episode, CEM noise seed, start and goal, the outcome, every signal as
    signal.NAME, and the executed actions ("not recorded" for episodes stored before mbq kept them).
    The Python loader is mbq.export.load_episodes (plain dicts) and episodes_frame (pandas, optional).
    """
    from mbq.db import open_registry
    from mbq.errors import NoMatch
    from mbq.export import load_episodes, write_csv, write_jsonl

    if out is not None and str(out) == "-":
        out = None  # the usual convention: '-' is standard output
    if out is not None:
        check_writable_file(out)
    with open_registry(db, readonly=True) as reg:
        check_filters(reg, variant=variant, budget=budget, goals=goals, model=model)  # typos: error, valid names
    records = load_episodes(db, budget=budget, variant=variant, goal_set=goals, model=model)
    if not records and any(x is not None for x in (budget, variant, goals, model)):
        raise NoMatch("no runs match: no stored episode has " + ", ".join(
            f"{k} {v!r}" for k, v in (("variant", variant), ("budget", budget), ("goal set", goals), ("model", model))
            if v is not None) + "; nothing written")
    write = write_csv if fmt is Format.csv else write_jsonl
    if out is None:
        write(records, sys.stdout)
        return
    # written whole or not at all: a temporary file beside the target, renamed over it
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent if str(out.parent) else ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            write(records, fh)
        # mkstemp makes the file 0600; the user asked for it, so it gets their umask like any other file
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    err_console.print(f"wrote {out}: {len(records)} episode{'' if len(records) == 1 else 's'} ({fmt.value})")


def register(app: typer.Typer) -> None:
    """Add `mbq export` to the root app."""
    app.add_typer(export_app)
