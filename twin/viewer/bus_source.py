"""Tick reports from a running system's bus, read-only: what ``pcnl-twin view --connect`` shows.

:class:`BusSource` subscribes to what the nodes publish anyway and never publishes anything (it
holds no :class:`~drivers.wire.Encoder`; the deployment key is used only to verify what it reads).
Every record is verified with the key and judged by a :class:`drivers.guard.StreamGuard` (the
right sender identity, not from the future, in order, one session followed) before it is shown;
a record that fails is counted and never shown.

The high-rate streams land in mailboxes (no Python per record) and are read ``rate_hz`` times a
second, newest first, verifying at most a few records per stream per read: bounded work whatever
arrives. What each read found becomes one :class:`twin.observe.TickReport` (mode ``"shadow"``):

- ``Keys.robot_state`` (the Meca500 driver): the measured joints and the tip;
- ``Keys.falcon_state`` (the Falcon driver): the trainee's tip target, when the Falcon is homed;
- ``Keys.twin_status`` (the twin): the stage (``WAITING``, ``HOMING``, then ``VERTICAL`` or
  ``ENGAGED`` by the teleoperation phase) and why approvals are blocked; no status for
  :data:`STATUS_STALE_S` is shown as a block of the viewer's own (``NO_TWIN_STATUS``);
- ``Keys.gate_verdict`` (the twin): the last verdict's codes, clearance and angle; the sentence
  comes from the twin's latest ``GATE_REJECTED`` or ``HOLD_UNSAFE`` event;
- ``Keys.joint_request`` (the twin): the rcm point once engaged;
- ``Keys.falcon_force`` (the twin): the haptic force.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from drivers.auth import AuthKey
from drivers.bus import Bus, BusClosedError
from drivers.clock import stamp_ns
from drivers.guard import InputStream, StreamGuard
from drivers.wire import (
    Decoder,
    Event,
    FalconForce,
    FalconHoming,
    FalconState,
    GateVerdict,
    JointRequest,
    Keys,
    Message,
    Record,
    RobotState,
    TwinStatus,
)
from ik import Meca500
from twin.observe import GateReport, Joints, TickObserver, TickReport, Vec3

if TYPE_CHECKING:
    from twin.scene import Scene

log = logging.getLogger("pcnl.twin.viewer.bus")

#: a twin status older than this is shown as "no twin status" (the twin publishes it at 5 Hz)
STATUS_STALE_S = 1.0
#: records older than this are not shown (a stream that stopped keeps its last value on screen)
MAX_AGE_S = 1.0
#: a force, a tip target or an rcm older than this is not drawn
MARK_STALE_S = 0.25
#: the mailbox of each stream, and how many records of it are verified per read at most
MAILBOX = 64
MAX_VERIFY = 8
#: events whose sentence explains a rejected verdict
REJECTION_EVENTS = frozenset({"GATE_REJECTED", "HOLD_UNSAFE"})


def _v3(v: tuple[float, ...] | np.ndarray) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def stage_name(status: TwinStatus) -> str:
    """The stage as a tick report names it: ``WAITING``, ``HOMING``, ``VERTICAL`` or ``ENGAGED``."""
    if status.stage == "teleop":
        return "ENGAGED" if status.phase == "rcm" else "VERTICAL"
    return status.stage.upper() or "UNKNOWN"


class BusSource:
    """Reads the bus ``rate_hz`` times a second and gives each new state to ``observe`` (module docstring).

    :meth:`poll` does one read (tests call it directly); :meth:`start` runs it on a thread of its own."""

    def __init__(
        self,
        bus: Bus,
        scene: Scene,
        key: AuthKey,
        observe: TickObserver,
        *,
        keys: Keys = Keys(),
        rate_hz: float = 30.0,
        twin_sender: str = "twin-node",
        robot_sender: str = "meca500-driver",
        falcon_sender: str = "falcon-driver",
        clock_ns: Callable[[], int] = stamp_ns,
    ):
        if not isinstance(key, AuthKey):
            raise TypeError("the viewer needs the deployment key (drivers.auth.AuthKey) to verify what it reads")
        if not (isinstance(rate_hz, (int, float)) and 0.5 <= rate_hz <= 120.0):
            raise ValueError(f"rate_hz must be in [0.5, 120], got {rate_hz!r}")
        self.bus = bus
        self.robot = Meca500(tool_length=scene.tool_length_m)
        self.observe = observe
        self.keys = keys
        self.rate_hz = float(rate_hz)
        self.clock_ns = clock_ns
        telemetry = twin_sender + "/telemetry"

        def stream(name: str, cls: type[Message], sender: str) -> InputStream:
            guard = StreamGuard.following(name, sender, rebind_after_s=0.5)
            return InputStream(cls, key, guard, rate_hz=4000.0, burst=MAILBOX, max_age_s=MAX_AGE_S)

        self.streams: dict[str, InputStream] = {
            keys.robot_state: stream("robot state", RobotState, robot_sender),
            keys.falcon_state: stream("Falcon state", FalconState, falcon_sender),
            keys.twin_status: stream("twin status", TwinStatus, telemetry),
            keys.gate_verdict: stream("gate verdict", GateVerdict, telemetry),
            keys.joint_request: stream("joint request", JointRequest, twin_sender + "/request"),
            keys.falcon_force: stream("haptic force", FalconForce, telemetry),
        }
        self.events = Decoder(Event, key)
        self.event_guard = StreamGuard.following("twin event", telemetry, rebind_after_s=0.5)
        self._mailboxes = {k: bus.mailbox(k, MAILBOX) for k in (*self.streams, keys.twin_event)}
        self._latest: dict[str, Record] = {}
        self._rejection_text: tuple[int, str] | None = None  # (t_mono_ns, sentence)
        self._started_ns = clock_ns()
        self.reports = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def rejected_records(self) -> int:
        """Records that failed their tag, schema or stream rules (never shown)."""
        return (
            sum(s.rejected_total for s in self.streams.values())
            + self.events.rejected_total
            + self.event_guard.rejected_total
        )

    def _take_events(self, now_ns: int) -> bool:
        new = False
        for payload in self._mailboxes[self.keys.twin_event].drain():
            rec = self.events.decode(payload)
            if rec is None or not self.event_guard.check(rec, now_ns).ok:
                continue
            msg = rec.message
            assert isinstance(msg, Event)
            if msg.kind in REJECTION_EVENTS:
                self._rejection_text = (rec.t_mono_ns, msg.text)
                new = True
        return new

    def poll(self, now_ns: int | None = None) -> TickReport | None:
        """Read what arrived; if anything did, build the report, give it to ``observe`` and return it."""
        now_ns = self.clock_ns() if now_ns is None else int(now_ns)
        new = self._take_events(now_ns)
        for key, inp in self.streams.items():
            rec, _ = inp.take(self._mailboxes[key].drain(), now_ns, MAX_VERIFY)
            if rec is not None:
                self._latest[key] = rec
                new = True
        status_age_s = self._age_s(self.keys.twin_status, now_ns)
        if not new and status_age_s <= STATUS_STALE_S:
            return None
        report = self.report(now_ns)
        self.reports += 1
        self.observe(report)
        return report

    def _age_s(self, key: str, now_ns: int) -> float:
        rec = self._latest.get(key)
        return math.inf if rec is None else (now_ns - rec.t_mono_ns) * 1e-9

    def _fresh(self, key: str, now_ns: int, limit_s: float) -> Message | None:
        rec = self._latest.get(key)
        if rec is None or (now_ns - rec.t_mono_ns) * 1e-9 > limit_s:
            return None
        return rec.message

    def report(self, now_ns: int) -> TickReport:
        """The state as read so far, as a tick report."""
        k = self.keys
        robot = self._latest.get(k.robot_state)
        q: Joints | None = None
        tip: Vec3 | None = None
        if robot is not None:
            assert isinstance(robot.message, RobotState)
            qv = robot.message.q
            q = (float(qv[0]), float(qv[1]), float(qv[2]), float(qv[3]), float(qv[4]), float(qv[5]))
            tip = _v3(self.robot.tip(np.asarray(q)))
        falcon = self._fresh(k.falcon_state, now_ns, MARK_STALE_S)
        target = None
        if isinstance(falcon, FalconState) and falcon.homing == FalconHoming.ALL:
            target = _v3(falcon.position_workspace_m)
        status_age_s = self._age_s(k.twin_status, now_ns)
        status = self._latest[k.twin_status].message if k.twin_status in self._latest else None
        if status_age_s > STATUS_STALE_S or not isinstance(status, TwinStatus):
            since = "yet" if math.isinf(status_age_s) else f"for {status_age_s:.1f} s"
            stage: str = "UNKNOWN" if not isinstance(status, TwinStatus) else stage_name(status)
            blocked: str | None = "NO_TWIN_STATUS"
            blocked_text: str | None = (
                f"no twin status {since}: is the twin node running, and linked to this viewer's endpoint?"
            )
        else:
            stage = stage_name(status)
            blocked = status.blocked or None
            blocked_text = (status.detail or None) if blocked else None
        request = self._fresh(k.joint_request, now_ns, MARK_STALE_S)
        rcm = None
        if isinstance(request, JointRequest) and request.rcm_engaged:
            rcm = _v3(request.rcm_point)
        force = self._fresh(k.falcon_force, now_ns, MARK_STALE_S)
        force_n = _v3(force.force_workspace_n) if isinstance(force, FalconForce) else (0.0, 0.0, 0.0)
        return TickReport(
            t_s=now_ns * 1e-9,
            now_ns=now_ns,
            mode="shadow",
            stage=stage,
            q_rad=q,
            tip_m=tip,
            tip_target_m=target,
            rcm_m=rcm,
            force_n=force_n,
            blocked_code=blocked,
            blocked_text=blocked_text,
            approved=blocked is None and status is not None,
            gate=self._gate(now_ns),
        )

    def _gate(self, now_ns: int) -> GateReport | None:
        rec = self._latest.get(self.keys.gate_verdict)
        if rec is None:
            return None
        v = rec.message
        assert isinstance(v, GateVerdict)
        text = ""
        if not v.ok and self._rejection_text is not None and abs(self._rejection_text[0] - rec.t_mono_ns) <= 1e9:
            text = self._rejection_text[1]
        return GateReport(
            ok=bool(v.ok),
            codes=tuple(c for c in v.reasons.split(",") if c),
            text=text,
            min_clearance_m=math.inf if v.min_clearance_m < 0 else float(v.min_clearance_m),
            surface_angle_deg=None if v.surface_angle_deg < 0 else float(v.surface_angle_deg),
        )

    # ------------------------------------------------------------------ the thread

    def start(self) -> BusSource:
        if self._thread is not None:
            raise RuntimeError("the bus source is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="twin-viewer-bus", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        while not self._stop.wait(period_s):
            try:
                self.poll()
            except BusClosedError:
                return
            except Exception:  # noqa: BLE001 - a bad read must not end the viewer
                log.exception("reading the bus failed")

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None
