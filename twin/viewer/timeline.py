"""The replay timeline's state, kept apart from its widgets so that it can be tested without a browser.

A replay (``pcnl-twin replay FILE.mcap --view``) owns the clock of what it plays; the viewer only
shows a slider (the time), a play/pause switch and a speed choice. :class:`Timeline` holds what the
widgets say: the span, the time shown, ``playing`` and ``speed``. A person moving the slider is a
*seek* (:meth:`Timeline.user_seek`, which calls the replay's ``on_seek``); the replay moving the time
forward is not (:meth:`Timeline.set_time`, which never calls ``on_seek``), so the two never chase
each other.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

#: the speeds the panel offers (playback time per wall-clock time)
SPEEDS: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)


class TimelineError(ValueError):
    """A timeline that cannot be used (the message says which value is wrong)."""


class Timeline:
    """The span ``[t_start_s, t_end_s]``, the time shown, ``playing`` and ``speed``.

    ``on_seek(t_s)`` is called for a seek by a person, with ``t_s`` clamped into the span, on the
    thread that reported it (the viewer's GUI thread): it must return quickly. Thread-safe."""

    def __init__(self, t_start_s: float, t_end_s: float, on_seek: Callable[[float], None]):
        if not (isinstance(t_start_s, (int, float)) and isinstance(t_end_s, (int, float))):
            raise TimelineError(f"the timeline's span must be two numbers, got {t_start_s!r} and {t_end_s!r}")
        if not (math.isfinite(t_start_s) and math.isfinite(t_end_s) and t_end_s > t_start_s):
            raise TimelineError(f"the timeline needs finite t_start_s < t_end_s, got {t_start_s} and {t_end_s}")
        if not callable(on_seek):
            raise TimelineError(f"on_seek must be callable, got {on_seek!r}")
        self.t_start_s = float(t_start_s)
        self.t_end_s = float(t_end_s)
        self._on_seek = on_seek
        self._lock = threading.Lock()
        self._t_s = self.t_start_s
        self._playing = False
        self._speed = 1.0
        self.seeks = 0

    def clamp(self, t_s: float) -> float:
        """``t_s`` moved into the span (a NaN is refused)."""
        t = float(t_s)
        if math.isnan(t):
            raise TimelineError("a timeline time must be a number, got NaN")
        return min(self.t_end_s, max(self.t_start_s, t))

    @property
    def t_s(self) -> float:
        with self._lock:
            return self._t_s

    def set_time(self, t_s: float) -> float:
        """The replay's own progress: moves the time shown, never calls ``on_seek``. Returns the time kept."""
        t = self.clamp(t_s)
        with self._lock:
            self._t_s = t
        return t

    def user_seek(self, t_s: float) -> float:
        """A person moved the slider: keep the time and tell the replay (``on_seek``). Returns the time kept."""
        t = self.set_time(t_s)
        with self._lock:
            self.seeks += 1
        self._on_seek(t)
        return t

    @property
    def playing(self) -> bool:
        with self._lock:
            return self._playing

    @playing.setter
    def playing(self, value: bool) -> None:
        with self._lock:
            self._playing = bool(value)

    @property
    def speed(self) -> float:
        with self._lock:
            return self._speed

    @speed.setter
    def speed(self, value: float) -> None:
        v = float(value)
        if not (math.isfinite(v) and v > 0.0):
            raise TimelineError(f"the playback speed must be a finite number > 0, got {value!r}")
        with self._lock:
            self._speed = v
