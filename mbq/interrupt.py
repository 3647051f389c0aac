"""The Ctrl-C latch: a request to stop that cannot be lost.

The CLI's SIGINT handler records the request here and raises KeyboardInterrupt. CPython can swallow
an exception raised at an unlucky moment (inside `copy.deepcopy`'s `object.__reduce_ex__`, in a
`__del__`, in a weakref callback), so planner loops also call `check()` at their safe points (after
a model is built, after an episode is committed): a request that was swallowed is honoured there.
"""

from __future__ import annotations

_state = {"requested": False}


def request() -> None:
    """Record a stop request (called by the SIGINT handler)."""
    _state["requested"] = True


def requested() -> bool:
    return _state["requested"]


def clear() -> None:
    """Forget any earlier request (each CLI invocation starts afresh)."""
    _state["requested"] = False


def check() -> None:
    """Raise KeyboardInterrupt if a stop was requested and not yet acted on."""
    if _state["requested"]:
        raise KeyboardInterrupt
