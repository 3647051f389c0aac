"""The `mbq` console entry point, kept free of heavy imports.

Ctrl-C is routed through `mbq.interrupt` before typer, rich and the commands are imported (about a
third of a second), so a press during start-up gets the same one line and exit code 1 as a press
later on, not a traceback from inside an import.
"""

from __future__ import annotations

import os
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
        # Nothing has started yet (no registry is open), so the process may end at once; and it must:
        # a KeyboardInterrupt that went through an eval() on its way here (typer evaluates the commands'
        # annotations) leaves CPython's "unhandled Ctrl-C" mark set, and a normal exit would then
        # re-raise SIGINT on the process (exit status -2 / 130) after printing this line.
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os.write(2, f"error: {INTERRUPTED}\n".encode())
        os._exit(1)


if __name__ == "__main__":  # pragma: no cover
    main()
