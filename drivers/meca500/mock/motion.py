"""The mock Meca500's arm: its state, its motion queue and the motion itself, one tick at a time.

Each joint moves toward its target under the Meca500 joint speed and acceleration limits
(``ik.params``), scaled by ``SetJointVel``/``SetJointAcc``. Velocity mode (``MoveJointsVel``)
holds the commanded velocity for ``SetVelTimeout`` seconds and then decelerates to rest. A
target outside the joint limits or an unreachable pose puts the arm in error exactly as the
robot does: the error code, es=1 and pm=1, the queue cleared with ``[3040]`` for queued
checkpoints. The state persists across connections, as on the robot.

Nothing here is thread-safe: :class:`~drivers.meca500.mock.server.MockMeca500` calls it under
its lock. Methods that produce messages for the client append them to ``out``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ik.kinematics import Meca500
from ik.params import DEFAULT_LIMITS, JOINT_ACCEL_LIMITS_RAD_S2, JOINT_SPEED_LIMITS_RAD_S, JointLimits

from .pose import DEG_PER_RAD, N_JOINTS, plan_pose


@dataclass
class Motion:
    """The motion under way: a joint move or path (``targets``, rad) or a velocity (``vel``, rad/s)."""

    kind: str  # "joints" | "vel" | "path"
    targets: list = field(default_factory=list)  # list of joint targets (rad) for joints/path
    vel: list = field(default_factory=list)  # rad/s for vel
    deadline: float = 0.0  # monotonic s: velocity command expiry


class MotionRecord:
    """The arm's last ``capacity`` engine ticks: (t_mono_s, q rad, qd rad/s) each, oldest first.

    One array allocated and written through at start (13 float64 a tick: 6.2 MB for 60 000 ticks),
    so that the mock's memory does not grow while it fills: the soak judges the memory of the
    processes that live through it, and a deque of tuples grew by tens of MB over its first minutes.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"a motion record needs a capacity of at least one tick, got {capacity}")
        self._rows = np.full((int(capacity), 1 + 2 * N_JOINTS), np.nan)
        self._t = np.full(int(capacity), np.nan)  # the times again, contiguous: searched without a copy
        self._count = 0  # ticks appended since the start

    def __len__(self) -> int:
        return min(self._count, len(self._rows))

    def append(self, t_s: float, q: list[float], qd: list[float]) -> None:
        i = self._count % len(self._rows)
        self._t[i] = t_s
        row = self._rows[i]
        row[0] = t_s
        row[1 : 1 + N_JOINTS] = q
        row[1 + N_JOINTS :] = qd
        self._count += 1

    def rows_since(self, since_s: float) -> np.ndarray:
        """A copy of the ticks at or after ``since_s`` (what is kept of them), oldest first, one row
        each: t_mono_s, q (6, rad), qd (6, rad/s). Cheap: call it under the mock's lock, and
        :func:`record_ticks` outside it."""
        cap, n = len(self._rows), self._count
        start = n % cap
        # the ring in time order is rows[start:] then rows[:start] (two sorted runs) once it is full
        runs = ((start, cap), (0, start)) if n > cap else ((0, n),)
        kept = [self._rows[a + int(np.searchsorted(self._t[a:b], since_s, side="left")) : b] for a, b in runs]
        return np.concatenate(kept)


def record_ticks(rows: np.ndarray) -> list[tuple[float, tuple, tuple]]:
    """:meth:`MotionRecord.rows_since`'s rows as (t_mono_s, q tuple rad, qd tuple rad/s)."""
    return [(r[0], tuple(r[1 : 1 + N_JOINTS]), tuple(r[1 + N_JOINTS :])) for r in rows.tolist()]


class SimulatedArm:
    """The arm behind the protocol (see the module docstring); times are ``time.monotonic()`` s.

    Queue items are tuples: ``("checkpoint", n)``, ``("set", attribute, value)``, ``("delay", s)``,
    ``("move", Motion)``, ``("rel", dq rad)``, ``("vel", qd rad/s)``, ``("pose", pose, linear)``.
    """

    def __init__(
        self,
        limits: JointLimits = DEFAULT_LIMITS,
        activation_s: float = 0.05,
        homing_s: float = 0.05,
        record_len: int = 60000,
    ):
        self.limits = limits
        self.kin = Meca500()
        self.activation_s = activation_s
        self.homing_s = homing_s
        self.q = [0.0] * N_JOINTS  # rad
        self.qd = [0.0] * N_JOINTS  # rad/s
        self.activated = self.homed = self.error = self.paused = False
        self.sim_mode = 0
        self.error_code = 0
        self.safety_stop = False
        self.joint_vel_pct = 25.0
        self.joint_acc_pct = 100.0
        self.blending_pct = 100.0
        self.vel_timeout_s = 0.05
        self.queue: deque = deque()
        self.active: Motion | None = None
        #: ClearMotion was received: the motion in progress is dropped once the arm is at rest.
        self.clearing = False
        #: when the activation under way completes (None: none under way)
        self.activating_at: float | None = None
        #: Home arrived while the activation was under way: homing starts once it completes (as on the robot).
        self.home_after_activation = False
        #: when the homing under way completes (None: none under way)
        self.homing_at: float | None = None
        #: (due time, message) of an error message held back by :meth:`enter_error_status_first`
        self.pending_error_message: tuple[float, str] | None = None
        self.record = MotionRecord(record_len)

    # ------------------------------------------------------------------ state

    def moving(self) -> bool:
        return any(v != 0.0 for v in self.qd)

    def status_tuple(self) -> tuple[int, ...]:
        """The ``[2007]`` status: activated, homed, sim, error, paused, end of block, end of movement."""
        eob = int(self.active is None and not self.queue and not self.moving())
        eom = int(not self.moving())
        return (int(self.activated), int(self.homed), int(self.sim_mode), int(self.error), int(self.paused), eob, eom)

    def limit_violation(self, q_rad) -> str | None:
        """The robot's text for the first joint of ``q_rad`` outside the limits, None if all are inside."""
        for i, v in enumerate(q_rad):
            lo, hi = self.limits.lower[i], self.limits.upper[i]
            if not lo <= v <= hi:
                return (
                    f"Joint {i + 1} over limit "
                    f"({v * DEG_PER_RAD:.1f} not in [{lo * DEG_PER_RAD:.1f},{hi * DEG_PER_RAD:.1f}])."
                )
        return None

    def discard_queue(self, out: list[str]) -> None:
        for item in self.queue:
            if item[0] == "checkpoint":
                out.append(f"[3040][{item[1]}]")
        self.queue.clear()

    def hard_stop(self) -> None:
        self.active = None
        self.clearing = False
        self.qd = [0.0] * N_JOINTS

    def stop_velocity_motion(self) -> None:
        if self.active is not None and self.active.kind == "vel":
            self.active.deadline = 0.0

    def enter_error(self, code: int, text: str, out: list[str]) -> None:
        out.append(f"[{code}][{text}]")
        self.error = True
        self.error_code = code
        self.paused = True
        self.hard_stop()
        self.discard_queue(out)

    def enter_error_status_first(self, code: int, text: str, message_due: float, out: list[str]) -> None:
        """An error whose ``[code][text]`` message is held back until ``message_due`` (unless reset before)."""
        self.error = True
        self.error_code = code
        self.paused = True
        self.hard_stop()
        self.discard_queue(out)
        self.pending_error_message = (message_due, f"[{code}][{text}]")

    def set_safety_stop(self, active: bool, out: list[str]) -> None:
        """A PStop1 safety stop (3069): motion stops and pauses; released with active=False."""
        out.append(f"[3069][{1 if active else 0}]")
        self.safety_stop = active
        if active:
            self.hard_stop()
            self.paused = True

    def pause_for_lost_connection(self) -> None:
        """The robot pauses motion whenever the connection drops (``Robot.Connect`` docstring)."""
        if self.activated and not self.paused:
            self.paused = True
            self.stop_velocity_motion()

    # ------------------------------------------------------------------ motion

    def tick(self, now: float, dt: float, out: list[str]) -> None:
        """Advance the arm by ``dt`` s to ``now`` and record where it is."""
        self._advance(now, dt, out)
        self.record.append(now, self.q, self.qd)

    def _vmax(self, i: int, scale_pct: float) -> float:
        return JOINT_SPEED_LIMITS_RAD_S[i] * scale_pct / 100.0

    def _amax(self, i: int) -> float:
        return JOINT_ACCEL_LIMITS_RAD_S2[i] * self.joint_acc_pct / 100.0

    def _advance(self, now: float, dt: float, out: list[str]) -> None:
        pending = self.pending_error_message
        if pending is not None and now >= pending[0]:
            self.pending_error_message = None
            if self.error:
                out.append(pending[1])
        if self.activating_at is not None and now >= self.activating_at:
            self.activating_at = None
            self.activated = True
            self.paused = False
            self.vel_timeout_s = 0.05
            out.append("[2000][Motors activated.]")
            if self.home_after_activation:
                self.home_after_activation = False
                if not self.error:
                    self.homing_at = now + self.homing_s
            # homing ends on a later tick, so the client sees the as=1 push before [2002]
        elif self.homing_at is not None and now >= self.homing_at:
            self.homing_at = None
            if self.activated:
                self.homed = True
                out.append("[2002][Homing done.]")
        if self.error or not self.activated:
            self.qd = [0.0] * N_JOINTS
            return
        if self.paused:
            # decelerate whatever is moving, keep the queue
            self._step_velocity([0.0] * N_JOINTS, dt)
            if self.clearing and not self.moving():
                # a cleared motion is over once the arm is at rest: end of block (eob=1)
                self.active = None
                self.clearing = False
            return
        # dequeue instant items and the next motion
        while True:
            if self.active is not None and self.active.kind == "vel" and self.queue and self.queue[0][0] == "vel":
                self.active.vel = self.queue.popleft()[1]
                self.active.deadline = now + self.vel_timeout_s
                continue
            if self.active is not None or not self.queue:
                break
            item = self.queue.popleft()
            kind = item[0]
            if kind == "checkpoint":
                out.append(f"[3030][{item[1]}]")
            elif kind == "set":
                setattr(self, item[1], item[2])
            elif kind == "delay":
                self.active = Motion("vel", vel=[0.0] * N_JOINTS, deadline=now + item[1])
            elif kind == "move":
                self.active = item[1]
            elif kind == "rel":
                q = [a + b for a, b in zip(self.q, item[1], strict=True)]
                bad = self.limit_violation(q)
                if bad:
                    self.enter_error(1007, bad, out)
                    return
                self.active = Motion("joints", targets=[q])
            elif kind == "vel":
                self.active = Motion("vel", vel=item[1], deadline=now + self.vel_timeout_s)
            elif kind == "pose":
                path = plan_pose(self.kin, self.q, item[1], linear=item[2], limit_violation=self.limit_violation)
                if isinstance(path, str):
                    self.enter_error(1016, path, out)
                    return
                self.active = Motion("joints", targets=path)
        m = self.active
        if m is None:
            self._step_velocity([0.0] * N_JOINTS, dt)
            return
        if m.kind == "vel":
            want = m.vel if now < m.deadline else [0.0] * N_JOINTS
            want = [max(-self._vmax(i, 100.0), min(self._vmax(i, 100.0), v)) for i, v in enumerate(want)]
            self._step_velocity(want, dt)
            bad = self.limit_violation(self.q)
            if bad:
                self.enter_error(1007, bad, out)
                return
            if now >= m.deadline and not self.moving():
                self.active = None
        else:
            if self._step_position(m.targets[0], dt):
                m.targets.pop(0)
                if not m.targets:
                    self.active = None

    def _step_velocity(self, want, dt: float) -> None:
        qd = list(self.qd)
        for i in range(N_JOINTS):
            dv = want[i] - qd[i]
            a = self._amax(i) * dt
            qd[i] = want[i] if abs(dv) <= a else qd[i] + math.copysign(a, dv)
            self.q[i] += qd[i] * dt
        self.qd = qd

    def _step_position(self, target, dt: float) -> bool:
        """One tick of a per-joint trapezoidal move; True when every joint is at rest on target."""
        done = True
        qd = list(self.qd)
        for i in range(N_JOINTS):
            e = target[i] - self.q[i]
            vmax = self._vmax(i, self.joint_vel_pct)
            amax = self._amax(i)
            if abs(e) <= max(1e-9, amax * dt * dt) and abs(qd[i]) <= amax * dt:
                self.q[i] = target[i]
                qd[i] = 0.0
                continue
            done = False
            v_want = math.copysign(min(vmax, math.sqrt(2.0 * amax * abs(e))), e)
            dv = v_want - qd[i]
            qd[i] = v_want if abs(dv) <= amax * dt else qd[i] + math.copysign(amax * dt, dv)
            step = qd[i] * dt
            if abs(step) >= abs(e) and (step > 0) == (e > 0):
                self.q[i] = target[i]
                qd[i] = 0.0
            else:
                self.q[i] += step
        self.qd = qd
        return done
