"""The Ctrl-C latch: a request to stop that cannot be lost.

The CLI's SIGINT handler records the request here and raises KeyboardInterrupt. CPython can swallow
an exception raised at an unlucky moment (inside `copy.deepcopy`'s `object.__reduce_ex__`, in a
`__del__`, in a weakref callback), so planner loops also call `check()` at their safe points (after
a model is built, after an episode is committed): a request that was swallowed is honoured there.

`deferred()` marks a section a Ctrl-C must not cut (committing an episode and counting it): inside
it the handler only latches the request, and leaving the section raises it.

`on_sigint` is that handler (the CLI installs it): one Ctrl-C is one request, so a second press
within REPEAT_S seconds does not land a second KeyboardInterrupt in the middle of the first one's
clean-up (runs released, connections closed), where libraries print tracebacks; a later press raises
again. A press that lands while a module is being imported (most of a command's first seconds go to
importing torch and the rest) is raised only once that import is over, so no module is left
half-imported and no "Exception ignored" is printed.
"""

from __future__ import annotations

import contextlib
import signal
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the console entry imports this module first: it stays light
    from collections.abc import Iterator

REPEAT_S = 2.0  # a Ctrl-C this soon after the last one is taken as the same request
RETRY_S = 0.02  # a request that landed inside an import is tried again this much later
_state = {"requested": False, "depth": 0, "last_press": float("-inf")}


def on_sigint(signum, frame) -> None:
    """The SIGINT handler: latch the request; raise KeyboardInterrupt unless it repeats a press of
    the last REPEAT_S seconds or a `deferred()` section is running (which raises it when it ends)."""
    request()
    now = time.monotonic()
    if now - _state["last_press"] < REPEAT_S:
        return
    _state["last_press"] = now
    if deferring():
        return
    _raise_when_safe(frame)


def _raise_when_safe(frame) -> None:
    """Raise KeyboardInterrupt, unless `frame` is inside an import or a __del__: there CPython either
    prints "Exception ignored" and drops it (the import system's lock callbacks), or a library's broad
    `except` around an import swallows it and leaves that module half-initialised for later calls
    (numpy without `multiply`). Then the request stays latched and is raised again RETRY_S later."""
    if _unsafe(frame) and hasattr(signal, "setitimer"):
        signal.signal(signal.SIGALRM, _retry)
        signal.setitimer(signal.ITIMER_REAL, RETRY_S)
        return
    raise KeyboardInterrupt


def _unsafe(frame) -> bool:
    if frame is not None and frame.f_code.co_name == "__del__":
        return True
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _retry(signum, frame) -> None:
    if _state["requested"] and not deferring():  # a deferred() section raises it when it ends
        _raise_when_safe(frame)


def disarm() -> None:
    """Cancel a pending retry of `_raise_when_safe` (the command is over). Interpreter shutdown resets
    Python's signal handlers to the default, and a retry timer that fires after that kills the process
    with SIGALRM (exit status -14) instead of letting it end with its own code."""
    try:
        if hasattr(signal, "setitimer") and signal.getsignal(signal.SIGALRM) is _retry:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, signal.SIG_IGN)
    except ValueError:  # not the main thread: it never armed one
        pass


def request() -> None:
    """Record a stop request (called by the SIGINT handler)."""
    _state["requested"] = True


def requested() -> bool:
    return _state["requested"]


def clear() -> None:
    """Forget any earlier request and press (each CLI invocation starts afresh)."""
    _state["requested"] = False
    _state["depth"] = 0
    _state["last_press"] = float("-inf")


def deferring() -> bool:
    """True inside a `deferred()` section: the SIGINT handler latches instead of raising."""
    return _state["depth"] > 0


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A section a Ctrl-C does not cut: the request is latched and raised when the section is left."""
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
    if _state["depth"] == 0:
        check()


def check() -> None:
    """Raise KeyboardInterrupt if a stop was requested and not yet acted on."""
    if _state["requested"]:
        raise KeyboardInterrupt
