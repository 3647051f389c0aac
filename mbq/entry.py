"""The `mbq` console entry point, kept free of heavy imports.

Ctrl-C is taken over by mbq as early as mbq's own code runs: the first statement of this module
installs a handler that only notes a press, so a Ctrl-C during the rest of start-up (this module's
imports, then typer, rich and the commands: about a third of a second) gets the same one line and
exit code 1 as a press later on, not a traceback from inside an import. `main` then routes Ctrl-C
through `mbq.interrupt`.

What no code of mbq can cover: a press while Python itself starts, before this module's first line
(interpreter start-up, `site`, the console script's own first lines: some tens of milliseconds) gets
Python's default handling (a KeyboardInterrupt traceback, exit status 130 / -2). Once a command has
finished (its work committed, its output printed), a Ctrl-C during interpreter shutdown is ignored,
so the exit code stays the command's.
"""

import _signal  # the C module: importing `signal` would first import enum and functools (tens of ms)

_early_presses: list[float] = []


def _note_press(signum, frame) -> None:
    """Start-up handler: note the press; `main` acts on it once mbq's own handler is installed."""
    _early_presses.append(1.0)


if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
    _signal.signal(_signal.SIGINT, _note_press)

import os  # noqa: E402  (after the handler on purpose)
import signal  # noqa: E402
import sys  # noqa: E402

from mbq import interrupt  # noqa: E402

INTERRUPTED = "interrupted; finished work is committed, rerun the same command to resume"


def _exit_interrupted() -> None:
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


def main() -> None:
    """Console entry point: install the Ctrl-C handler, import the CLI, run it."""
    if signal.getsignal(signal.SIGINT) in (signal.default_int_handler, _note_press):
        signal.signal(signal.SIGINT, interrupt.on_sigint)
    try:
        if _early_presses:  # pressed while this module was imported
            raise KeyboardInterrupt
        from mbq.cli import app

        # building the click command from the typer app (type hints, signatures) is outside the
        # root group's own handling too
        app(keep_sigint=True)
    except KeyboardInterrupt:
        _exit_interrupted()
    finally:
        # The command is over; a press during interpreter shutdown has nothing left to stop and would
        # otherwise turn its exit code into -2 (seen right after `mbq plan --workers` finished).
        if signal.getsignal(signal.SIGINT) is interrupt.on_sigint:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        # Nor may a press's pending retry timer outlive it (exit status -14, seen with `mbq runs list`).
        interrupt.disarm()


if __name__ == "__main__":  # pragma: no cover
    main()
