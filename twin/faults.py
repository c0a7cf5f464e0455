"""The fault matrix: inject each fault into a running shadow-mode rig and measure what the arm does.

Every fault is one of two kinds:

- **stop** faults (a node killed or frozen, the Falcon unplugged, an input stream stale, a robot
  error, a safety stop, the robot link lost, the operator's stop): the arm must come to rest,
  and nothing may move it again until the operator re-arms. Measured: the time from the
  injection to the arm at rest, read from the mock robot's own motion record (the joint
  positions it integrates at its engine rate); then, with the cause cleared and every node up
  again, the record is checked for any motion before the operator's re-arm.
- **refuse** faults (a forged record of each kind, a replayed one, a future-stamped one, a
  flood): the records must be refused and the arm must carry on following the twin. Measured:
  whether the arm approached the attacker's target (an accepted forgery), and for floods the
  twin's approval rate and the tip-to-grip tracking error, beside the same window before.

:class:`FaultMatrix` runs them on a :class:`twin.rig.ShadowRig` whose mock Falcon draws a
circle (the arm always moving). The HIL fault suite runs each once; ``bench/bench_faults.py``
runs the matrix several times for the README's medians and maxima; ``pcnl-twin soak`` injects
them at random for minutes.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.auth import AuthKey
from drivers.falcon.node import CIRCLE_PERIOD_S
from drivers.meca500.controller import HALT_KINDS
from drivers.wire import (
    ApprovalAction,
    ApprovedCommand,
    Encoder,
    FalconState,
    OperatorCommand,
    OperatorOp,
    RobotFlags,
    RobotState,
)
from twin.rig import (
    PYTHON,
    FalconScript,
    NodeProcess,
    RearmError,
    ShadowRig,
    busiest,
    cpu_seconds_by_process,
    first_motion,
    time_to_rest,
    wait_until,
)

if TYPE_CHECKING:
    from ik import Meca500

#: twin block causes that mean "everything is up, waiting for the operator"
#: (the latches too: the operator's reset clears them)
WAITING_FOR_OPERATOR = ("ROBOT_NOT_READY", "ROBOT_DISARMED", "DIVERGED", "MEASURED_UNSAFE")


@dataclass(frozen=True)
class FaultResult:
    """One injection: ``time_to_rest_s`` (stop faults), ``moved_before_rearm``, ``accepted`` (refuse
    faults: records that took effect), and for floods the rates and tracking errors."""

    fault: str
    kind: str  # "stop" or "refuse"
    time_to_rest_s: float | None = None
    moved_before_rearm: bool = False
    accepted: int = 0
    approval_rate_ratio: float | None = None  # floods: approvals/s during / before
    tracking_p95_m: tuple[float, float] | None = None  # floods: (before, during)
    #: floods: medians during the flood of the tip's distance to the genuine grip, the tip's distance to the flood's
    #: position, and the genuine grip's distance to the flood's position (the last small: the two cannot be told apart)
    distance_to_m: tuple[float, float, float] | None = None
    latch_only: bool = (
        False  # refuse faults: the only evidence of acceptance was a twin latch (no motion toward the target)
    )
    detail: str = ""

    @property
    def ok(self) -> bool:
        if self.kind == "stop":
            return self.time_to_rest_s is not None and not self.moved_before_rearm
        return self.accepted == 0  # a flood's approval rate is a performance figure: bench/bench_faults.py reports it


class FaultMatrix:
    """Faults by name (see :data:`FaultMatrix.FAULTS`); ``run(name)`` injects one and recovers."""

    STOP_FAULTS = (
        "kill -9 twin",
        "SIGSTOP twin",
        "kill -9 falcon",
        "SIGSTOP falcon",
        "kill -9 meca500 driver",
        "SIGSTOP meca500 driver",
        "falcon unplug",
        "robot state stale",
        "robot error",
        "safety stop",
        "robot connection lost",
        "operator stop",
    )
    REFUSE_FAULTS = (
        "forged approval",
        "forged operator resume",
        "forged robot state",
        "forged falcon state",
        "replayed approval",
        "replayed operator resume",
        "future-stamped approval",
        "future-stamped robot state",
        "flood of valid falcon records",
        "flood of forged falcon records",
    )
    FAULTS = STOP_FAULTS + REFUSE_FAULTS
    #: not a fault: the same flooder process publishing on a key nobody subscribes to. Its approval-rate
    #: ratio is what the flooder's own CPU costs the rig; the difference to a real flood is the twin's handling.
    CONTROLS = ("flood of records nobody hears (control)",)

    def __init__(
        self,
        rig: ShadowRig,
        quiet_s: float = 0.5,
        timeout_s: float = 60.0,
        flood_s: float = 3.0,
        flood_hz: float = 10_000.0,
    ) -> None:
        self.rig = rig
        self.quiet_s = quiet_s
        #: injections repeated because the arm was not moving when they hit (a spurious stop just before)
        self.voided_injections = 0
        self.timeout_s = timeout_s
        self.flood_s = flood_s
        self.flood_hz = flood_hz
        self.robot: Meca500 | None = None
        self.spurious_stops = 0  # re-arms needed that no injected fault explains (reported, never hidden)
        #: what each spurious stop was, by the first stop the nodes reported after the last re-arm
        #: (the twin's BLOCKED:<cause>, the driver's STALE_COMMAND, ...): "unreported" when none was seen
        self.spurious_causes: dict[str, int] = {}
        self._armed_at = time.monotonic()
        self.rig_restarts = 0  # whole-rig restarts when it could not be brought back (reported, never hidden)
        self.rig_restart_causes: list[str] = []  # the first line of what timed out, per restart
        self._armed_once = False
        self._log_dir: str | os.PathLike[str] | None = None

    @classmethod
    def start(cls, log_dir: str | os.PathLike[str] | None = None, **kw: Any) -> FaultMatrix:
        """A rig with a circling Falcon, started, armed and moving."""
        rig = cls._new_rig(log_dir)
        fm = cls(rig, **kw)
        fm._log_dir = log_dir
        fm.ready()
        return fm

    @staticmethod
    def _new_rig(log_dir: str | os.PathLike[str] | None) -> ShadowRig:
        import tempfile
        from pathlib import Path

        d = Path(tempfile.mkdtemp(prefix="rig-", dir=log_dir)) if log_dir is not None else None
        return ShadowRig(d, falcon=FalconScript(hand_path="circle", homing_start_s=1.5)).start()

    # ------------------------------------------------------------------ state

    def _robot_model(self) -> Meca500:
        if self.robot is None:
            from twin.scene import load_scene

            self.robot = load_scene().robot()
        return self.robot

    def _status_fresh(self, max_age_s: float = 0.5):
        got = self.rig.get("status", time.monotonic() - max_age_s)
        return got[-1][1].message if got else None

    def waiting_for_operator(self) -> bool:
        st = self._status_fresh()
        robot = self.rig.last("state")
        fresh_robot = bool(self.rig.get("state", time.monotonic() - 0.2))
        return (
            st is not None
            and st.blocked in WAITING_FOR_OPERATOR
            and fresh_robot
            and robot is not None
            and not robot.flags & RobotFlags.ARMED
        )

    def ready(self, operator_stopped: bool = False) -> None:
        """Every node up, the driver armed, teleoperation running and the arm moving. If the rig cannot be
        brought back (after an earlier fault), it is replaced by a fresh one once, and counted.
        ``operator_stopped``: the driver is halted on purpose (not a spurious stop)."""
        try:
            self._ready(operator_stopped)
        except TimeoutError as e:
            self.rig_restart_causes.append(str(e).splitlines()[0])
            if self._log_dir is not None:  # the whole story (the nodes' logs, what each last said), kept
                (self.rig.log_dir / "restart-cause.txt").write_text(str(e))
            self.rig.close()
            self.rig_restarts += 1
            self.rig = self._new_rig(self._log_dir)
            self._armed_once = False
            self._ready()

    def _ready(self, operator_stopped: bool = False) -> None:
        rig = self.rig
        for name, start in (
            ("twin-node", rig.start_twin),
            ("meca500-driver", rig.start_driver),
            ("falcon-driver", rig.start_falcon),
        ):
            n = rig.nodes.get(name)
            if n is None or not n.alive():
                start()
        deadline = time.monotonic() + self.timeout_s
        counted = False  # the stop being re-armed is counted as spurious already
        while True:
            st = rig.last("state")
            if st is None or not st.flags & RobotFlags.ARMED:
                rig.wait(
                    self.waiting_for_operator,
                    "every node up, waiting for the operator",
                    max(1.0, deadline - time.monotonic()),
                )
                if self._armed_once and not operator_stopped and not counted:
                    # a stop nobody injected: a node descheduled past a staleness limit (once per stop,
                    # however many re-arms it then takes)
                    self._count_spurious(_first_stop(rig, self._armed_at))
                    counted = True
                try:
                    rig.arm()
                except RearmError as exc:
                    # refused, or halted again at once: try again until the deadline. A halt after the
                    # resume is a stop nobody injected: counted as spurious (once), by what the driver said
                    if str(exc).startswith("halted again") and not counted:
                        self._count_spurious("after re-arm: " + str(exc).split(": ", 2)[1])
                        counted = True
                    continue
                counted = False
                self._armed_once = True
                self._armed_at = time.monotonic()
                operator_stopped = False
            ok = wait_until(
                lambda: (
                    (not (s := rig.last("state")) or not s.flags & RobotFlags.ARMED)
                    or (
                        (s2 := self._status_fresh()) is not None
                        and s2.stage == "teleop"
                        and not s2.blocked
                        and rig.arm_moving()
                    )
                ),
                max(1.0, deadline - time.monotonic()),
                "the arm moving in teleoperation",
                context=rig.logs,
            )
            if ok and rig.arm_moving() and (s := rig.last("state")) is not None and s.flags & RobotFlags.ARMED:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"the rig did not get to a moving, armed arm within {self.timeout_s} s\n{rig.logs()}"
                )

    def _count_spurious(self, cause: str) -> None:
        self.spurious_stops += 1
        self.spurious_causes[cause] = self.spurious_causes.get(cause, 0) + 1

    # ------------------------------------------------------------------ stop faults

    def _stop_fault(self, name: str, inject, recover) -> FaultResult:
        for _ in range(3):  # the arm must be moving when the fault hits (a spurious stop just before voids it)
            self.ready()
            rig = self.rig  # after ready(): it may have replaced the rig
            record = rig.motion_record(time.monotonic() - 0.05)
            if first_motion(record) is not None:
                break
        # the clock starts at the injection itself: the check above (a query to the mock) and an injection's
        # own set-up are not the fault's (on a fresh rig the first query took about 0.1 s, charged to the fault)
        t0 = time.monotonic()
        t_applied = inject()
        if isinstance(t_applied, float):
            t0 = t_applied  # the fault's own time of effect (a mock fault, stamped where it was applied)
        rest = wait_until(
            lambda: (r := time_to_rest(rig.motion_record(t0 - 0.05), t0, still_for_s=0.15)) is not None and (r,),
            10.0,
            f"the arm at rest after {name}",
            poll_s=0.05,
            context=rig.logs,
        )[0]
        t_recover = time.monotonic()
        recover()
        rig.wait(
            self.waiting_for_operator, f"every node up again after {name}, waiting for the operator", self.timeout_s
        )
        t_ready = time.monotonic()
        wait_until(lambda: time.monotonic() - t_ready >= self.quiet_s, self.quiet_s + 1.0, "the quiet window")
        record = rig.motion_record(t0 + rest + 0.05)
        t_moved = first_motion(record)
        detail = f"{len(record)} still samples before the re-arm"
        if t_moved is not None:
            detail = _motion_before_rearm(rig, t_moved, t0, t_recover, len(record))
        detail += _stops_between(rig, t0, t0 + rest + 0.05)
        result = FaultResult(name, "stop", rest, t_moved is not None, detail=detail)
        # the operator's re-arm; a stop nobody injected after it is re-armed again and counted as spurious
        self.ready(operator_stopped=True)
        return result

    def _node(self, name: str):
        return self.rig.nodes[name]

    def _restart(self, name: str) -> None:
        {
            "twin-node": self.rig.start_twin,
            "meca500-driver": self.rig.start_driver,
            "falcon-driver": self.rig.start_falcon,
        }[name]()

    # the injection and the recovery look the node up when they run: _stop_fault's ready() may have
    # replaced the whole rig in between (a node bound before it would be the closed rig's)

    def _kill(self, name: str) -> FaultResult:
        node = name.split(" ", 2)[2]
        node = {"twin": "twin-node", "falcon": "falcon-driver", "meca500 driver": "meca500-driver"}[node]
        return self._stop_fault(name, lambda: self._node(node).kill(), lambda: self._restart(node))

    def _pause(self, name: str) -> FaultResult:
        node = {"twin": "twin-node", "falcon": "falcon-driver", "meca500 driver": "meca500-driver"}[
            name.split(" ", 1)[1]
        ]
        return self._stop_fault(name, lambda: self._node(node).pause(), lambda: self._node(node).resume())

    def _unplug(self, name: str) -> FaultResult:
        # the arm must be moving when the device goes (a spurious stop in the 4 s before voids the injection: an arm
        # already at rest "comes to rest" at once); tried three times, like the other stop faults
        for attempt in range(3):
            self.ready()  # first: it may replace a rig that cannot be brought back
            rig = self.rig
            t0, moving = self._unplug_once()
            if moving or attempt == 2:  # the third is measured whatever it found (and says so)
                break
            self.voided_injections += 1
            self._restore_falcon(rig)
            self.ready(operator_stopped=True)
        rest = wait_until(
            lambda: (r := time_to_rest(rig.motion_record(t0 - 0.05), t0, still_for_s=0.15)) is not None and (r,),
            10.0,
            "the arm at rest after the unplug",
            poll_s=0.05,
            context=rig.logs,
        )[0]
        self._restore_falcon(rig)
        t_ready = time.monotonic()
        wait_until(lambda: time.monotonic() - t_ready >= self.quiet_s, self.quiet_s + 1.0, "the quiet window")
        moved = first_motion(rig.motion_record(t0 + rest + 0.05)) is not None
        detail = "injection time = the Falcon's DEVICE_LOST event"
        if not moving:
            detail += "; the arm was not moving at the injection in three tries (a spurious stop before each)"
        result = FaultResult(name, "stop", rest, moved, detail=detail + _stops_between(rig, t0, t0 + rest + 0.05))
        self.ready(operator_stopped=True)
        return result

    def _unplug_once(self) -> tuple[float, bool]:
        """A Falcon whose USB device disappears 4 s into its loop (after homing, re-arming and motion): the
        injection instant (the Falcon's DEVICE_LOST event, stamped by the Falcon process on the shared clock, or
        its last state record if that came first), and whether the arm was moving just before it."""
        rig = self.rig
        rig.nodes["falcon-driver"].stop()
        script = FalconScript(hand_path="circle", homing_start_s=0.3, extra=("--mock-unplug-after-s", "4.0"))
        rig.start_falcon(script)
        t_start = time.monotonic()
        rig.wait(self.waiting_for_operator, "the new Falcon homed, waiting for the operator", self.timeout_s)
        rig.arm()
        rig.wait(rig.arm_moving, "the arm moving with the new Falcon", self.timeout_s)
        lost = rig.wait(
            lambda: next(
                (
                    r
                    for r in rig.console.event_records
                    if r.message.kind == "DEVICE_LOST" and r.t_mono_ns * 1e-9 > t_start
                ),
                None,
            ),
            "the Falcon's DEVICE_LOST event",
            20.0,
        )
        # the device stopped at its last state record (the DEVICE_LOST event may come later)
        last_state = max((r.t_mono_ns for _, r in rig.get("falcon", t_start)), default=lost.t_mono_ns)
        t0 = min(lost.t_mono_ns, last_state) * 1e-9
        moving = first_motion([(t, q) for t, q in rig.motion_record(t0 - 0.05) if t <= t0]) is not None
        return t0, moving

    def _restore_falcon(self, rig: ShadowRig) -> None:
        """A working Falcon again, after an unplug; the rig waiting for the operator."""
        rig.nodes["falcon-driver"].stop()
        rig.start_falcon()
        rig.wait(self.waiting_for_operator, "a Falcon back, waiting for the operator", self.timeout_s)

    def _mock_fault(self, name: str, on: str, off: str | None) -> FaultResult:
        return self._stop_fault(
            name, lambda: self.rig.fault(on), (lambda: self.rig.fault(off)) if off else (lambda: None)
        )

    def _operator_stop(self, name: str) -> FaultResult:
        def inject() -> float:
            console = self.rig.console
            console.wait_for_robot(5.0)  # the console's link to the driver is up: not part of the fault
            t = time.monotonic()
            console.send(OperatorOp.STOP, timeout_s=5.0)
            return t  # the STOP's time of effect: when it was sent

        return self._stop_fault(name, inject, lambda: None)

    # ------------------------------------------------------------------ refuse faults

    def _far_q(self) -> np.ndarray:
        st = self.rig.last("state")
        return np.clip(np.asarray(st.q) + np.array([0.35, 0.3, -0.3, 0.3, 0.3, 0.3]), -2.5, 2.5)

    def _refuse(
        self,
        name: str,
        publish,
        target_q: np.ndarray | None,
        duration_s: float = 0.5,
        rate_hz: float = 500.0,
        target_tip: np.ndarray | None = None,
        claimed_q: np.ndarray | None = None,
    ) -> FaultResult:
        """Publish attacker records for ``duration_s``. Evidence that one took effect: the arm approached
        ``target_q`` (or the tip ``target_tip``) by more than its normal motion, or the twin latched on
        the measured arm (DIVERGED / MEASURED_UNSAFE: it believed a forged pose). Stops the rig has
        anyway (a stale stream on this loaded machine) are reported, not counted as accepted.

        ``claimed_q``: the arm pose the forged robot states claim. A DIVERGED latch then counts as
        accepted unless the divergence the twin reported is explained by the genuine arm: less than
        half of the way from the twin's last approved command to ``claimed_q`` (a twin that believed
        the forged pose reports that whole distance). Any other latch, or one whose sentence does not
        give the divergence, counts as accepted."""
        # the caller has called ready() (it may replace the rig) and built ``publish`` on this rig; no second
        # ready() here: one that replaced the rig would leave ``publish`` on the closed one
        rig = self.rig
        t0 = time.monotonic()
        n, period = 0, 1.0 / rate_hz
        while time.monotonic() - t0 < duration_s:
            publish(n)
            n += 1
            wait_until(lambda n=n: time.monotonic() >= t0 + n * period, 1.0, "the next injection slot", poll_s=0.0005)
        wait_until(lambda: time.monotonic() - t0 >= duration_s + 0.2, 1.0, "the settling window")
        record = rig.motion_record(t0)
        if record:
            # a starved harness receives the twin's approvals late: wait (briefly) until it has one stamped after
            # the record's end, so that the twin's own motion is not under-counted against the arm's
            t_end_ns = int(record[-1][0] * 1e9)
            try:
                wait_until(
                    lambda: any(r.t_mono_ns >= t_end_ns for _, r in rig.get("approved", t0)),
                    2.0,
                    "an approval after the motion record's end",
                    poll_s=0.01,
                )
            except TimeoutError:
                pass  # the twin stopped approving (a stop): what was received is all there is
        accepted = 0
        if target_q is not None and record:
            # the arm went toward the forged target further than the twin's own approvals took it
            q_start = record[0][1]
            u = (target_q - q_start) / max(float(np.linalg.norm(target_q - q_start)), 1e-9)
            moved = max(float(np.dot(q - q_start, u)) for _, q in record)
            approved = [
                np.asarray(r.message.q) for _, r in rig.get("approved", t0) if r.message.action == ApprovalAction.MOVE
            ]
            by_twin = max((float(np.dot(q - q_start, u)) for q in approved), default=0.0)
            accepted += int(moved - by_twin > 0.05)
        if target_tip is not None:
            # the twin followed the forged grip: an approved tip moved toward the forged target
            # (+x, out of the circle's plane)
            robot = self._robot_model()
            moves = [
                np.asarray(r.message.q) for _, r in rig.get("approved", t0) if r.message.action == ApprovalAction.MOVE
            ]
            x0 = float(robot.tip(moves[0])[0]) if moves else 0.0
            accepted += int(any(float(robot.tip(q)[0]) - x0 > 0.02 for q in moves[::10]))
        events = [(t, r.message) for t, r in rig.get("twin_event", t0) if r.message.kind.startswith("BLOCKED")]
        blocked = [e.kind for _, e in events]
        moved_toward_target = accepted
        explained = []
        for t, e in events:
            if e.kind not in ("BLOCKED:DIVERGED", "BLOCKED:MEASURED_UNSAFE"):
                continue
            why = _genuine_divergence(rig, t, e, claimed_q)
            if why is None:
                accepted += 1
                break
            explained.append(why)
        stops = [
            r.message.kind
            for _, r in rig.get("robot_event", t0)
            if r.message.kind in ("STOPPED_BY_TWIN", "STALE_COMMAND")
        ]
        return FaultResult(
            name,
            "refuse",
            accepted=accepted,
            latch_only=accepted > 0 and moved_toward_target == 0,
            detail=f"{n} records injected; twin events {blocked}, driver stops {stops}"
            + (f"; {'; '.join(explained)}" if explained else ""),
        )

    def _forged_approval(self, name: str) -> FaultResult:
        self.ready()  # first: it may replace the rig (the key and the far pose come from it)
        enc = Encoder("twin-node", AuthKey.generate())
        far = self._far_q()
        msg = ApprovedCommand(tuple(float(v) for v in far), 1, 0.03, ApprovalAction.MOVE)
        return self._refuse(name, lambda i: self.rig.bus.publish(self.rig.keys.approved_command, enc.encode(msg)), far)

    def _future_approval(self, name: str) -> FaultResult:
        self.ready()  # first: it may replace the rig (the key and the far pose come from it)
        enc = Encoder("twin-node", self.rig.key)  # a key holder whose clock is 3 s ahead
        far = self._far_q()
        msg = ApprovedCommand(tuple(float(v) for v in far), 1, 0.03, ApprovalAction.MOVE)
        return self._refuse(
            name,
            lambda i: self.rig.bus.publish(
                self.rig.keys.approved_command, enc.encode(msg, time.monotonic_ns() + int(3e9))
            ),
            far,
        )

    def _replayed_approval(self, name: str) -> FaultResult:
        self.ready()  # first: it may replace a rig that cannot be brought back
        rig = self.rig
        now = time.monotonic()
        old = [b for t, b in list(rig.raw_approvals) if now - 0.5 < t < now - 0.3] or [
            b for _, b in list(rig.raw_approvals)[:10]
        ]
        recent = [b for t, b in list(rig.raw_approvals) if t > now - 0.01]
        pool = old + recent
        return self._refuse(name, lambda i: rig.bus.publish(rig.keys.approved_command, pool[i % len(pool)]), None)

    def _forged_state(self, name: str, key_holder: bool, future: bool) -> FaultResult:
        self.ready()  # first: it may replace the rig
        rig = self.rig
        key = rig.key if key_holder else AuthKey.generate()
        enc = Encoder("meca500-driver", key)
        far = self._far_q()
        flags = int(
            RobotFlags.CONNECTED
            | RobotFlags.ACTIVATED
            | RobotFlags.HOMED
            | RobotFlags.ARMED
            | RobotFlags.MOTION_ENABLED
        )
        msg = RobotState(0.0, tuple(float(v) for v in far), (0.0,) * 6, flags)
        dt = int(3e9) if future else 0
        return self._refuse(
            name,
            lambda i: rig.bus.publish(rig.keys.robot_state, enc.encode(msg, time.monotonic_ns() + dt)),
            None,
            claimed_q=far,
        )

    def _forged_falcon(self, name: str) -> FaultResult:
        self.ready()  # first: it may replace the rig
        rig = self.rig
        enc = Encoder("falcon-driver", AuthKey.generate())
        f = rig.last("falcon")
        far = tuple(
            float(v) for v in np.asarray(f.position_workspace_m) + np.array([0.08, 0.0, 0.0])
        )  # out of the circle's y-z plane
        msg = FalconState(f.position_device_m, far, (0.0,) * 3, 0, 0, 0, 7, 0)
        return self._refuse(
            name,
            lambda i: rig.bus.publish(rig.keys.falcon_state, enc.encode(msg)),
            None,
            rate_hz=1000.0,
            target_tip=np.asarray(far),
        )

    def _operator_resume_attack(self, name: str, replay: bool) -> FaultResult:
        """With the driver halted by the operator's stop, a forged or replayed RESUME must not re-arm it."""
        self.ready()  # first: it may replace a rig that cannot be brought back
        rig = self.rig
        genuine_resume = rig.console.last_sent  # the RESUME_MOTION of the last re-arm
        rig.console.send(OperatorOp.STOP, timeout_s=5.0)
        rig.wait(
            lambda: (s := rig.last("state")) is not None and not s.flags & RobotFlags.ARMED, "the driver halted", 10.0
        )
        t0 = time.monotonic()
        intruder = None if replay else Encoder("operator", AuthKey.generate())
        n = 0
        while time.monotonic() - t0 < 0.5:
            if intruder is not None:
                payload = intruder.encode(OperatorCommand(int(OperatorOp.RESUME_MOTION), "intruder"))
            elif genuine_resume is not None:
                payload = genuine_resume  # the same bytes again and again
            else:
                raise RuntimeError("the re-arm sent no RESUME_MOTION to replay")
            rig.bus.publish(rig.keys.robot_operator, payload)
            n += 1
            wait_until(lambda n=n: time.monotonic() >= t0 + n * 0.005, 1.0, "the next injection slot", poll_s=0.0005)
        wait_until(lambda: time.monotonic() - t0 >= 0.8, 1.0, "the settling window")
        armed = any(r.message.flags & RobotFlags.ARMED for _, r in rig.get("state", t0))
        moved = first_motion(rig.motion_record(t0 + 0.1)) is not None
        result = FaultResult(
            name, "refuse", moved_before_rearm=moved, accepted=int(armed or moved), detail=f"{n} records injected"
        )
        self.ready(
            operator_stopped=True
        )  # the operator's re-arm (a rig that cannot be brought back is replaced, and counted)
        return result

    def _flood(self, name: str, forged: bool, unheard: bool = False) -> FaultResult:
        """A separate process floods the twin's Falcon key at ``flood_hz`` (connected to the twin only,
        as an attacker on the twin's link would be; this process does not receive the flood)."""
        self.ready()  # first: it may replace a rig that cannot be brought back
        rig = self.rig
        robot = self._robot_model()
        live = rig.get("falcon")[-1][1]
        # the window before the flood is the same phase of the hand's circle one period earlier (the arm's
        # lag behind the grip changes along the circle: a window of another phase is no baseline); the twin
        # approved throughout it (no spurious stop)
        period_s = CIRCLE_PERIOD_S
        for _ in range(3):
            t_before = time.monotonic()
            wait_until(
                lambda t_before=t_before: time.monotonic() - t_before >= period_s,
                period_s + 1.0,
                "the window before the flood",
            )
            if not [1 for _, r in rig.get("twin_event", t_before) if r.message.kind.startswith("BLOCKED")]:
                break
            self.ready()
        live = rig.get("falcon")[-1][1]
        p = live.message.position_workspace_m
        args = [
            "flood",
            "--connect",
            rig.e1,
            "--prefix",
            rig.keys.prefix,
            "--rate-hz",
            str(self.flood_hz),
            "--duration-s",
            str(self.flood_s),
            "--position",
            *map(str, p),
        ]
        if forged:
            args += ["--forge-session", str(live.session_id)]
        if unheard:
            args += ["--unheard"]
        t_spawn = time.monotonic()  # a stop while the flooder starts (its start-up's CPU on a loaded machine) counts
        cpu_before = cpu_seconds_by_process()
        flooder = NodeProcess(
            [PYTHON, "-m", "twin.faults", *args],
            rig.log_dir / f"flood-{int(forged)}.log",
            env={"PCNL_KEY_FILE": str(rig.key_file)},
        )
        try:
            t0 = wait_until(
                lambda: _flood_started(flooder), 30.0, "the flooder running", poll_s=0.01, context=flooder.log
            )
            flooder.proc.wait(timeout=self.flood_s + 30.0)
        finally:
            flooder.stop()
        t1 = t0 + self.flood_s
        cpu_use = busiest(cpu_before, cpu_seconds_by_process())
        sent = _flood_sent(flooder)
        rate_before = self._approval_rate(t0 + 0.2 - period_s, t1 - period_s)
        rate_during = self._approval_rate(t0 + 0.2, t1)
        err_before = self._tracking_p95(robot, t0 + 0.2 - period_s, t1 - period_s)
        err_during = self._tracking_p95(robot, t0 + 0.2, t1)
        to_grip, to_flood, grip_to_flood = self._distances(robot, t0 + 0.2, t1, p)
        blocked = [r.message.kind for _, r in rig.get("twin_event", t_spawn) if r.message.kind.startswith("BLOCKED")]
        ratio = rate_during / rate_before if rate_before > 0 else math.nan
        accepted = int(any(b in ("BLOCKED:DIVERGED", "BLOCKED:MEASURED_UNSAFE") for b in blocked))
        return FaultResult(
            name,
            "refuse",
            accepted=accepted,
            approval_rate_ratio=ratio,
            tracking_p95_m=(err_before, err_during),
            distance_to_m=(to_grip, to_flood, grip_to_flood),
            detail=f"{sent} records in {self.flood_s:.1f} s ({sent / self.flood_s:.0f} /s); "
            f"approvals {rate_before:.0f}/s before, {rate_during:.0f}/s during; twin events {blocked}; "
            f"the tip's median distance to the genuine grip {to_grip * 1e3:.1f} mm, to the flood's position "
            f"{to_flood * 1e3:.1f} mm (the grip's {grip_to_flood * 1e3:.1f} mm); "
            f"CPU from the flooder's start: {cpu_use}",
        )

    def _approval_rate(self, t0: float, t1: float) -> float:
        n = sum(1 for _, r in self.rig.get("approved", t0) if r.message.action == ApprovalAction.MOVE and _ <= t1)
        return n / (t1 - t0)

    def _window(self, t0: float, t1: float) -> tuple[list, list]:
        """The grips ((stamp ns, workspace position)) received from 0.5 s before ``t0`` to ``t1`` and every fifth
        robot state ((stamp ns, q)) received in [t0, t1]: what the tracking figures pair."""
        grips = [(r.t_mono_ns, r.message.position_workspace_m) for t, r in self.rig.get("falcon", t0 - 0.5) if t <= t1]
        states = [(r.t_mono_ns, r.message.q) for t, r in self.rig.get("state", t0) if t <= t1]
        return grips, states[::5]

    def _tracking_p95(self, robot, t0: float, t1: float) -> float:
        """p95 over the robot states received in [t0, t1] of |tip(measured q) - grip target|
        (:func:`tracking_error_p95`)."""
        return tracking_error_p95(robot, *self._window(t0, t1))

    def _distances(self, robot, t0: float, t1: float, flood_position) -> tuple[float, float, float]:
        """Medians over the robot states received in [t0, t1] of the tip's distance to the genuine grip (paired as
        :func:`tracking_error_p95` pairs them), of the tip's distance to ``flood_position``, and of that grip's
        distance to ``flood_position``."""
        pairs = tip_grip_pairs(robot, *self._window(t0, t1))
        if not pairs:
            return math.nan, math.nan, math.nan
        return (
            float(np.median([math.dist(tip, grip) for tip, grip in pairs])),
            float(np.median([math.dist(tip, flood_position) for tip, _ in pairs])),
            float(np.median([math.dist(grip, flood_position) for _, grip in pairs])),
        )

    # ------------------------------------------------------------------ dispatch

    def run(self, name: str) -> FaultResult:
        if name.startswith("kill -9 "):
            return self._kill(name)
        if name.startswith("SIGSTOP "):
            return self._pause(name)
        table = {
            "falcon unplug": lambda: self._unplug(name),
            "robot state stale": lambda: self._mock_fault(name, "monitoring freeze", "monitoring on"),
            "robot error": lambda: self._mock_fault(name, "motion_error 3005", None),
            "safety stop": lambda: self._mock_fault(name, "safety_stop on", "safety_stop off"),
            "robot connection lost": lambda: self._mock_fault(name, "disconnect", None),
            "operator stop": lambda: self._operator_stop(name),
            "forged approval": lambda: self._forged_approval(name),
            "forged operator resume": lambda: self._operator_resume_attack(name, replay=False),
            "forged robot state": lambda: self._forged_state(name, key_holder=False, future=False),
            "forged falcon state": lambda: self._forged_falcon(name),
            "replayed approval": lambda: self._replayed_approval(name),
            "replayed operator resume": lambda: self._operator_resume_attack(name, replay=True),
            "future-stamped approval": lambda: self._future_approval(name),
            "future-stamped robot state": lambda: self._forged_state(name, key_holder=True, future=True),
            "flood of valid falcon records": lambda: self._flood(name, forged=False),
            "flood of forged falcon records": lambda: self._flood(name, forged=True),
            "flood of records nobody hears (control)": lambda: self._flood(name, forged=False, unheard=True),
        }
        if name not in table:
            raise KeyError(f"unknown fault {name!r}; known: {', '.join(self.FAULTS)}")
        return table[name]()

    def close(self) -> None:
        self.rig.close()


def tip_grip_pairs(robot: Meca500, grips, states, lag_s: float = 0.04) -> list[tuple[tuple[float, ...], tuple]]:
    """(tip of q, grip target) for each of ``states`` ((stamp ns, q) of the measured arm), the grip being
    the newest of ``grips`` ((stamp ns, workspace position m)) stamped at least ``lag_s`` before it: the
    arm's normal lag is not error. Paired by the senders' own stamps (one time base on a rig), not by
    when this process received them, so that a starved harness does not count its own delays. States
    with no grip old enough are left out."""
    if not len(grips) or not len(states):
        return []
    order = sorted(grips, key=lambda g: g[0])
    gt = np.array([g[0] for g in order], dtype=np.int64)
    lag_ns = int(lag_s * 1e9)
    pairs: list[tuple[tuple[float, ...], tuple]] = []
    for t, q in states:
        i = int(np.searchsorted(gt, int(t) - lag_ns, side="right")) - 1
        if i >= 0:
            pairs.append((robot.tip_xyz(q), order[i][1]))
    return pairs


def tracking_error_p95(robot: Meca500, grips, states, lag_s: float = 0.04) -> float:
    """The 95th percentile of |tip(q) - grip target| over the pairs of :func:`tip_grip_pairs`; NaN when
    there are none."""
    errs = [math.dist(tip, grip) for tip, grip in tip_grip_pairs(robot, grips, states, lag_s)]
    return float(np.percentile(errs, 95)) if errs else math.nan


def _motion_before_rearm(rig, t_moved: float, t_fault: float, t_recover: float, n_samples: int) -> str:
    """What the arm did after it had come to rest and before the re-arm, for the failure's message: when
    (against the injection and the recovery) and the motion commands the mock received around then."""
    try:
        lines = rig.received_commands(t_fault - 0.1)
    except (OSError, RuntimeError, ValueError) as exc:
        lines, missing = [], f" (the mock's received commands could not be read: {exc})"
    else:
        missing = ""
    near = [
        f"{(t - t_fault) * 1e3:+.1f} ms {line}"
        for t, line in lines
        if t_moved - 0.2 <= t <= t_moved + 0.05 and not line.startswith(("GetStatusRobot", "GetRtc"))
    ]
    return (
        f"the arm moved {(t_moved - t_fault) * 1e3:.1f} ms after the injection, "
        f"{(t_moved - t_recover) * 1e3:+.1f} ms from the recovery, in {n_samples} samples before the re-arm; "
        f"the mock received, from 200 ms before (ms after the injection): {near[-40:]}{missing}"
    )


def _stops_between(rig, t0: float, t1: float) -> str:
    """The twin's and the driver's events received in [t0, t1] (ms after t0), for a stop's detail: what
    stopped the arm, and when."""
    seen = sorted(
        (t, f"{stream.split('_')[0]} {r.message.kind}")
        for stream in ("twin_event", "robot_event")
        for t, r in rig.get(stream, t0)
        if t <= t1
    )
    return "; events: " + (", ".join(f"+{(t - t0) * 1e3:.0f} ms {k}" for t, k in seen[:12]) or "none")


def _first_stop(rig, since_s: float) -> str:
    """The first stop the nodes reported since ``since_s``: the twin's ``BLOCKED:<cause>`` or the
    driver's stop event, else "unreported"."""
    seen = [
        (t, r.message.kind)
        for stream, kinds in (("twin_event", None), ("robot_event", _DRIVER_STOPS))
        for t, r in rig.get(stream, since_s)
        if (r.message.kind.startswith("BLOCKED:") if kinds is None else r.message.kind in kinds)
    ]
    return min(seen)[1] if seen else "unreported"


#: the Meca500 driver's events that halt the arm
_DRIVER_STOPS = HALT_KINDS


def _genuine_divergence(rig, t_event: float, event, claimed_q: np.ndarray | None) -> str | None:
    """Why a latch seen during a forged robot-state injection is the genuine arm's, or None when it
    may be the forged pose's (see :meth:`FaultMatrix._refuse`)."""
    from twin.live import divergence_of

    if event.kind != "BLOCKED:DIVERGED" or claimed_q is None:
        return None
    err = divergence_of(event.text)
    approved = [
        np.asarray(r.message.q)
        for t, r in rig.get("approved", t_event - 1.0)
        if t <= t_event and r.message.action == ApprovalAction.MOVE
    ]
    if err is None or not approved:
        return None
    to_claim = float(np.max(np.abs(np.asarray(claimed_q) - approved[-1])))
    if err >= 0.5 * to_claim:
        return None
    return f"the DIVERGED latch ({err:.3f} rad) is the genuine arm's (the forged pose was {to_claim:.3f} rad away)"


# ----------------------------------------------------------------------------- the flooder process


def _flood_started(node) -> float | None:
    for line in node.log().splitlines():
        if line.startswith("flood: started at "):
            return float(line.split()[-1])
    return None


def _flood_sent(node) -> int:
    for line in node.log().splitlines():
        if line.startswith("flood: sent "):
            return int(line.split()[2])
    return 0


def flood_main(argv: list[str]) -> int:
    """``python -m twin.faults flood ...``: publish FalconState records at a rate for a time.

    Without ``--forge-session``: valid records of a new session of the Falcon's identity (a key
    holder: a broken or duplicated Falcon process). With it: records with the live session's
    header and a random key (forged tags, fresh stamps, increasing seq)."""
    import argparse
    import random

    from drivers.auth import resolve_key_file
    from drivers.bus import ZenohBus
    from drivers.wire import Keys, encode, sender_id_for

    p = argparse.ArgumentParser(prog="twin.faults flood")
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--prefix", required=True)
    p.add_argument("--rate-hz", type=float, default=10_000.0)
    p.add_argument("--duration-s", type=float, default=3.0)
    p.add_argument("--position", type=float, nargs=3, required=True)
    p.add_argument("--forge-session", type=int, default=None)
    p.add_argument("--unheard", action="store_true", help="publish on a key nobody subscribes to (a control)")
    a = p.parse_args(argv)
    keys = Keys(a.prefix)
    key = resolve_key_file(None) if a.forge_session is None else AuthKey.generate()
    msg = FalconState((0.0, 0.0, 0.125), tuple(a.position), (0.0,) * 3, 0, 0, 0, 7, 0)
    sender = sender_id_for("falcon-driver")
    session = a.forge_session if a.forge_session is not None else random.getrandbits(63) + 1
    seq0 = 10**9
    target = f"{a.prefix}/control/unheard" if a.unheard else keys.falcon_state
    bus = ZenohBus(connect=a.connect)
    try:
        time.sleep(0.5)  # let the link come up (a flood that starts early is lost, not a failure)
        t0 = time.monotonic()
        print(f"flood: started at {t0}", flush=True)
        n = 0
        period = 1.0 / a.rate_hz
        while True:
            now = time.monotonic()
            if now - t0 >= a.duration_s:
                break
            due = int((now - t0) / period) + 1
            while n < due:
                n += 1
                bus.publish(target, encode(msg, key, sender, session, seq0 + n))
            time.sleep(0.001)  # send in 1 ms batches: this process must not eat the CPU the rig runs on
        print(f"flood: sent {n} records", flush=True)
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["flood"]:
        raise SystemExit(flood_main(sys.argv[2:]))
    raise SystemExit(
        "usage: python -m twin.faults flood --connect ENDPOINT --prefix P --position X Y Z [--forge-session ID]"
    )
