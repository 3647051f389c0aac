"""Command modules of the CLI. Each exposes `register(app)` that adds its commands to the root app.

Only these modules import typer/rich/mbq.db; the core packages never do.
"""

# Order is the order of `mbq --help`.
COMMAND_MODULES: list[str] = [
    "env",
    "train",
    "quantize",
    "sensitivity",
    "goals",
    "plan",
    "stats",
    "imports",
    "dinowm",
    "frontier",
    "report",
    "export",
    "study",
    "bench",
    "db",
]
