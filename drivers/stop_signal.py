"""SIGTERM / SIGINT as a stop request that a node's main loop polls.

The signal handler only assigns a flag. Setting a :class:`threading.Event` from a signal handler
can deadlock: the handler runs on the main thread between two bytecodes, and if the main thread
was inside ``Event.wait`` holding the event's internal lock at that instant, ``Event.set`` waits
for that lock for ever (seen as a node that ignores SIGTERM under load). :class:`StopRequest`
has the small part of the Event interface the nodes use (``is_set``, ``set``, ``wait``), with
no lock on the signal path.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterable
from types import FrameType
from typing import Any

#: how often :meth:`StopRequest.wait` looks at the flag
POLL_S = 0.02


class StopRequest:
    """A stop flag; :meth:`install` makes SIGTERM and SIGINT set it (main thread only)."""

    def __init__(self) -> None:
        self._requested = False
        self._previous: dict[int, Any] = {}

    def install(self, signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT)) -> StopRequest:
        for sig in signals:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def restore(self) -> None:
        """Put back the handlers :meth:`install` replaced."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self._requested = True  # a plain assignment: nothing here may take a lock

    def set(self) -> None:
        self._requested = True

    def is_set(self) -> bool:
        return self._requested

    def wait(self, timeout_s: float | None = None) -> bool:
        """Until the stop is requested or ``timeout_s`` passes (None: no limit); True if requested."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._requested:
            if deadline is None:
                time.sleep(POLL_S)
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(left, POLL_S))
        return self._requested
