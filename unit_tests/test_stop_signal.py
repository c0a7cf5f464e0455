"""SIGTERM and SIGINT become a stop flag without any lock on the signal path."""

from __future__ import annotations

import os
import signal
import threading
import time

from drivers.stop_signal import StopRequest


def test_sigterm_sets_the_stop_and_restore_puts_the_old_handler_back():
    before = signal.getsignal(signal.SIGTERM)
    stop = StopRequest().install()
    try:
        assert not stop.wait(0.01)
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5.0) and stop.is_set()
    finally:
        stop.restore()
    assert signal.getsignal(signal.SIGTERM) is before


def test_the_handler_takes_no_lock_even_while_the_main_thread_holds_one():
    """The deadlock this avoids: a handler that sets a threading.Event while the main thread is
    inside that event's lock. Here the main thread holds a lock when the signal lands."""
    stop = StopRequest().install()
    held = threading.Lock()
    try:
        with held:
            os.kill(os.getpid(), signal.SIGTERM)
            t0 = time.monotonic()
            while not stop.is_set() and time.monotonic() - t0 < 5.0:
                pass  # the handler runs between these bytecodes, with the lock held
        assert stop.is_set()
    finally:
        stop.restore()


def test_wait_returns_after_its_timeout_or_when_set_from_another_thread():
    stop = StopRequest()
    t0 = time.monotonic()
    assert stop.wait(0.05) is False and time.monotonic() - t0 >= 0.05
    threading.Timer(0.05, stop.set).start()
    assert stop.wait(5.0) is True
