"""The one clock records are stamped with and judged by: the process's declared **time base**.

Every record's header stamp (:attr:`drivers.wire.Record.t_mono_ns`) comes from :func:`stamp_ns`, and
every consumer that compares a stamp with "now" (:class:`drivers.guard.StreamGuard`, the twin's
staleness limits, the Meca500 driver's approval expiry) reads "now" from :func:`stamp_ns` too. Two
time bases, one per process, set once at start from ``--time-base`` (:func:`set_time_base`):

``monotonic`` (the default)
    ``CLOCK_MONOTONIC``. Immune to wall-clock steps, and shared by every process of one machine,
    but two machines' monotonic clocks have unrelated origins: records crossing machines are
    refused (stale or from the future). For a rig on one machine.

``synced``
    ``CLOCK_REALTIME`` for a lab whose machines are synchronised (chrony/NTP on a quiet LAN to
    about 0.1-1 ms, PTP to microseconds; see docs/deploying.md for how to check). It is read once,
    when the base is set, and carried forward by ``CLOCK_MONOTONIC``: the kernel slews both
    clocks alike (NTP/PTP frequency corrections apply to both) but steps only the wall clock, so
    these stamps follow the synchronised time and never jump. A wall-clock step after the start
    (``date -s``, a leap second, chrony's ``makestep``) is NOT taken: the node's clock then keeps
    its start's offset, which its peers see as skew and refuse (fail closed), and
    :meth:`Clock.wall_step_ns` names the step so that the refusal can say "restart this node".
    A step on a receiver therefore never makes an old record look fresh.

The base travels in every record (:attr:`drivers.wire.RecordFlags.SYNCED_TIME`); a consumer refuses
a record stamped in another base than its own (``time_base``) with a sentence saying what to set.
Local intervals (timeouts, rate limits, tick scheduling) stay on ``time.monotonic`` and are not
this module's.

Test hook: ``PCNL_TEST_ONLY_MONOTONIC_OFFSET_S`` (seconds, a finite number) shifts this process's
monotonic reading by that much, as if the node ran on a machine whose monotonic clock has another
origin (the HIL test of a lab across machines). Unset, it does nothing; set, every clock made from
then on logs a warning; a value that is not a number is refused (:class:`ClockConfigError`).
Never set it in a deployment.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import Enum

_log = logging.getLogger("pcnl.clock")

#: environment variable of the test hook (see the module docstring)
TEST_OFFSET_ENV = "PCNL_TEST_ONLY_MONOTONIC_OFFSET_S"
#: a wall-clock step smaller than this is not mentioned (the two clock reads are not atomic)
STEP_REPORT_NS = 1_000_000


class TimeBase(Enum):
    MONOTONIC = "monotonic"
    SYNCED = "synced"


TIME_BASES = tuple(b.value for b in TimeBase)


class ClockConfigError(ValueError):
    """A time base or test hook this process refuses (the message says what to set)."""


def parse_time_base(value: str | TimeBase) -> TimeBase:
    """``"monotonic"`` / ``"synced"`` (or a :class:`TimeBase`) -> :class:`TimeBase`; else :class:`ClockConfigError`."""
    if isinstance(value, TimeBase):
        return value
    try:
        return TimeBase(str(value).strip().lower())
    except ValueError:
        raise ClockConfigError(f"unknown time base {value!r}: use {' or '.join(TIME_BASES)}") from None


def hook_offset_ns() -> int:
    """The test hook's offset (0 when ``PCNL_TEST_ONLY_MONOTONIC_OFFSET_S`` is unset)."""
    raw = os.environ.get(TEST_OFFSET_ENV)
    if raw is None or raw == "":
        return 0
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ClockConfigError(f"{TEST_OFFSET_ENV}={raw!r} is not a number of seconds (a test-only hook: unset it)")
    return int(value * 1e9)


class Clock:
    """A stamp clock of one time base (see the module docstring); the clocks it reads are injectable.

    ``stamp_ns()`` never goes back and never jumps (in both bases it advances with
    ``monotonic_ns``). ``wall_step_ns()`` (synced only) is how far the wall clock was stepped since
    this clock was made (0 when it was only slewed)."""

    def __init__(
        self,
        time_base: str | TimeBase = TimeBase.MONOTONIC,
        *,
        monotonic_ns: Callable[[], int] = time.monotonic_ns,
        realtime_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.time_base = parse_time_base(time_base)
        self.synced = self.time_base is TimeBase.SYNCED
        self._monotonic_ns = monotonic_ns
        self._realtime_ns = realtime_ns
        self._offset_ns = self._wall_minus_monotonic() if self.synced else 0

    def _wall_minus_monotonic(self) -> int:
        # the smallest of a few paired reads: the pair least split by a preemption
        best: int | None = None
        span: int | None = None
        for _ in range(3):
            m0 = self._monotonic_ns()
            r = self._realtime_ns()
            m1 = self._monotonic_ns()
            if span is None or m1 - m0 < span:
                span, best = m1 - m0, r - (m0 + m1) // 2
        assert best is not None
        return best

    def stamp_ns(self) -> int:
        """Now, in this clock's time base (ns)."""
        return self._monotonic_ns() + self._offset_ns

    def wall_step_ns(self) -> int:
        """Synced: how far the wall clock was stepped since this clock was made (+: forward); monotonic: 0."""
        if not self.synced:
            return 0
        return self._realtime_ns() - self._monotonic_ns() - self._offset_ns

    def describe(self) -> str:
        if self.synced:
            return "synced (CLOCK_REALTIME at start, carried by CLOCK_MONOTONIC; the machines' clocks synchronised)"
        return "monotonic (CLOCK_MONOTONIC: this machine's processes only)"


def _hooked_monotonic() -> Callable[[], int]:
    offset = hook_offset_ns()
    if not offset:
        return time.monotonic_ns
    _log.warning(
        "TEST HOOK %s is set: this process's monotonic clock is shifted by %.3f s (never in a deployment)",
        TEST_OFFSET_ENV,
        offset * 1e-9,
    )

    def shifted() -> int:
        return time.monotonic_ns() + offset

    return shifted


_lock = threading.Lock()
_clock = Clock(TimeBase.MONOTONIC, monotonic_ns=_hooked_monotonic())


def set_time_base(time_base: str | TimeBase) -> Clock:
    """Set this process's time base (once, at start, before any record is stamped); the new clock."""
    global _clock
    base = parse_time_base(time_base)
    with _lock:
        _clock = Clock(base, monotonic_ns=_hooked_monotonic())
        clock = _clock
    _log.info("time base: %s", clock.describe())
    return clock


@contextmanager
def time_base_as(time_base: str | TimeBase) -> Iterator[Clock]:
    """This process in ``time_base`` for the block, then back on its previous clock (a replay judges a
    recording's records in the time base they were stamped in)."""
    global _clock
    with _lock:
        previous = _clock
    clock = set_time_base(time_base)
    try:
        yield clock
    finally:
        with _lock:
            _clock = previous


def process_clock() -> Clock:
    """This process's stamp clock (read it once per record: stamp and base from the same clock)."""
    return _clock


def time_base() -> TimeBase:
    """This process's time base."""
    return _clock.time_base


def stamp_ns() -> int:
    """Now, in this process's time base (ns): what records are stamped with and judged by."""
    return _clock.stamp_ns()


# ----------------------------------------------------------------------------- sentences


CONFIGURE = (
    "start every node of the lab with the same --time-base (synced when they run on more than one machine, "
    "with the machines' clocks synchronised by chrony or PTP; see docs/deploying.md)"
)


def mismatch_sentence(record_base: TimeBase, own_base: TimeBase) -> str:
    """Why a record stamped in another time base is refused, and what to configure."""
    return (
        f"record stamped in the {record_base.value} time base, this node judges stamps in the "
        f"{own_base.value} time base: {CONFIGURE}"
    )


def _step_clause(clock: Clock) -> str:
    step = clock.wall_step_ns()
    if abs(step) < STEP_REPORT_NS:
        return ""
    return (
        f"; this node's wall clock was stepped {step * 1e-6:+.1f} ms since it started (its stamps keep the "
        "start's time): restart it"
    )


def future_sentence(ahead_ns: int, tolerance_ns: int, own_base: TimeBase, clock: Clock | None = None) -> str:
    """A record ``ahead_ns`` in the future (tolerance ``tolerance_ns``): the sentence, with the clock
    offset it implies in the synced base."""
    text = f"record stamped {ahead_ns * 1e-6:.1f} ms in the future (tolerance {tolerance_ns * 1e-6:.1f} ms)"
    if own_base is not TimeBase.SYNCED:
        return text + " on this machine's monotonic clock: a broken or hostile sender"
    text += (
        f"; in the synced time base the sender's clock is at least {(ahead_ns - tolerance_ns) * 1e-6:.1f} ms ahead "
        "of this node's beyond the tolerance: check the machines' clock synchronisation (chronyc tracking; "
        "twin.lab.probe.ClockWatch)"
    )
    return text + _step_clause(clock or _clock)


def stale_sentence(age_ns: int, limit_ns: int, own_base: TimeBase, clock: Clock | None = None) -> str:
    """A record ``age_ns`` old (limit ``limit_ns``): the sentence, with the clock offset it would imply
    in the synced base."""
    text = f"record is {age_ns * 1e-6:.1f} ms old (limit {limit_ns * 1e-6:.1f} ms)"
    if own_base is not TimeBase.SYNCED:
        return text
    text += (
        f"; in the synced time base it was delayed or the sender's clock is up to {age_ns * 1e-6:.1f} ms behind "
        "this node's: if every record of this sender is late, check the machines' clock synchronisation "
        "(chronyc tracking; twin.lab.probe.ClockWatch)"
    )
    return text + _step_clause(clock or _clock)


def future_sentence_s(ahead_s: float, tolerance_s: float) -> str:
    """:func:`future_sentence` in seconds, in this process's time base."""
    return future_sentence(int(ahead_s * 1e9), int(tolerance_s * 1e9), time_base())


def stale_sentence_s(age_s: float, limit_s: float) -> str:
    """:func:`stale_sentence` in seconds, in this process's time base."""
    return stale_sentence(int(age_s * 1e9), int(limit_s * 1e9), time_base())
