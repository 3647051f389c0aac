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


_PENDING_RETRY_AT_EXIT = """
import signal, sys, time
from mbq import entry, interrupt

# a press that landed inside an import armed the retry timer (as _raise_when_safe does), and the
# command then ended before it fired
signal.signal(signal.SIGALRM, interrupt._retry)
signal.setitimer(signal.ITIMER_REAL, 1.0)
sys.argv = ["mbq", "--version"]
try:
    entry.main()
except SystemExit:
    pass
signal.signal(signal.SIGALRM, signal.SIG_DFL)  # what interpreter shutdown does to Python's handlers
time.sleep(1.5)
print("exited with its own code")
"""


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="no interval timers on this platform")
def test_a_pending_retry_timer_does_not_outlive_the_command():
    # seen in the early Ctrl-C fuzz test: `mbq runs list` ended by SIGALRM (exit status -14)
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _PENDING_RETRY_AT_EXIT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "exited with its own code" in r.stdout, (r.returncode, r.stderr)
