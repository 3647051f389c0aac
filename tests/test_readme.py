"""The README stays true to the CLI: its command reference equals the one generated from --help,
and the two newcomer commands at its top are the ones CI runs."""

from __future__ import annotations

from pathlib import Path

from mbq.cli import app
from mbq.commands.reference import command_reference, readme_block

ROOT = Path(__file__).resolve().parent.parent


def test_readme_command_reference_matches_the_cli():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert readme_block(readme) == command_reference(app), (
        "README command reference is stale: run `python -m mbq.commands.reference README.md`"
    )


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    test_cmd = "scripts/setup.sh --test && .venv/bin/python -m pytest -n 2 -q"
    assert test_cmd in readme.split("## ", 1)[0]  # in the opening section
    assert test_cmd in ci
    assert "scripts/setup.sh && .venv/bin/mbq study run demo" in readme.split("## ", 1)[0]
