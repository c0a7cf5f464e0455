"""Rate limits for what remote input can make a node say (events, log lines).

A hostile or broken peer must not be able to turn each bad record into an event
or a log line: :class:`Throttle` lets one report through per ``interval_s`` and
counts what it held back, so the next report can say how many there were (no
record is silently lost: the counters carry them).
"""

from __future__ import annotations

import threading


class Throttle:
    """``pending(now_s)``: None while throttled, else the number of occurrences since the last report.

    Call :meth:`hit` for every occurrence; call :meth:`pending` to ask whether a report may go
    out now (it then resets the count). ``report(now_s)`` is both in one call.
    """

    def __init__(self, interval_s: float):
        if not interval_s > 0:
            raise ValueError(f"throttle interval must be positive, got {interval_s}")
        self.interval_s = float(interval_s)
        self.total = 0
        self._count = 0
        self._last_s = -float("inf")
        self._lock = threading.Lock()

    def hit(self, n: int = 1) -> None:
        with self._lock:
            self._count += n
            self.total += n

    def pending(self, now_s: float) -> int | None:
        with self._lock:
            if self._count == 0 or now_s - self._last_s < self.interval_s:
                return None
            n, self._count, self._last_s = self._count, 0, now_s
            return n

    def report(self, now_s: float) -> int | None:
        """Count one occurrence; the number to report now (this one included), or None while throttled."""
        self.hit()
        return self.pending(now_s)
