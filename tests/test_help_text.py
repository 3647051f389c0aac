"""Help texts reflow to the terminal's width (issue 34): typer kept a docstring's own line breaks, so at
80 columns a paragraph broke mid-sentence into one full line and one short one, over and over."""

from __future__ import annotations

import typer
from typer.testing import CliRunner

from mbq.cli import app

runner = CliRunner()


def _paths(cmd, prefix: list[str]) -> list[list[str]]:
    out = [prefix]
    if hasattr(cmd, "commands"):  # a group (typer vendors its own click)
        for name, sub in cmd.commands.items():
            out += _paths(sub, prefix + [name])
    return out


def _description(text: str) -> list[list[str]]:
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if "Usage:" in ln) + 1
    body = []
    for ln in lines[start:]:
        if ln.lstrip().startswith(("╭", "+-", "Options", "Commands")):
            break
        body.append(ln.strip())
    paras, cur = [], []
    for ln in body:
        if ln:
            cur.append(ln)
        elif cur:
            paras.append(cur)
            cur = []
    if cur:
        paras.append(cur)
    return paras


def test_no_help_paragraph_breaks_mid_sentence_at_80_columns():
    root = typer.main.get_command(app)
    bad = []
    for path in _paths(root, []):
        r = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "80", "TERMINAL_WIDTH": "80"})
        assert r.exit_code == 0, (path, r.output)
        for para in _description(r.output):
            if any(ln.startswith(("-", "*", "|")) for ln in para):
                continue  # a list keeps its lines
            short = [ln for ln in para[:-1] if len(ln) < 45]
            if short:
                bad.append(f"mbq {' '.join(path)}: {short[0]!r}")
    assert not bad, "\n".join(bad[:20])
