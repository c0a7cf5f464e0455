"""The operator console: authenticated operator commands and the system's state.

:class:`OperatorConsole` speaks on a :class:`drivers.bus.Bus` with the deployment key. It
sends :class:`drivers.wire.OperatorCommand` records as the operator identity, waits (with a
timeout) for the robot driver's acknowledgement event, and gathers what the nodes publish
(robot state, twin status, events) for :meth:`status`. It never publishes on any key but the
operator key. ``pcnl-twin operator`` (:mod:`twin.cli.operator`) is its command line; the HIL
tests and the fault suite use it as the operator. :meth:`OperatorConsole.set_scale` sets the
twin's motion scale (``OperatorOp.SET_SCALE``); the twin answers (``SCALE_SET`` or
``SCALE_REFUSED`` on its event key), not the driver.
"""

from __future__ import annotations

import functools
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from drivers.auth import AuthKey
from drivers.bus import Bus
from drivers.clock import stamp_ns
from drivers.guard import StreamGuard
from drivers.wire import (
    Decoder,
    Encoder,
    Event,
    Keys,
    OperatorCommand,
    OperatorOp,
    Record,
    RobotFlags,
    RobotState,
    TwinStatus,
)

T = TypeVar("T")

OPERATOR = "operator"
ROBOT_SENDER = "meca500-driver"


class ConsoleError(RuntimeError):
    """The console could not do what was asked (the message says what and why)."""


@dataclass(frozen=True)
class CommandResult:
    """The outcome of one operator command: ``ok`` and the driver's event (kind and sentence)."""

    op: str
    ok: bool
    kind: str
    text: str
    attempts: int


#: console verbs -> operator ops
VERBS: dict[str, OperatorOp] = {
    "reset": OperatorOp.RESET_ERROR,
    "resume": OperatorOp.RESUME_MOTION,
    "stop": OperatorOp.STOP,
    "home": OperatorOp.HOME,
    "activate": OperatorOp.ACTIVATE,
}


def _ack_kinds(op: OperatorOp) -> tuple[str, ...]:
    if op is OperatorOp.STOP:
        return (f"OPERATOR_{op.name}", "STOPPED_BY_OPERATOR")
    return (f"OPERATOR_{op.name}",)


class OperatorConsole:
    def __init__(self, bus: Bus, key: AuthKey, keys: Keys = Keys(), name: str = OPERATOR) -> None:
        self.bus = bus
        self.keys = keys
        self.name = name
        self.encoder = Encoder(name, key)
        self._robot_dec = Decoder(RobotState, key)
        self._status_dec = Decoder(TwinStatus, key)
        self._event_dec = Decoder(Event, key)
        self._robot_guard = StreamGuard.following("robot state", ROBOT_SENDER)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.robot: RobotState | None = None
        self.twin: TwinStatus | None = None
        self.events: deque[tuple[float, str, Event]] = deque(maxlen=500)  # (receive time, key, event)
        # the same events as verified records (their stamps)
        self.event_records: deque[Record[Event]] = deque(maxlen=500)
        self.last_sent: bytes | None = None  # the last operator record published (the fault suite replays it)
        bus.subscribe(keys.robot_state, self._on_robot)
        bus.subscribe(keys.twin_status, self._on_status)
        for k in (keys.robot_event, keys.twin_event, keys.falcon_event):
            bus.subscribe(k, functools.partial(self._on_event, k))

    # ------------------------------------------------------------------ inputs

    def _on_robot(self, payload: bytes) -> None:
        rec = self._robot_dec.decode(payload)
        if rec is not None and self._robot_guard.check(rec, stamp_ns()).ok:
            with self._cond:
                self.robot = rec.message
                self._cond.notify_all()

    def _on_status(self, payload: bytes) -> None:
        rec = self._status_dec.decode(payload)
        if rec is not None:
            with self._cond:
                self.twin = rec.message
                self._cond.notify_all()

    def _on_event(self, key: str, payload: bytes) -> None:
        rec = self._event_dec.decode(payload)
        if rec is not None:
            with self._cond:
                self.events.append((time.monotonic(), key, rec.message))
                self.event_records.append(rec)
                self._cond.notify_all()

    def wait_for(self, predicate: Callable[[], T | None], timeout_s: float) -> T | None:
        """Wait until ``predicate()`` (called under the console's lock) is truthy; its value, or None."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.05))

    # ------------------------------------------------------------------ commands

    def wait_for_robot(self, timeout_s: float) -> RobotState:
        """Wait until the robot driver is heard (the link to it is up); raises ConsoleError if not."""
        robot = self.wait_for(lambda: self.robot, timeout_s)
        if robot is None:
            raise ConsoleError(
                f"no robot state heard within {timeout_s:g} s: "
                "is the Meca500 driver running and linked to this console?"
            )
        return robot

    def send(self, op: OperatorOp, timeout_s: float = 10.0, attempts: int = 3) -> CommandResult:
        """Send ``op`` and wait for the driver's answer (done, failed or refused)."""
        op = OperatorOp(op)
        self.wait_for_robot(timeout_s)
        kinds = _ack_kinds(op)
        per_try = timeout_s / attempts
        for attempt in range(1, attempts + 1):
            sent = time.monotonic()
            self.last_sent = self.encoder.encode(OperatorCommand(int(op), self.name))
            self.bus.publish(self.keys.robot_operator, self.last_sent)

            def answer(sent: float = sent) -> Event | None:
                for t, key, ev in reversed(self.events):
                    if t < sent:
                        break
                    if key == self.keys.robot_event and (
                        ev.kind in kinds or ev.kind in ("OPERATOR_FAILED", "REJECTED_OPERATOR")
                    ):
                        return ev
                return None

            ev = self.wait_for(answer, per_try)
            if ev is not None:
                return CommandResult(op.name, ev.kind in kinds, ev.kind, ev.text, attempt)
        raise ConsoleError(f"{op.name}: no answer from the Meca500 driver within {timeout_s:g} s")

    def set_scale(self, scale: float, timeout_s: float = 10.0, attempts: int = 3) -> CommandResult:
        """Ask the twin to set the follow mode's motion scale (0.1 to 2); the twin applies it only while
        the follow mode is CLUTCHED or DISABLED and answers SCALE_SET or SCALE_REFUSED (``ok`` False).
        A scale out of range is refused here (ConsoleError), before anything is sent."""
        from twin.teleop import ScaleOutOfRange, check_scale

        try:
            value = check_scale(scale)
        except ScaleOutOfRange as exc:
            raise ConsoleError(str(exc)) from None
        per_try = timeout_s / attempts
        for attempt in range(1, attempts + 1):
            sent = time.monotonic()
            self.last_sent = self.encoder.encode(OperatorCommand(int(OperatorOp.SET_SCALE), self.name, value))
            self.bus.publish(self.keys.robot_operator, self.last_sent)

            def answer(sent: float = sent) -> Event | None:
                for t, key, ev in reversed(self.events):
                    if t < sent:
                        break
                    if key == self.keys.twin_event and ev.kind in ("SCALE_SET", "SCALE_REFUSED"):
                        return ev
                return None

            ev = self.wait_for(answer, per_try)
            if ev is not None:
                return CommandResult(OperatorOp.SET_SCALE.name, ev.kind == "SCALE_SET", ev.kind, ev.text, attempt)
        raise ConsoleError(f"SET_SCALE: no answer from the twin within {timeout_s:g} s (is the console linked to it?)")

    def status_lines(self) -> list[str]:
        """The system's state as lines for people."""
        lines: list[str] = []
        with self._lock:
            robot, twin, events = self.robot, self.twin, list(self.events)[-8:]
        if robot is None:
            lines.append("robot: not heard")
        else:
            flags = RobotFlags(robot.flags)
            names = [f.name.lower() for f in RobotFlags if f in flags and f.name]
            q_deg = ", ".join(f"{v * 57.29577951308232:.1f}" for v in robot.q)
            lines.append(f"robot: {' '.join(names) or 'no flags'}; error {robot.error_code}; q = [{q_deg}] deg")
            if not flags & RobotFlags.ARMED:
                lines.append("robot: halted; 'pcnl-twin operator resume' re-arms it once the twin is ready")
        if twin is None:
            lines.append("twin: not heard")
        else:
            state = f"blocked: {twin.blocked} ({twin.detail})" if twin.blocked else "approving"
            lines.append(
                f"twin: stage {twin.stage}, phase {twin.phase}, follow {twin.follow or '?'} (scale {twin.scale:g}), "
                f"{state}; "
                f"{twin.approvals} approvals, {twin.rejections} rejections, {twin.stops} stops, "
                f"{twin.rejected_records} bad records"
            )
        for _t, key, ev in events:
            lines.append(f"event {key.rsplit('/', 2)[-2]}: {ev.kind}: {ev.text}")
        return lines
