"""The last check before a motion command's bytes reach the Meca500: is its approval still valid?

mecademicpy does not write a command to the robot's socket on the caller's thread: ``MoveJointsVel``
puts the command text into the client's own transmit queue, and its transmit thread writes it
later. If the driver's process is frozen (``SIGSTOP``, a debugger, a swapped-out page) between that
queue and the socket, the command is written when the process runs again, however old its approval
is by then: the driver's expiry check (:meth:`drivers.meca500.driver.Meca500Driver._carry_out`) ran
before the queue, so it cannot catch this. In the fault matrix this moved the arm before the
operator's re-arm in 1 of 3 rounds of "SIGSTOP the driver".

:class:`MotionSendGuard` closes that gap at the socket. The driver registers each velocity command's
approval deadline (``expect``) just before it hands the command to mecademicpy; the transmit
thread's ``sendall`` goes through :class:`GuardedSocket`, which takes the deadlines in the same
(FIFO) order and drops a non-zero ``MoveJointsVel`` whose deadline has passed, or which has no
deadline at all (fail closed: a motion command the driver did not register is never sent). A zero
velocity (a stop) is always sent. Drops are counted (``dropped``) for the driver's stats and events.

The deadline is checked a second time by the write itself: ``drivers.meca500._sendguard`` (C,
built by setup.py) reads the clock and makes the ``send()`` system call in one call, holding the
GIL, so nothing runs in between. A check in Python alone left dozens of bytecodes between the
clock read and the system call, where a loaded machine can deschedule the thread for
milliseconds; a ``SIGSTOP`` there wrote a stale command when the process ran again (the fault
matrix's "SIGSTOP meca500 driver" moved the arm before the re-arm once in about ten CI runs).
What remains is the tens of nanoseconds between ``clock_gettime`` and the system call's entry,
which no user-space code can close; a command written in it runs for at most the robot's own
velocity timeout (``SetVelTimeout``). Without a C compiler the extension is not built and the
second check is made in Python just before ``sendall`` (the wider gap; ``COMPILED`` says which).
:func:`guarded_robot_class` makes a ``mecademicpy.robot.Robot`` subclass whose sockets are guarded
(it overrides the client's private ``_connect_socket``; mecademicpy is pinned to 3.0.x, and
``unit_tests/test_meca500_send_guard.py`` fails if that hook stops being used).
"""

from __future__ import annotations

import collections
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

try:
    from drivers.meca500 import _sendguard
except ImportError:  # no C compiler where this was installed: the second check is made in Python
    _sendguard = None  # type: ignore[assignment]

#: True when the deadline check and the write are one C call (drivers/meca500/_sendguard.c)
COMPILED = _sendguard is not None

_MOTION_PREFIX = b"MoveJointsVel("


def _velocities(data: bytes) -> tuple[float, ...] | None:
    """The arguments of one ``MoveJointsVel(...)`` command (NUL-terminated ASCII), or None if ``data``
    is not one. Unparsable arguments give ``(nan,)``: treated as motion."""
    text = data.rstrip(b"\0")
    if not text.startswith(_MOTION_PREFIX) or not text.endswith(b")"):
        return None
    try:
        return tuple(float(v) for v in text[len(_MOTION_PREFIX) : -1].split(b","))
    except ValueError:
        return (float("nan"),)


class MotionSendGuard:
    """Per-command approval deadlines for velocity commands, checked when the command is written.

    ``expect(deadline_ns)`` before each ``MoveJointsVel`` the driver sends (``None`` for a stop);
    ``clearance(data)`` from the writer, just before the bytes go to the socket, and ``written`` with
    the write's own check. ``clock_ns`` is the clock the deadlines are on (the process's stamp
    clock; injectable for tests); the clearance converts them to ``time.monotonic_ns``'s."""

    def __init__(self, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self._clock_ns = clock_ns
        self._deadlines: collections.deque[int | None] = collections.deque()
        self._lock = threading.Lock()
        self.dropped_expired = 0
        self.dropped_unregistered = 0
        #: of ``dropped_expired``: cleared by the first check, then too late at the write itself
        self.expired_at_write = 0
        self.sent = 0

    @property
    def dropped(self) -> int:
        return self.dropped_expired + self.dropped_unregistered

    def reset(self) -> None:
        """Forget registered deadlines (a new connection: mecademicpy starts with an empty queue)."""
        with self._lock:
            self._deadlines.clear()

    def expect(self, deadline_ns: int | None) -> None:
        """The next ``MoveJointsVel`` handed to mecademicpy is valid until ``deadline_ns`` (None: a stop)."""
        with self._lock:
            self._deadlines.append(deadline_ns)

    def clearance(self, data: bytes) -> Clearance:
        """May ``data`` (one command, as mecademicpy writes it) go to the robot, and until when?"""
        velocities = _velocities(data)
        if velocities is None:
            return _ANY_TIME  # not a motion command (activation, homing, settings, ResumeMotion from the operator...)
        with self._lock:
            deadline = self._deadlines.popleft() if self._deadlines else None
            registered = deadline is not None
            if all(v == 0.0 for v in velocities):
                self.sent += 1
                return _ANY_TIME  # a stop is always sent
            if not registered:
                self.dropped_unregistered += 1
                return _DROP
            assert deadline is not None
            monotonic_ns = time.monotonic_ns()  # read first: the converted deadline errs early, never late
            now_ns = self._clock_ns()
            if now_ns > deadline:
                self.dropped_expired += 1
                return _DROP
            return Clearance(True, monotonic_ns + (deadline - now_ns))

    def written(self, on_time: bool) -> None:
        """The write's own check of a cleared motion command: sent, or its deadline passed first."""
        with self._lock:
            if on_time:
                self.sent += 1
            else:
                self.dropped_expired += 1
                self.expired_at_write += 1


@dataclass(frozen=True, slots=True)
class Clearance:
    """``send``: the command may go; ``deadline_monotonic_ns`` (``time.monotonic_ns``'s clock): only if
    written before then (None: at any time, e.g. a stop or a command that is not motion)."""

    send: bool
    deadline_monotonic_ns: int | None = None


_ANY_TIME = Clearance(True)
_DROP = Clearance(False)


class GuardedSocket:
    """A socket whose ``sendall`` asks a :class:`MotionSendGuard` first; everything else is the socket's."""

    def __init__(self, sock: Any, guard: MotionSendGuard) -> None:
        self._sock = sock
        self._guard = guard

    def sendall(self, data: bytes, *args: Any) -> None:
        c = self._guard.clearance(data)
        if not c.send:
            return
        if c.deadline_monotonic_ns is None:
            self._sock.sendall(data, *args)
            return
        self._guard.written(self._send_before(data, c.deadline_monotonic_ns, *args))

    def _send_before(self, data: bytes, deadline_monotonic_ns: int, *args: Any) -> bool:
        """Write ``data`` if the clock at the write is not past the deadline; False if nothing was written."""
        if _sendguard is None:
            if time.monotonic_ns() > deadline_monotonic_ns:
                return False
            self._sock.sendall(data, *args)
            return True
        fd = self._sock.fileno()
        while True:
            n = _sendguard.send_before(fd, data, deadline_monotonic_ns)
            if n == _sendguard.EXPIRED:
                return False
            if n == _sendguard.WOULD_BLOCK:  # the buffer is full: wait for room until the deadline, then ask again
                select.select([], [fd], [], max(0.0, (deadline_monotonic_ns - time.monotonic_ns()) * 1e-9))
                continue
            if n < len(data):
                self._sock.sendall(data[n:], *args)  # a command that has begun is finished: the stream stays in step
            return True

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


def guarded_robot_class(guard: MotionSendGuard) -> type:
    """A ``mecademicpy.robot.Robot`` subclass whose sockets write through ``guard``."""
    import mecademicpy.robot as mdr

    class GuardedRobot(mdr.Robot):
        def _connect_socket(self, *args: Any, **kwargs: Any) -> Any:
            return GuardedSocket(super()._connect_socket(*args, **kwargs), guard)

    return GuardedRobot
