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

What remains is the few microseconds between the check in ``sendall`` and the system call that
queues the bytes in the kernel; a freeze inside that window cannot be caught in user space.
:func:`guarded_robot_class` makes a ``mecademicpy.robot.Robot`` subclass whose sockets are guarded
(it overrides the client's private ``_connect_socket``; mecademicpy is pinned to 3.0.x, and
``unit_tests/test_meca500_send_guard.py`` fails if that hook stops being used).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Any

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
    ``admit(data)`` from the writer, just before the bytes go to the socket. ``clock_ns`` is the
    clock the deadlines are on (``time.monotonic_ns``; injectable for tests)."""

    def __init__(self, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self._clock_ns = clock_ns
        self._deadlines: collections.deque[int | None] = collections.deque()
        self._lock = threading.Lock()
        self.dropped_expired = 0
        self.dropped_unregistered = 0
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

    def admit(self, data: bytes) -> bool:
        """May ``data`` (one command, as mecademicpy writes it) go to the robot now?"""
        velocities = _velocities(data)
        if velocities is None:
            return True  # not a motion command (activation, homing, settings, ResumeMotion from the operator...)
        with self._lock:
            deadline = self._deadlines.popleft() if self._deadlines else None
            registered = deadline is not None
            if all(v == 0.0 for v in velocities):
                self.sent += 1
                return True  # a stop is always sent
            if not registered:
                self.dropped_unregistered += 1
                return False
            assert deadline is not None
            if self._clock_ns() > deadline:
                self.dropped_expired += 1
                return False
            self.sent += 1
            return True


class GuardedSocket:
    """A socket whose ``sendall`` asks a :class:`MotionSendGuard` first; everything else is the socket's."""

    def __init__(self, sock: Any, guard: MotionSendGuard) -> None:
        self._sock = sock
        self._guard = guard

    def sendall(self, data: bytes, *args: Any) -> None:
        if self._guard.admit(data):
            self._sock.sendall(data, *args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


def guarded_robot_class(guard: MotionSendGuard) -> type:
    """A ``mecademicpy.robot.Robot`` subclass whose sockets write through ``guard``."""
    import mecademicpy.robot as mdr

    class GuardedRobot(mdr.Robot):
        def _connect_socket(self, *args: Any, **kwargs: Any) -> Any:
            return GuardedSocket(super()._connect_socket(*args, **kwargs), guard)

    return GuardedRobot
