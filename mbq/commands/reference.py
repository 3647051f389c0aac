"""The README's command reference, generated from the CLI itself (a test keeps the README in step)."""

from __future__ import annotations

import typer


def command_reference(app: typer.Typer) -> str:
    """A Markdown table of every leaf command with the first sentence of its help."""
    import typer.main

    rows: list[tuple[str, str]] = []

    def walk(cmd, path: list[str]) -> None:
        subs = getattr(cmd, "commands", None)
        if subs:
            if getattr(cmd, "invoke_without_command", False) and len(path) > 1:
                rows.append((" ".join(path), _first_line(cmd.help)))
            for name, sub in subs.items():
                walk(sub, path + [name])
        else:
            rows.append((" ".join(path), _first_line(cmd.help)))

    walk(typer.main.get_command(app), ["mbq"])
    lines = ["| command | what it does |", "|---|---|"]
    lines += [f"| `{p}` | {h.replace('|', '/')} |" for p, h in rows]
    return "\n".join(lines) + "\n"


def _first_line(text: str | None) -> str:
    para = (text or "").strip().split("\n\n")[0]
    return " ".join(para.split())


START, END = "<!-- commands:start -->", "<!-- commands:end -->"


def readme_block(readme_text: str) -> str:
    """The command reference currently in the README (between the markers)."""
    if START not in readme_text or END not in readme_text:
        return ""
    return readme_text.split(START, 1)[1].split(END, 1)[0].strip("\n") + "\n"


def main() -> None:  # pragma: no cover - a maintenance helper: python -m mbq.commands.reference README.md
    import sys
    from pathlib import Path

    from mbq.cli import app

    path = Path(sys.argv[1] if len(sys.argv) > 1 else "README.md")
    text = path.read_text(encoding="utf-8")
    head, rest = text.split(START, 1)
    tail = rest.split(END, 1)[1]
    path.write_text(f"{head}{START}\n{command_reference(app)}{END}{tail}", encoding="utf-8")


if __name__ == "__main__":  # pragma: no cover
    main()
