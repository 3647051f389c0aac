"""`mbq frontier`: the success-vs-size frontier per budget, as a table and a figure."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, check_writable_dir, console
from mbq.commands.report import BudgetsOpt, LevelOpt, ModelFilterOpt, SourceOpt, load_inputs


def frontier(
    budget: BudgetsOpt = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", file_okay=False,
                                             help="Also write frontier.pdf/.png and the table (.tex, .md) here.")] = None,
    source: SourceOpt = None,
    model: ModelFilterOpt = None,
    level: LevelOpt = 0.95,
    as_json: Annotated[bool, typer.Option("--json", help="Print the points as JSON.")] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Success against model size per budget: n, both intervals and the Pareto flag of every variant."""
    from mbq.report.build import save_figure
    from mbq.report.data import Missing, ReportData
    from mbq.report.figures import frontier_figure
    from mbq.report.tables import frontier_table, run_ci_note
    from mbq.errors import MbqError

    if out is not None:
        check_writable_dir(out)
    data = ReportData(load_inputs(db, source, model, budget, level=level))
    try:
        points = data.points
    except Missing as e:
        raise MbqError(e.note) from e
    if as_json:
        typer.echo(json.dumps({"source": data.inputs.source, "points": [p.to_dict() for p in points]}, indent=2))
    else:
        from mbq.report.render import cell_text

        tab = frontier_table(points)
        from rich.markup import escape

        t = Table(title=escape(f"success-size frontier  [{data.inputs.source}]"),  # [mbq] is not a style
                  box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1), collapse_padding=True)
        # the terminal shows the columns a reader compares; the written table (--out) has all of them
        keep = [k for k, c in enumerate(tab.columns) if c not in ("Family", "Disk (MiB)")]
        short = {"Size (MiB)": "MiB", "Episodes": "eps", "Seeds": "seeds", "Success": "succ", "Pareto": "★"}
        for k in keep:
            c = tab.columns[k]
            t.add_column(short.get(c, c), justify="left" if c in ("Budget", "Variant") else "right",
                         no_wrap=c in ("Variant", "CI seeds", "CI episodes"))
        for row in tab.rows:
            cells = [cell_text(row[k]) for k in keep]
            cells[-1] = "★" if row[-1] else ""
            t.add_row(*cells, style="bold" if row[-1] else None)
        console.print(t)
        console.print(run_ci_note(level) + " ★: no other variant is smaller and more successful.")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        tab = frontier_table(points)
        (out / "frontier-table.tex").write_text(tab.to_latex())
        (out / "frontier-table.md").write_text(tab.to_markdown())
        try:
            fig = frontier_figure(data.sized_points())
        except Missing as e:
            console.print(f"[yellow]no figure:[/yellow] {e.note}")
        else:
            for p in save_figure(fig, out / "frontier"):
                console.print(f"wrote {p}")
        console.print(f"wrote {out / 'frontier-table.tex'} and {out / 'frontier-table.md'}")


def register(app: typer.Typer) -> None:
    """Add `mbq frontier` to the root app."""
    app.command("frontier")(frontier)
