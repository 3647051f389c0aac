"""The Ctrl-C latch and mbq's SIGINT handler (mbq.interrupt), in this process."""

from __future__ import annotations

import signal

import pytest

from mbq import interrupt
from mbq.interrupt import on_sigint as _on_sigint


@pytest.fixture(autouse=True)
def _fresh():
    interrupt.clear()
    yield
    interrupt.clear()


def test_the_handler_raises_and_latches():
    with pytest.raises(KeyboardInterrupt):
        _on_sigint(signal.SIGINT, None)
    assert interrupt.requested()
    with pytest.raises(KeyboardInterrupt):  # a swallowed one is still there at the next check
        interrupt.check()


def test_a_second_press_within_the_repeat_window_is_the_same_request():
    with pytest.raises(KeyboardInterrupt):
        _on_sigint(signal.SIGINT, None)
    _on_sigint(signal.SIGINT, None)  # no second exception in the middle of the first one's clean-up
    assert interrupt.requested()


def test_inside_a_deferred_section_the_press_waits_for_its_end():
    done = []
    with pytest.raises(KeyboardInterrupt):
        with interrupt.deferred():
            _on_sigint(signal.SIGINT, None)  # latched, not raised: the section finishes
            with interrupt.deferred():  # nested sections raise only when the outermost ends
                pass
            done.append("committed")
    assert done == ["committed"]
    _on_sigint(signal.SIGINT, None)  # pressed again while the deferred one is handled: the same request


def test_nothing_is_raised_without_a_request():
    with interrupt.deferred():
        pass
    interrupt.check()
    assert not interrupt.requested()
