"""The Meca500 driver's pure logic: the joint-space controller and the motion supervisor.

No I/O here (no sockets, no zenoh, no mecademicpy): :mod:`drivers.meca500.driver`
feeds these classes with decoded records, the clock and the robot's measured
joints, and carries out the steps they return.

Design (documented choice). The arm is driven in the Meca500's joint-velocity
mode (``MoveJointsVel`` with ``SetVelTimeout``): each loop tick sends

    qd = s * Kp * (q_target - q_measured),   s = min(1, min_i(v_max_i / |Kp * e_i|))

toward the latest *approved* target, with ``v_max`` the joint speed limits of
``ik.params`` times a speed scale. The uniform scale ``s`` keeps the joint-space
direction when a joint saturates. The robot itself stops when velocity
commands stop coming (its velocity timeout), so a dead driver cannot leave the
arm moving. Latency of a stop on a stale stream: the staleness limit (50 ms by
default) plus at most one loop period, the transport of one command, and the
deceleration ``|qd| / a_max``; between the last approval and the stop the P
law is already converging on the last approved target, so ``|qd|`` at the stop
is ``exp(-Kp * staleness)`` of the tracking speed.

Approvals (verified :class:`ApprovedCommand` records, see :mod:`drivers.wire`)
are accepted only if they come from the approver's identity, are fresh
(``0 <= age <= min(staleness_s, valid_for_s)``, with a small tolerance for a
timestamp slightly ahead), are inside the joint limits, and the supervisor is
armed; and then only from ONE session of the approver: the first that offers a
valid approval after the operator armed the supervisor
(:class:`drivers.guard.StreamGuard`, ``Binding.EXPLICIT``), in strictly
increasing ``seq``. A restarted twin (a new session) is not obeyed until the
operator re-arms.

The supervisor starts *halted* (``NOT_ARMED``): a starting or restarted driver
never moves the arm by itself. A stale stream, a robot fault, an operator stop
or the approver's own ``STOP`` (``ApprovalAction.STOP``, the twin's active stop
on a fault; accepted from any fresh session of the approver, since stopping is
always safe) halts it; only :meth:`MotionSupervisor.resume` (the operator's
ResumeMotion) re-arms it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from drivers.clock import future_sentence_s, stale_sentence_s
from drivers.guard import Binding, StreamGuard
from drivers.wire import ApprovalAction, ApprovedCommand, Record, Severity
from ik.params import DEFAULT_LIMITS, JOINT_SPEED_LIMITS_RAD_S, N_JOINTS, JointLimits

#: every event the driver halts the arm with (:meth:`MotionSupervisor.halt`; its callers in this package use
#: these names and no other: unit_tests/test_meca500_halt_kinds.py), for whoever names a stop by it
#: (the fault matrix's cause of a spurious stop)
HALT_KINDS = frozenset(
    {
        "STALE_COMMAND",
        "STOPPED_BY_TWIN",
        "STOPPED_BY_OPERATOR",
        "ROBOT_ERROR",
        "SAFETY_STOP",
        "CONNECTION_LOST",
        "MONITORING_STALE",
        "NOT_READY",
        "ROBOT_PAUSED",
    }
)


@dataclass(frozen=True)
class ControllerConfig:
    """Gain and speed bound of the joint-space P controller."""

    kp_per_s: float = 40.0
    speed_limits_rad_s: tuple[float, ...] = JOINT_SPEED_LIMITS_RAD_S
    speed_scale: float = 0.5  # fraction of the joint speed limits the driver may command

    def __post_init__(self) -> None:
        if not (math.isfinite(self.kp_per_s) and self.kp_per_s > 0):
            raise ValueError(f"kp_per_s must be a positive finite gain, got {self.kp_per_s}")
        if not (0 < self.speed_scale <= 1):
            raise ValueError(f"speed_scale must be in (0, 1], got {self.speed_scale}")
        if len(self.speed_limits_rad_s) != N_JOINTS or not all(v > 0 for v in self.speed_limits_rad_s):
            raise ValueError(f"speed_limits_rad_s needs {N_JOINTS} positive values")


def velocity_command(q_measured, q_target, config: ControllerConfig = ControllerConfig()) -> tuple[float, ...]:
    """Joint velocities (rad/s) of the P law toward ``q_target``, scaled uniformly under the speed limits."""
    if len(q_measured) != N_JOINTS or len(q_target) != N_JOINTS:
        raise ValueError(f"velocity_command needs {N_JOINTS} measured and {N_JOINTS} target joints")
    raw = [config.kp_per_s * (t - m) for m, t in zip(q_measured, q_target, strict=True)]
    if not all(math.isfinite(v) for v in raw):
        raise ValueError("velocity_command got a non-finite joint value")
    scale = 1.0
    for v, lim in zip(raw, config.speed_limits_rad_s, strict=True):
        bound = lim * config.speed_scale
        if abs(v) > bound:
            scale = min(scale, bound / abs(v))
    return tuple(v * scale for v in raw)


class Mode(Enum):
    WAITING = "waiting"  # armed by the operator, no approved stream yet: nothing commanded
    TRACKING = "tracking"  # following fresh approvals
    HALTED = "halted"  # stopped; only the operator's resume re-arms


@dataclass(frozen=True)
class EventSpec:
    """An event the I/O shell must publish."""

    severity: int
    code: int
    kind: str
    text: str


@dataclass(frozen=True)
class Step:
    """What the driver must do this tick: ``move`` (send ``qd``), ``stop`` (zero velocity and
    pause, once) or ``none`` (send nothing)."""

    kind: str
    qd: tuple[float, ...] = (0.0,) * N_JOINTS
    events: tuple[EventSpec, ...] = ()


@dataclass(frozen=True)
class Verdict:
    """The decision on one offered approval; ``step`` is what to carry out at once (a STOP's stop)."""

    accepted: bool
    reason: str  # "ok", "stop" or a stable reject code
    text: str
    step: Step | None = None


NOT_ARMED = "NOT_ARMED"


class MotionSupervisor:
    """Turns approved records into velocity commands, and halts on anything unsafe."""

    def __init__(
        self,
        approver_id: int,
        limits: JointLimits = DEFAULT_LIMITS,
        staleness_s: float = 0.03,
        controller: ControllerConfig = ControllerConfig(),
        future_tolerance_s: float = 0.005,
    ):
        if not (math.isfinite(staleness_s) and staleness_s > 0):
            raise ValueError(f"staleness_s must be positive and finite, got {staleness_s}")
        if not isinstance(approver_id, int):
            raise ValueError("the supervisor obeys one approver identity: give its sender id")
        self.limits = limits
        self.staleness_s = float(staleness_s)
        self.controller = controller
        self.future_tolerance_s = float(future_tolerance_s)
        self.approver_id = approver_id
        self.guard = StreamGuard(
            "approved command",
            binding=Binding.EXPLICIT,
            senders=frozenset({approver_id}),
            future_tolerance_s=future_tolerance_s,
        )
        self.guard.disarm()
        self.mode = Mode.HALTED
        self.halt_reason: str | None = NOT_ARMED
        self._reported: set[str] = {NOT_ARMED}  # halt causes already published since the last resume
        self.target: tuple[float, ...] | None = None
        self.expires_ns = 0
        self.approved_seq = 0
        self.approved_stream: tuple[int, int] | None = None  # (sender, session) of approved_seq
        self.accepted = 0
        self.accepted_out_of_order = (
            0  # accepted with a seq not above the last of its session (0 by construction; counted)
        )
        self.rejected: dict[str, int] = {}

    @property
    def armed(self) -> bool:
        """True unless halted (the operator re-armed it since the last stop)."""
        return self.mode is not Mode.HALTED

    # ----------------------------------------------------------------- approvals

    def _reject(self, reason: str, text: str) -> Verdict:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return Verdict(False, reason, text)

    def offer(self, record: Record, now_ns: int) -> Verdict:
        """Consider one verified record as the new target (or a stop); never raises on bad content."""
        msg = record.message
        if not isinstance(msg, ApprovedCommand):
            return self._reject("wrong_schema", f"a {type(msg).__name__} is not an approved command")
        if record.sender_id != self.approver_id:
            return self._reject("wrong_sender", f"sender 0x{record.sender_id:08x} is not the approver")
        if not (math.isfinite(msg.valid_for_s) and msg.valid_for_s > 0):
            return self._reject("bad_validity", f"valid_for_s must be positive, got {msg.valid_for_s}")
        age_s = (now_ns - record.t_mono_ns) * 1e-9
        if age_s < -self.future_tolerance_s:
            return self._reject("from_future", "approval " + future_sentence_s(-age_s, self.future_tolerance_s))
        window_s = min(self.staleness_s, msg.valid_for_s)
        if age_s > window_s:
            return self._reject("stale", "approval " + stale_sentence_s(age_s, window_s))
        if msg.action == ApprovalAction.STOP:
            step = self.halt(
                "STOPPED_BY_TWIN", 0, "the twin stopped the arm (a fault on its side); the operator must resume"
            )
            return Verdict(True, "stop", "stopped by the approver", step)
        if msg.action != ApprovalAction.MOVE:
            return self._reject("bad_action", f"unknown approval action {msg.action}")
        if not self.limits.contains(msg.q, strict=False):
            return self._reject("outside_limits", "approved target is outside the joint limits")
        if self.mode is Mode.TRACKING and now_ns > self.expires_ns:
            # the stream went stale before this record came (e.g. the driver itself was frozen): that is
            # a stop, whatever arrives now; the loop's tick carries out the stop step
            return self._reject("halted", "the approved stream went stale before this approval; motion stops")
        if self.mode is Mode.HALTED:
            return self._reject("halted", f"motion is halted ({self.halt_reason}); the operator must resume")
        g = self.guard.check(record, now_ns)
        if not g.ok:
            return self._reject(g.reason, g.text)
        self.target = tuple(float(v) for v in msg.q)
        self.expires_ns = record.t_mono_ns + int(window_s * 1e9)
        if self.approved_stream == record.stream and record.seq <= self.approved_seq:
            self.accepted_out_of_order += 1
        self.approved_seq, self.approved_stream = record.seq, record.stream
        self.accepted += 1
        self.mode = Mode.TRACKING
        return Verdict(True, "ok", "accepted")

    # ----------------------------------------------------------------- control

    def tick(self, now_ns: int, q_measured) -> Step:
        """The step for this loop tick, given the measured joints (rad)."""
        if self.mode is not Mode.TRACKING:
            return Step("none")
        if now_ns > self.expires_ns:
            age_ms = (now_ns - self.expires_ns) * 1e-6
            return self.halt(
                "STALE_COMMAND",
                0,
                f"approved-command stream stale (no fresh approval; {age_ms:.1f} ms past the last one's validity); "
                "motion stopped",
            )
        return Step("move", velocity_command(q_measured, self.target, self.controller))

    def halt(self, kind: str, code: int, text: str, severity: int = Severity.ERROR) -> Step:
        """Stop at once. Returns a ``stop`` step with its event the first time; once halted, a new cause
        is published once (``none`` step with its event) and a cause already published gives nothing."""
        if self.mode is Mode.HALTED and (self.halt_reason == kind or kind in self._reported):
            return Step("none")  # each cause is published once per halt, however often it recurs
        was_halted = self.mode is Mode.HALTED
        self._reported.add(kind)
        self.mode = Mode.HALTED
        self.halt_reason = kind
        self.target = None
        self.guard.disarm()
        event = EventSpec(int(severity), int(code), kind, text)
        return Step("none" if was_halted else "stop", events=(event,))

    def resume(self) -> None:
        """The operator's explicit ResumeMotion: re-arm; motion restarts with the next fresh approval,
        and the session that sends it is the only one obeyed until the next stop.
        A no-op unless halted (resuming never cuts short the stale check of a running stream)."""
        if self.mode is not Mode.HALTED:
            return
        self.mode = Mode.WAITING
        self.halt_reason = None
        self.target = None
        self._reported.clear()
        self.guard.arm()


class ErrorReport:
    """The ROBOT_ERROR event, with the robot's own error code.

    The robot's status flag (``[2007]`` es=1) and its error message (``[code][text]``) come
    in either order, and mecademicpy delivers them on different threads. The driver stops
    the arm on whichever comes first; this class holds the event until the code is known,
    or ``wait_s`` after the flag (then it says the code was not reported).
    """

    def __init__(self, wait_s: float = 0.2):
        self.wait_s = float(wait_s)
        self._code = 0
        self._flag_since: float | None = None
        self._reported = False

    def on_message(self, code: int, now_s: float) -> None:
        """An error message arrived (``code`` != 0)."""
        if not self._reported:
            self._code = int(code)

    def on_flag(self, now_s: float) -> None:
        """The status says the robot is in error."""
        if self._flag_since is None:
            self._flag_since = now_s

    def due(self, now_s: float) -> EventSpec | None:
        """The event to publish now, once per error; None until the code is known or the wait ran out."""
        if self._reported or self._flag_since is None:
            return None
        if self._code == 0 and now_s - self._flag_since < self.wait_s:
            return None
        self._reported = True
        if self._code:
            return EventSpec(
                int(Severity.ERROR), self._code, "ROBOT_ERROR", f"the robot reported error {self._code}; motion stopped"
            )
        return EventSpec(
            int(Severity.ERROR), 0, "ROBOT_ERROR", "the robot reported an error but no error code; motion stopped"
        )

    def clear(self) -> None:
        """The operator reset the error."""
        self._code = 0
        self._flag_since = None
        self._reported = False
