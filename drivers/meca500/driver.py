"""The Meca500 driver: mecademicpy on one side, the Zenoh wire on the other.

A thin I/O shell around :class:`drivers.meca500.controller.MotionSupervisor`:

- connects to the robot at ``ip`` or ``ip:port`` (an IP literal; there is no
  default address), optionally enables the firmware simulation (``ActivateSim``:
  the robot runs every command with its motors off), activates and homes;
- asks for real-time monitoring every ``monitoring_interval_s`` (2 ms by default)
  with the measured joint positions and velocities (2210, 2212), and publishes a
  :class:`~drivers.wire.RobotState` on ``Keys.robot_state`` for each new robot
  sample, stamped with the robot's own timestamp;
- accepts motion only from ``Keys.approved_command`` records verified and decoded by
  the wire :class:`~drivers.wire.Decoder` (the deployment key; bad ones are counted
  and never acted on) from the approver's identity and the one session of it that
  the operator armed, and streams ``MoveJointsVel`` at ``loop_rate_hz`` with the
  robot's velocity timeout set, so the arm stops by itself if the driver dies;
- starts halted (``NOT_ARMED``) and never calls ``ResumeMotion`` on its own: a
  started or restarted driver moves nothing until the operator's RESUME_MOTION;
- a robot error, a safety stop, a lost connection, frozen monitoring, a pause it did
  not ask for, the twin's STOP or a stale approved stream stops motion at once (zero
  velocity, then ``PauseMotion``) and is published on ``Keys.robot_event``; recovery
  is only the operator's authenticated :class:`~drivers.wire.OperatorCommand`
  (RESET_ERROR, RESUME_MOTION), fresh (at most ``operator_max_age_s`` old) and never
  replayed.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.auth import AuthKey
from drivers.bus import Bus
from drivers.clock import stamp_ns
from drivers.guard import Binding, StreamGuard
from drivers.meca500.controller import ControllerConfig, ErrorReport, EventSpec, Mode, MotionSupervisor, Step
from drivers.meca500.send_guard import COMPILED as SEND_GUARD_COMPILED
from drivers.meca500.send_guard import MotionSendGuard, guarded_robot_class
from drivers.throttle import Throttle
from drivers.wire import (
    TEXT_BYTES,
    ApprovedCommand,
    Decoder,
    Encoder,
    Event,
    Keys,
    OperatorCommand,
    OperatorOp,
    RobotFlags,
    RobotState,
    Severity,
    clip_utf8,
    sender_id_for,
)
from ik.params import DEFAULT_LIMITS, JointLimits

log = logging.getLogger(__name__)
_DEG = 180.0 / math.pi
SENDER = "meca500-driver"


class DriverConfigError(ValueError):
    """A driver setting that cannot be used (named in the message)."""


class RobotSetupError(RuntimeError):
    """The robot could not be connected, activated or homed."""


def parse_robot_address(address: str) -> tuple[str, int | None]:
    """``"ip"`` or ``"ip:port"`` -> (ip, port or None). The ip must be an IP literal."""
    if not isinstance(address, str) or not address:
        raise DriverConfigError("robot address is empty: give ip or ip:port")
    host, _, port_text = address.partition(":")
    try:
        ipaddress.ip_address(host)
    except ValueError as exc:
        raise DriverConfigError(
            f"robot address {address!r}: {host!r} is not an IP literal (mecademicpy needs one)"
        ) from exc
    if not port_text:
        return host, None
    if not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise DriverConfigError(f"robot address {address!r}: port {port_text!r} is not in 1..65535")
    return host, int(port_text)


@dataclass(frozen=True)
class DriverConfig:
    robot_address: str
    prefix: str = "pcnl"
    sim: bool = False
    activate: bool = True
    loop_rate_hz: float = 500.0
    monitoring_interval_s: float = 0.002
    staleness_s: float = 0.03
    vel_timeout_s: float = 0.03
    monitor_stale_s: float = 0.03  # no new robot sample for this long (15 at 2 ms) stops the arm: its P law needs them
    hold_sample_age_s: float = 0.01  # a sample older than this: command zero velocity (not a stop) until a new one
    kp_per_s: float = 40.0
    speed_scale: float = 0.5
    limits: JointLimits = DEFAULT_LIMITS
    approver: str = "twin-node"  # sender identity of the only node allowed to approve
    operators: tuple[str, ...] = ("operator",)  # sender identities whose operator commands are obeyed
    operator_max_age_s: float = 1.0
    setup_timeout_s: float = 10.0
    key: AuthKey | None = None  # the deployment key; the driver refuses to run without one

    def __post_init__(self) -> None:
        parse_robot_address(self.robot_address)
        if not isinstance(self.key, AuthKey):
            raise DriverConfigError(
                "no deployment key: the driver trusts no one without one (pcnl-twin keygen, --key-file)"
            )
        if not self.approver:
            raise DriverConfigError("approver identity is empty")
        if not self.operators or not all(self.operators):
            raise DriverConfigError("operators: give at least one operator identity")
        if not 10.0 <= self.loop_rate_hz <= 1000.0:
            raise DriverConfigError(f"loop_rate_hz {self.loop_rate_hz} is not in [10, 1000]")
        if not 0.001 <= self.monitoring_interval_s <= 0.004:
            raise DriverConfigError(f"monitoring_interval_s {self.monitoring_interval_s} is not in [0.001, 0.004]")
        for name in ("staleness_s", "vel_timeout_s", "monitor_stale_s", "setup_timeout_s", "operator_max_age_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise DriverConfigError(f"{name} must be positive and finite, got {v}")


class Meca500Driver:
    """Runs the driver against ``bus`` (a :class:`drivers.bus.Bus`). ``robot_factory`` makes the
    ``mecademicpy.robot.Robot`` (replaceable in tests)."""

    def __init__(self, config: DriverConfig, bus: Bus, robot_factory: Callable[[], Any] | None = None) -> None:
        self.config = config
        self.bus = bus
        self.keys = Keys(config.prefix)
        #: checks each velocity command's approval deadline when its bytes are written (see send_guard)
        self.send_guard = MotionSendGuard(clock_ns=stamp_ns)
        self._send_drops_seen = 0
        self._send_drop_throttle = Throttle(0.2)
        if robot_factory is None:
            robot_factory = guarded_robot_class(self.send_guard)
        self._robot_factory = robot_factory
        self.robot: Any = None  # a mecademicpy.robot.Robot (untyped) once connected
        key = config.key
        if key is None:  # DriverConfig refuses to be made without one
            raise DriverConfigError("no deployment key")
        self.encoder = Encoder(SENDER, key)
        self.approved_decoder = Decoder(ApprovedCommand, key)
        self.operator_decoder = Decoder(OperatorCommand, key)
        self.supervisor = MotionSupervisor(
            approver_id=sender_id_for(config.approver),
            limits=config.limits,
            staleness_s=config.staleness_s,
            controller=ControllerConfig(kp_per_s=config.kp_per_s, speed_scale=config.speed_scale),
        )
        self.operator_guard = StreamGuard(
            "operator command",
            binding=Binding.ANY,
            senders=frozenset(sender_id_for(name) for name in config.operators),
            max_age_s=config.operator_max_age_s,
        )
        self.error_report = ErrorReport()
        self._reject_throttle = Throttle(0.2)
        self._operator_throttle = Throttle(0.2)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._ops: queue.Queue[tuple[OperatorOp, str] | None] = queue.Queue()  # None: stop the worker
        self._threads: list[threading.Thread] = []
        self._robot_errors: queue.Queue[tuple[int, str]] = queue.Queue()  # (code, text)
        self._last_error_code = 0
        self._connected = False
        self._disconnected_flag = threading.Event()
        self._last_rt_ts: int | None = None  # robot timestamps (us)
        self._last_rt_change = time.monotonic()
        self._last_flags: int | None = None
        self._published_ts: int | None = None
        self._last_publish_s = 0.0
        self._last_sample: tuple[float, tuple[float, ...], tuple[float, ...]] = (0.0, (0.0,) * 6, (0.0,) * 6)
        self._operator_pause = False
        self.ticks = 0
        self.commands_sent = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Connect and set the robot up, then start the loop and listen on the bus."""
        self._connect_and_setup(initial=True)
        self.bus.subscribe(self.keys.approved_command, self._on_approved)
        self.bus.subscribe(self.keys.robot_operator, self._on_operator)
        for target in (self._loop, self._op_worker):
            t = threading.Thread(target=target, daemon=True, name=f"meca500-driver-{target.__name__}")
            t.start()
            self._threads.append(t)
        self._publish_event(
            EventSpec(Severity.INFO, 0, "DRIVER_READY", f"Meca500 driver ready on {self.config.robot_address}")
        )

    def stop(self) -> None:
        self._stop.set()
        self._ops.put(None)
        for t in self._threads:
            t.join(timeout=3.0)
        robot = self.robot
        if robot is not None:
            try:
                if self._connected:
                    self._send_velocity((0.0,) * 6, None)
                    robot.PauseMotion()
                robot.Disconnect()
            except Exception as exc:  # broad on purpose: shutting down: log and go on
                log.warning("while stopping the Meca500 driver: %s", exc)

    def stats(self) -> dict[str, Any]:
        """Counters for people and soak tests: approvals accepted, refused (by reason), lost on the way
        (sequence gaps within a session), accepted out of order; operator commands refused."""
        sup = self.supervisor
        refused = dict(self.approved_decoder.rejected)
        for k, v in sup.rejected.items():
            refused[k] = refused.get(k, 0) + v
        return {
            "loop_ticks": self.ticks,
            "velocity_commands": self.commands_sent,
            "velocity_commands_not_sent": self.send_guard.dropped,
            # of those: cleared by the guard's first check, then too late at the write itself
            "velocity_commands_late_at_write": self.send_guard.expired_at_write,
            "send_guard_write": "compiled" if SEND_GUARD_COMPILED else "python",
            "approvals_accepted": sup.accepted,
            "approvals_refused": refused,
            "approvals_lost": self.approved_decoder.missed,
            "approvals_out_of_order": sup.accepted_out_of_order,
            "operator_refused": self.operator_decoder.rejected_total + self.operator_guard.rejected_total,
            "mode": sup.mode.value,
        }

    # ------------------------------------------------------------------ robot setup

    def _connect_and_setup(self, initial: bool) -> None:
        import mecademicpy.robot as mdr
        from mecademicpy.mx_robot_def import MxRobotStatusCode as St

        cfg = self.config
        self.send_guard.reset()  # a new connection starts with an empty transmit queue
        robot = self._robot_factory()
        callbacks = mdr.RobotCallbacks()
        callbacks.on_command_message = self._on_robot_message
        callbacks.on_disconnected = self._disconnected_flag.set
        robot.RegisterCallbacks(callbacks, run_callbacks_in_separate_thread=True)
        try:
            robot.Connect(cfg.robot_address, disconnect_on_exception=False, timeout=2.0)
        except Exception as exc:
            raise RobotSetupError(f"could not connect to the Meca500 at {cfg.robot_address}: {exc}") from exc
        self._disconnected_flag.clear()
        self.robot = robot
        self._connected = True
        t = cfg.setup_timeout_s
        try:
            robot.SetMonitoringInterval(cfg.monitoring_interval_s)
            robot.SetRealTimeMonitoring(St.MX_ST_RT_JOINT_POS, St.MX_ST_RT_JOINT_VEL)
            status = robot.GetStatusRobot(synchronous_update=True, timeout=t)
            if cfg.sim and not status.simulation_mode:
                if status.activation_state:
                    robot.DeactivateRobot()
                    robot.WaitDeactivated(timeout=t)
                robot.ActivateSim()
                robot.WaitSimActivated(timeout=t)
            if initial and cfg.activate and not status.error_status:
                robot.ActivateRobot()
                robot.WaitActivated(timeout=t)
                robot.Home()
                robot.WaitHomed(timeout=t)
            robot.SetVelTimeout(cfg.vel_timeout_s)
            # never ResumeMotion here: a (re)started driver leaves a paused robot paused and stays halted
            # (NOT_ARMED) until the operator's RESUME_MOTION
            status = robot.GetStatusRobot(synchronous_update=True, timeout=t)
            if status.error_status:
                with self._lock:
                    step = self.supervisor.halt(
                        "ROBOT_ERROR",
                        self._last_error_code,
                        "the robot is in error at connection; the operator must reset it",
                    )
                self._publish_events(step)
            # the loop reads the cyclic joint samples, which mecademicpy refuses to give before the first one
            # came: a robot already activated and homed (a restarted driver, a reconnection) gets here sooner
            deadline = time.monotonic() + t
            while True:
                try:
                    robot.GetRtJointPos(include_timestamp=True, synchronous_update=False)
                    robot.GetRtJointVel(include_timestamp=True, synchronous_update=False)
                    break
                except mdr.InvalidStateError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.002)
        except Exception as exc:
            raise RobotSetupError(f"Meca500 setup failed at {cfg.robot_address}: {exc}") from exc
        self._last_rt_ts = None
        self._last_rt_change = time.monotonic()

    def _on_robot_message(self, message) -> None:
        from mecademicpy.mx_robot_def import robot_status_code_info

        info = robot_status_code_info.get(message.id)
        if info is not None and info.is_error:
            # 1011 "already in error" answers commands sent while in error: a consequence, never the cause
            if int(message.id) != 1011:
                self._last_error_code = int(message.id)
                self.error_report.on_message(int(message.id), time.monotonic())
            self._robot_errors.put((int(message.id), str(message.data)))

    # ------------------------------------------------------------------ bus inputs

    def _on_approved(self, payload: bytes) -> None:
        now = stamp_ns()
        rec = self.approved_decoder.decode(payload)
        if rec is None:
            self._reject_event("undecodable", self.approved_decoder.last_error or "bad record")
            return
        with self._lock:
            verdict = self.supervisor.offer(rec, now)
            if verdict.step is not None:
                self._carry_out(verdict.step)
        if not verdict.accepted:
            self._reject_event(verdict.reason, verdict.text)

    def _reject_event(self, reason: str, text: str) -> None:
        """One REJECTED_COMMAND event per 0.2 s at most, whatever a peer sends; the count says how many."""
        n = self._reject_throttle.report(time.monotonic())
        if n is None:
            return
        total = self.approved_decoder.rejected_total + sum(self.supervisor.rejected.values())
        self._publish_event(
            EventSpec(
                Severity.WARNING, n, "REJECTED_COMMAND", f"{reason}: {text} ({n} since the last report, {total} in all)"
            )
        )

    def _reject_operator(self, text: str) -> None:
        n = self._operator_throttle.report(time.monotonic())
        if n is not None:
            self._publish_event(
                EventSpec(Severity.WARNING, n, "REJECTED_OPERATOR", f"{text} ({n} since the last report)")
            )

    def _on_operator(self, payload: bytes) -> None:
        rec = self.operator_decoder.decode(payload)
        if rec is None:
            self._reject_operator(self.operator_decoder.last_error or "bad record")
            return
        verdict = self.operator_guard.check(rec, stamp_ns())
        if not verdict.ok:
            self._reject_operator(verdict.text)
            return
        try:
            op = OperatorOp(rec.message.op)
        except ValueError:
            self._reject_operator(f"unknown operator op {rec.message.op}")
            return
        if op is OperatorOp.SET_SCALE:
            return  # the twin's (its motion scale), not the driver's: no answer from here
        if op in (OperatorOp.STOP, OperatorOp.PAUSE_MOTION):
            # a stop never waits behind other operator work
            with self._lock:
                step = self.supervisor.halt(
                    "STOPPED_BY_OPERATOR", 0, f"stopped by operator {rec.message.operator!r}", Severity.INFO
                )
                self._operator_pause = True
            self._carry_out(step)
        self._ops.put((op, rec.message.operator))

    # ------------------------------------------------------------------ operator worker

    def _op_worker(self) -> None:
        while not self._stop.is_set():
            item = self._ops.get()
            if item is None:
                return
            op, who = item
            try:
                self._do_op(op)
            except Exception as exc:  # broad on purpose: every failure is published, the worker goes on
                self._publish_event(EventSpec(Severity.ERROR, 0, "OPERATOR_FAILED", f"{op.name} failed: {exc}"))
                continue
            self._publish_event(
                EventSpec(Severity.INFO, 0, f"OPERATOR_{op.name}", f"{op.name} done (operator {who!r})")
            )

    def _ensure_connected(self) -> None:
        if self._connected and self.robot is not None and self.robot.IsConnected():
            return
        if self.robot is not None:
            try:
                self.robot.Disconnect()
            except Exception:  # broad on purpose: already broken
                pass
        self._connect_and_setup(initial=False)
        self._publish_event(EventSpec(Severity.INFO, 0, "RECONNECTED", f"reconnected to {self.config.robot_address}"))

    def _do_op(self, op: OperatorOp) -> None:
        t = self.config.setup_timeout_s
        if op in (OperatorOp.RESET_ERROR, OperatorOp.RESUME_MOTION):
            self._ensure_connected()
        r = self.robot
        if op == OperatorOp.ACTIVATE:
            r.ActivateRobot()
            r.WaitActivated(timeout=t)
        elif op == OperatorOp.HOME:
            r.Home()
            r.WaitHomed(timeout=t)
        elif op == OperatorOp.DEACTIVATE:
            with self._lock:
                self._carry_out(
                    self.supervisor.halt("STOPPED_BY_OPERATOR", 0, "deactivated by the operator", Severity.INFO)
                )
            r.DeactivateRobot()
            r.WaitDeactivated(timeout=t)
        elif op == OperatorOp.RESET_ERROR:
            if r.GetStatusRobot(synchronous_update=True, timeout=t).error_status:
                r.ResetError()
                r.WaitErrorReset(timeout=t)
            self._last_error_code = 0
            self.error_report.clear()
        elif op == OperatorOp.RESUME_MOTION:
            status = r.GetStatusRobot(synchronous_update=True, timeout=t)
            if status.error_status:
                raise RuntimeError("the robot is still in error; send RESET_ERROR first")
            if r.GetSafetyStatus().stop_mask:
                raise RuntimeError("a safety stop condition is still active; release it first")
            if self.supervisor.mode is Mode.HALTED:
                # motion still queued in the robot (the last velocity command of a driver that died, one that
                # came as it paused) was approved for then, not now: resuming must not run it
                r.ClearMotion()
                r.WaitMotionCleared(timeout=t)
            r.SetVelTimeout(self.config.vel_timeout_s)
            r.ResumeMotion()
            r.WaitMotionResumed(timeout=t)
            with self._lock:
                self._operator_pause = False
                self.supervisor.resume()
        elif op in (OperatorOp.PAUSE_MOTION, OperatorOp.STOP):
            pass  # done at once in _on_operator
        elif op == OperatorOp.CLEAR_MOTION:
            r.ClearMotion()
            r.WaitMotionCleared(timeout=t)
        elif op == OperatorOp.ACTIVATE_SIM:
            r.ActivateSim()
            r.WaitSimActivated(timeout=t)
        elif op == OperatorOp.DEACTIVATE_SIM:
            r.DeactivateSim()
            r.WaitSimDeactivated(timeout=t)

    # ------------------------------------------------------------------ the loop

    def _carry_out(self, step: Step) -> None:
        """Send what the supervisor decided (call with self._lock held or from the loop)."""
        if step.kind == "move" and self._connected:
            if stamp_ns() > self.supervisor.expires_ns:
                return  # the approval ran out while this step was made (e.g. the process was frozen): send nothing
            self._send_velocity(step.qd, self.supervisor.expires_ns)
            self.commands_sent += 1
        elif step.kind == "stop" and self._connected:
            try:
                self._send_velocity((0.0,) * 6, None)
                self.robot.PauseMotion()
            except Exception as exc:  # broad on purpose: the robot is gone: it pauses by itself
                log.warning("stop command not delivered: %s", exc)
        self._publish_events(step)

    def _send_velocity(self, qd_rad_s, deadline_ns: int | None) -> None:
        """The one place a ``MoveJointsVel`` is sent: its approval deadline (None: a stop) goes to the
        send guard first, which checks it again when mecademicpy writes the bytes."""
        self.send_guard.expect(deadline_ns)
        self.robot.MoveJointsVel(*[v * _DEG for v in qd_rad_s])

    def _report_send_drops(self) -> None:
        dropped = self.send_guard.dropped
        if dropped != self._send_drops_seen:
            self._send_drop_throttle.hit(dropped - self._send_drops_seen)
            self._send_drops_seen = dropped
        new = self._send_drop_throttle.pending(time.monotonic())
        if new:
            self._publish_event(
                EventSpec(
                    Severity.WARNING,
                    0,
                    "MOTION_NOT_SENT",
                    f"{new} velocity command(s) not sent: their approval ran out before they reached the "
                    "robot's socket (was the driver frozen?)",
                )
            )

    def _publish_events(self, step: Step) -> None:
        for ev in step.events:
            self._publish_event(ev)

    def _publish_event(self, ev: EventSpec) -> None:
        msg = Event(int(ev.severity), int(ev.code), clip_utf8(ev.kind, 32), clip_utf8(ev.text, TEXT_BYTES))
        try:
            self.bus.publish(self.keys.robot_event, self.encoder.encode(msg))
        except Exception as exc:  # broad on purpose: the bus is closing
            log.warning("event not published: %s", exc)

    def _fault(self, kind: str, code: int, text: str) -> None:
        with self._lock:
            self._carry_out(self.supervisor.halt(kind, code, text))

    def _loop(self) -> None:
        period_ns = int(1e9 / self.config.loop_rate_hz)
        next_ns = time.monotonic_ns()
        while not self._stop.is_set():
            next_ns += period_ns
            now_ns = time.monotonic_ns()
            if next_ns < now_ns:
                next_ns = now_ns  # fell behind: do not burst
            else:
                time.sleep((next_ns - now_ns) * 1e-9)
            try:
                self._tick()
            except Exception as exc:  # broad on purpose: a robot call failed: that is a lost connection
                self._connected = False
                self._fault("CONNECTION_LOST", 0, f"robot I/O failed: {exc}")

    def _tick(self) -> None:
        self.ticks += 1
        robot = self.robot
        self._report_send_drops()
        while not self._robot_errors.empty():
            code, text = self._robot_errors.get_nowait()
            self._publish_event(EventSpec(Severity.ERROR, code, "ROBOT_ERROR_MESSAGE", f"[{code}] {text}"))
        report = self.error_report.due(time.monotonic())
        if report is not None:
            self._publish_event(report)
        if not self._connected or self._disconnected_flag.is_set() or not robot.IsConnected():
            if self._connected:
                self._connected = False
            self._fault("CONNECTION_LOST", 0, f"connection to the Meca500 at {self.config.robot_address} lost")
            self._publish_state(None, None, None, None)
            return
        status = robot.GetStatusRobot()
        safety = robot.GetSafetyStatus()
        # cached values from the cyclic stream (synchronous_update=False: nothing is sent to the robot)
        pos = robot.GetRtJointPos(include_timestamp=True, synchronous_update=False)
        vel = robot.GetRtJointVel(include_timestamp=True, synchronous_update=False)
        now = time.monotonic()
        if pos.timestamp != self._last_rt_ts:
            self._last_rt_ts = pos.timestamp
            self._last_rt_change = now
        q = [math.radians(v) for v in pos.data[:6]]
        if status.error_status:
            # stop at once; the event waits (briefly) for the error message that carries the code,
            # which the robot may deliver after the status flag
            self.error_report.on_flag(now)
            with self._lock:
                step = self.supervisor.halt("ROBOT_ERROR", 0, "the robot reported an error")
                self._carry_out(dataclasses.replace(step, events=()))
        elif safety.stop_mask:
            self._fault("SAFETY_STOP", 0, f"safety stop active (mask 0x{int(safety.stop_mask):x}); motion stopped")
        elif now - self._last_rt_change > self.config.monitor_stale_s:
            self._fault(
                "MONITORING_STALE", 0, f"no new robot sample for {now - self._last_rt_change:.3f} s; motion stopped"
            )
        elif not (status.activation_state and status.homing_state):
            if self.supervisor.mode is Mode.TRACKING:
                self._fault("NOT_READY", 0, "the robot is not activated and homed; motion stopped")
        elif status.pause_motion_status and self.supervisor.mode is Mode.TRACKING:
            self._fault("ROBOT_PAUSED", 0, "the robot paused motion on its own; motion stopped")
        with self._lock:
            step = self.supervisor.tick(stamp_ns(), q)
            if step.kind == "move" and now - self._last_rt_change > self.config.hold_sample_age_s:
                # the P law on an old sample would keep the last velocity going: command rest until samples come
                step = dataclasses.replace(step, qd=(0.0,) * 6)
            self._carry_out(step)
        self._publish_state(status, safety, pos, vel)

    def _flags(self, status, safety) -> int:
        f = RobotFlags(0)
        if status is None:
            return int(f)
        for attr, flag in (
            ("activation_state", RobotFlags.ACTIVATED),
            ("homing_state", RobotFlags.HOMED),
            ("simulation_mode", RobotFlags.SIM_MODE),
            ("error_status", RobotFlags.ERROR),
            ("pause_motion_status", RobotFlags.PAUSED),
            ("end_of_block_status", RobotFlags.END_OF_BLOCK),
        ):
            if getattr(status, attr):
                f |= flag
        if self._connected:
            f |= RobotFlags.CONNECTED
        if safety is not None and safety.stop_mask:
            f |= RobotFlags.SAFETY_STOP
        if self.supervisor.mode is Mode.TRACKING:
            f |= RobotFlags.MOTION_ENABLED
        if self.supervisor.armed:
            f |= RobotFlags.ARMED
        return int(f)

    def _publish_state(self, status, safety, pos, vel) -> None:
        flags = self._flags(status, safety)
        new_sample = pos is not None and pos.timestamp != self._published_ts
        now = time.monotonic()
        # without a robot link, a heartbeat (its flags say not connected) tells the twin the driver is alive;
        # with one, only new samples go out, so that frozen monitoring shows as a stale stream
        heartbeat = pos is None and now - self._last_publish_s >= 0.01
        if not new_sample and flags == self._last_flags and not heartbeat:
            return
        self._last_flags = flags
        self._last_publish_s = now
        if pos is None:
            t_s, q, qd = self._last_sample  # the last known joints (not zeros: the twin mirrors them)
        else:
            self._published_ts = pos.timestamp
            t_s = pos.timestamp * 1e-6
            q = tuple(math.radians(v) for v in pos.data[:6])
            qd = tuple(math.radians(v) for v in vel.data[:6]) if vel is not None and vel.enabled else (0.0,) * 6
            self._last_sample = (t_s, q, (0.0,) * 6)
        msg = RobotState(
            t_s,
            q,
            qd,
            flags,
            int(self._last_error_code if flags & RobotFlags.ERROR else 0),
            self.supervisor.approved_seq,
        )
        try:
            self.bus.publish(self.keys.robot_state, self.encoder.encode(msg))
        except Exception as exc:  # broad on purpose: the bus is closing
            log.warning("state not published: %s", exc)
