"""The `mbq` console entry point, kept free of heavy imports.

Ctrl-C is routed through `mbq.interrupt` before typer, rich and the commands are imported (about a
third of a second), so a press during start-up gets the same one line and exit code 1 as a press
later on, not a traceback from inside an import.
"""

from __future__ import annotations

import signal
import sys

from mbq import interrupt

INTERRUPTED = "interrupted; finished work is committed, rerun the same command to resume"


def main() -> None:
    """Console entry point: install the Ctrl-C handler, import the CLI, run it."""
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, interrupt.on_sigint)
    try:
        from mbq.cli import app

        # building the click command from the typer app (type hints, signatures) is outside the
        # root group's own handling too
        app(keep_sigint=True)
    except KeyboardInterrupt:
        sys.stderr.write(f"error: {INTERRUPTED}\n")
        sys.exit(1)


if __name__ == "__main__":  # pragma: no cover
    main()
