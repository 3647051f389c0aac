"""Options and helpers shared by the command modules."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

DEFAULT_DB = Path("mbq.db")

DbOption = Annotated[
    Path,
    typer.Option(
        "--db",
        envvar="MBQ_DB",
        help="SQLite registry file (env MBQ_DB). Artifacts are stored in a folder beside it.",
        dir_okay=False,
    ),
]

ModelOption = Annotated[
    str,
    typer.Option("--model", "-m", envvar="MBQ_MODEL", help="Model name in the registry, a checkpoint path, or 'default'."),
]

console = Console()
err_console = Console(stderr=True)
