"""`mbq db upgrade`: bring a registry written by an older mbq to this release's schema."""

from __future__ import annotations

import typer

from mbq.commands.common import DEFAULT_DB, DbOption, console

db_app = typer.Typer(name="db", help="The registry file itself: upgrade one written by an older mbq.", no_args_is_help=True)


@db_app.command("upgrade")
def upgrade(db: DbOption = DEFAULT_DB) -> None:
    """Migrate the registry to this mbq's schema, keeping a copy of the old file beside it.

    Write commands migrate a registry on their own; read commands (stats, report, runs list, ...)
    never change a file and ask for this once. The migrations are named and ordered, and all pending
    ones run in one transaction: an interrupted upgrade leaves the file as it was.
    """
    from mbq.db import upgrade_registry

    before, after, applied, backup = upgrade_registry(db)
    if not applied:
        console.print(f"registry {db} is at schema v{after}, this mbq's; nothing to upgrade")
        return
    console.print(f"registry {db}: schema v{before} -> v{after} ({len(applied)} migration"
                  f"{'' if len(applied) == 1 else 's'}: {', '.join(applied)})")
    console.print(f"the file as it was is kept as {backup}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.add_typer(db_app)


__all__ = ["db_app", "register"]
