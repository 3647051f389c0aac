"""The Ctrl-C latch: a request to stop that cannot be lost.

The CLI's SIGINT handler records the request here and raises KeyboardInterrupt. CPython can swallow
an exception raised at an unlucky moment (inside `copy.deepcopy`'s `object.__reduce_ex__`, in a
`__del__`, in a weakref callback), so planner loops also call `check()` at their safe points (after
a model is built, after an episode is committed): a request that was swallowed is honoured there.

`deferred()` marks a section a Ctrl-C must not cut (committing an episode and counting it): inside
it the handler only latches the request, and leaving the section raises it.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

_state = {"requested": False, "depth": 0}


def request() -> None:
    """Record a stop request (called by the SIGINT handler)."""
    _state["requested"] = True


def requested() -> bool:
    return _state["requested"]


def clear() -> None:
    """Forget any earlier request (each CLI invocation starts afresh)."""
    _state["requested"] = False
    _state["depth"] = 0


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
