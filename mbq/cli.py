"""The `mbq` command line: a thin layer that parses arguments, calls the core, persists, renders.

Each command family lives in its own module under `mbq.commands`; this file only assembles them
and owns the single place where mbq errors become one line on stderr and exit code 1.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

import typer
from typer.core import TyperGroup

try:  # typer >= 0.20 vendors click; older releases use the real one
    from typer._click import exceptions as _cexc
except ImportError:  # pragma: no cover
    from click import exceptions as _cexc

from mbq import __version__, interrupt
from mbq.entry import INTERRUPTED
from mbq.errors import Interrupted, MbqError, NoMatch


class MbqGroup(TyperGroup):
    """Root command group: translates errors once, for every sub-command."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, keep_sigint=False, **extra):
        # keep_sigint: the console entry point leaves mbq's handler in place until the process is gone,
        # so a second Ctrl-C during interpreter shutdown is still the same request, not a traceback.
        interrupt.clear()
        previous = _install_sigint_handler()
        try:
            rv = super().main(
                args=args, prog_name=prog_name, complete_var=complete_var, standalone_mode=False, **extra
            )
        except NoMatch as e:
            typer.echo(str(e), err=True)
            sys.exit(0)
        except MbqError as e:
            _fail(str(e))
        except BrokenPipeError:
            _closed_pipe()
        except typer.Exit as e:
            sys.exit(e.exit_code)
        except (typer.Abort, KeyboardInterrupt):
            _fail(INTERRUPTED)
        except OSError as e:
            # a last guard: every output path is checked before work starts (common.check_writable_*),
            # so this is a disk filling up or a folder removed meanwhile; still one line, not a traceback
            where = f" {e.filename}" if e.filename else ""
            _fail(f"cannot write{where}: {e.strerror or e}")
        except _cexc.NoArgsIsHelpError:
            sys.exit(0)
        except _cexc.ClickException as e:
            hint = ""
            ctx = getattr(e, "ctx", None)
            if ctx is not None:
                hint = f" (see '{ctx.command_path} --help')"
            _fail(e.format_message().replace("\n", " ") + hint)
        finally:
            if previous is not None and not keep_sigint:
                signal.signal(signal.SIGINT, previous)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


    def make_context(self, *args, **kwargs):
        try:  # parsing the root options may import pydantic (typer's coercion): seconds under load
            return super().make_context(*args, **kwargs)
        except KeyboardInterrupt:
            raise Interrupted(INTERRUPTED) from None

    def invoke(self, ctx):
        try:
            rv = super().invoke(ctx)
            sys.stdout.flush()  # a reader that went away shows here, not in the interpreter's final flush
            return rv
        except BrokenPipeError:  # before click's own handling, which exits 1
            _closed_pipe()
        except KeyboardInterrupt:
            # typer would turn a KeyboardInterrupt raised inside a command (say during its imports or
            # the model load, before the planner's own handling) into exit code 130 with no message;
            # mbq's contract is one line and exit code 1.
            raise Interrupted(INTERRUPTED) from None


def _install_sigint_handler():
    """Route Ctrl-C through `mbq.interrupt.on_sigint`; returns the handler to restore (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.getsignal(signal.SIGINT)
    if previous is not signal.default_int_handler:
        return None  # someone (a test runner, an embedding program) handles Ctrl-C: leave it to them
    signal.signal(signal.SIGINT, interrupt.on_sigint)
    return previous


def _help_conventions() -> None:
    """Help in the usual notation: VARIANT for a required argument, [NAME] for an optional one (typer
    0.29 writes {variant}), no value type after a flag, which takes none (typer writes <bool>), and
    long choice lists that wrap between choices (typer's cut 'failed' into 'faile d' at 80 columns)."""
    from typer.core import TyperArgument, TyperOption

    def usage_name(self) -> str:
        name = self.display_name_raw
        name = name if self.metavar is not None else name.upper()
        name = name if self.required else f"[{name}]"
        return name + ("..." if self.nargs != 1 and not name.endswith("...") else "")

    plain_type = TyperOption.display_type_rich

    def option_type(self, ctx):
        if self.is_flag and not self.count:
            return None
        shown = plain_type(self, ctx)
        # spaces around the choices' bars let a narrow help wrap between choices, not inside a word
        return shown.replace("|", " | ") if isinstance(shown, str) and len(shown) > 16 else shown

    if hasattr(TyperArgument, "_usage_display_name"):
        TyperArgument._usage_display_name = usage_name
    TyperOption.display_type_rich = option_type

    # typer keeps a docstring's own line breaks in every paragraph after the first, so a help text wrapped
    # at 100 columns in the source broke mid-sentence at 80; paragraphs are reflowed to the terminal's
    # width instead (lists, indented blocks and \b paragraphs keep their lines)
    from typer import rich_utils

    def reflow(paragraphs, markup_mode):
        out = []
        for p in paragraphs:
            lines = p.split("\n")
            if p.startswith("\b") or any(ln.startswith((" ", "-", "*", "|", "+")) for ln in lines[1:]):
                out.append(p)
            else:
                out.append(" ".join(ln.strip() for ln in lines))
        return "\n\n".join(out)

    if hasattr(rich_utils, "_fix_linebreaks"):
        rich_utils._fix_linebreaks = reflow


_help_conventions()


def _quiet_broken_pipe() -> None:
    """typer's help and error panels print through their own rich consoles, whose closed-pipe handling
    exits 1; mbq's consoles (mbq.commands.common) and these exit 0 quietly, as `git log | head` does."""
    from rich.console import Console

    from mbq.commands.common import _Console

    Console.on_broken_pipe = _Console.on_broken_pipe


_quiet_broken_pipe()


def _closed_pipe() -> None:
    """The reader of stdout went away (`mbq runs list | head -1`): not an error, as with `git log | head`.
    Whatever is still buffered goes to /dev/null, so the interpreter's final flush cannot fail either."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    sys.exit(0)


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    sys.exit(1)


app = typer.Typer(
    cls=MbqGroup,
    name="mbq",
    help="Find out where bits matter when a planning world model is quantized.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"mbq {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """mbq: paired mixed-bit quantization studies of planning world models."""


def _register_commands() -> None:
    from mbq.commands import COMMAND_MODULES

    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(f"mbq.commands.{name}").register(app)


_register_commands()


def main() -> None:
    """Console entry point of installs made before `mbq.entry` (which also guards the imports)."""
    app(keep_sigint=True)


if __name__ == "__main__":  # pragma: no cover
    main()
