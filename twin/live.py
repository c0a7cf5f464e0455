"""The twin's live loop in shadow mode: Falcon grip -> teleoperation -> safety gate -> approvals.

The loop's logic, written against :class:`drivers.bus.Bus` so that it runs on a
:class:`~drivers.bus.LocalBus` in the unit tests and on a :class:`~drivers.bus.ZenohBus`
in :mod:`twin.cli.twin_node`. Same pieces as the pure-sim rehearsal (:mod:`twin.rehearsal`):
:class:`twin.teleop.Teleop`, :class:`twin.gate.SafetyGate`, the baked haptic field and the
pybullet :class:`twin.world.TwinWorld`; here the arm is the live one.

Inputs (verified and decoded by :class:`drivers.wire.Decoder` with the deployment key, then
judged by a :class:`drivers.guard.StreamGuard`: the right sender identity, not from the future,
in order within its session, and from the one session followed; a bad record is counted and
never acted on). The two device streams arrive in mailboxes (:meth:`drivers.bus.Bus.mailbox`)
that keep the newest ``input_mailbox`` records without running any Python per record; each tick
scans them from the newest back and takes the newest acceptable one, verifying at most
``max_verify_per_tick`` (:meth:`drivers.guard.InputStream.take`): a flood of any kind costs
the loop bounded work, the newest genuine record wins, and what was skipped is counted:

- ``Keys.falcon_state`` (:class:`~drivers.wire.FalconState`): ``position_workspace_m`` is the
  trainee's tip target, valid only when ``homing == 7``; presses of one button
  (``LiveConfig.button_mask``, default ``Buttons.CENTER``) toggle the entry / RCM
  (``Teleop.step(button_pressed=True)``). A press is an up-to-down change of ``buttons``
  between two records accepted in order (so a dropped or refused record cannot fake one);
  presses are accumulated between ticks and discarded while the loop is blocked or homing.
- ``Keys.robot_state`` (:class:`~drivers.wire.RobotState`): the measured joints of the live arm,
  mirrored into the twin's world (``TwinWorld.set_joint_state``): shadow mode.
- ``Keys.robot_operator`` (:class:`~drivers.wire.OperatorCommand`, from the operator identities
  only, at most a second old, never replayed): ``RESET_ERROR`` clears the twin's latches
  (``DIVERGED``, ``MEASURED_UNSAFE``) once the measured arm passes the gate again.

Every tick (``LiveConfig.rate_hz``, absolute deadlines in a dedicated thread):

1. **Fail closed.** No approval at all while any of these holds (one ``BLOCKED:<CODE>`` event
   per change of cause on ``Keys.twin_event``): no robot state or older than ``robot_stale_s``;
   the robot not connected, activated and homed, or in error, safety stop or paused; the driver
   not armed by the operator (``ROBOT_DISARMED``); no Falcon state or older than
   ``falcon_stale_s``; the Falcon not homed; the measured arm farther than ``divergence_rad``
   (any joint) from the last approved command (``DIVERGED``: the twin no longer mirrors the
   arm); the measured arm at a pose the gate rejects (``MEASURED_UNSAFE``). ``DIVERGED`` and
   ``MEASURED_UNSAFE`` latch until the operator's ``RESET_ERROR``. While blocked the twin
   re-synchronises its command base ``q_base`` to the measured joints, so that approvals restart
   from where the arm is, but only onto a measured pose the gate passes.
   **Active stop:** on every blocked tick whose cause is a fault (anything but the robot not
   being ready or armed, when the driver is not moving the arm anyway) the twin publishes an
   ``ApprovedCommand`` with ``action = STOP``: the driver halts at once (within a tick of the
   fault being seen) and only the operator's resume re-arms it. :meth:`TwinLoop.stop` sends one
   too, so a twin that shuts down stops the arm at once.
2. **Homing stage** (``LiveConfig.go_home``, the documented start procedure): from the measured
   start pose, the twin approves a straight joint-space move to ``scene.home_q`` at at most
   ``home_speed_rad_s`` per joint (all joints arriving together), every step gate-checked like
   any other; teleoperation starts once the measured arm is within ``home_tolerance_rad``.
3. **Teleoperation stage**: ``Teleop.step(target, q_base, pressed)``, then
   ``gate.limit(q_base, request, rcm_point, period_s)`` (its ``verdict`` is exactly
   ``gate.check`` of the full step); :func:`twin.step_policy.decide_step`, the policy the
   rehearsal shares, decides what is approved. An ok verdict is approved. A rejected step: the
   farthest safe point of the step is approved only if ``safe_verdict.ok`` (fraction > 0);
   otherwise the arm is *held*: ``q_base`` is re-approved only if ``gate.check_pose(q_base, rcm)``
   passes now; if even that fails nothing is approved (``HOLD_UNSAFE``) and the twin sends a
   STOP. Holding rather than going silent on every rejection is the documented choice: the held
   pose is re-checked by the gate on the tick it is re-approved, so no approval is ever
   published that the gate did not pass on that tick, and the operator can back off without a
   latched stop. A step the IK cannot solve is held the same way.
4. Approvals go out as :class:`~drivers.wire.ApprovedCommand` (``request_seq`` = seq of the
   tick's :class:`~drivers.wire.JointRequest`, also published on ``Keys.joint_request``;
   ``valid_for_s`` <= 0.05 s) on ``Keys.approved_command``, the tick's first record: its joint
   request, verdict, force, guidance and status follow it at once (the command path is not kept
   waiting by the telemetry). :class:`~drivers.wire.GateVerdict`
   summaries go on ``Keys.gate_verdict`` at most ``verdict_rate_hz`` plus every rejection;
   rejections (rate-limited, with counts) and stage/phase changes go as Events on
   ``Keys.twin_event``.
5. **Haptics**: the force of the baked field at the twin's (mirrored) tip, with the tip
   velocity ``J(q) qd`` from the measured joint speeds, goes out as
   :class:`~drivers.wire.FalconForce` on ``Keys.falcon_force`` every tick; zero when haptics
   are disabled or the robot state is missing or stale. While the follow mode is CLUTCHED the
   field is off and the force is the clutch's gentle hold toward the clutch point
   (:func:`twin.teleop.clutch_hold_force`; the state of the tick before, so one tick late).
   Where the grip asks for a tip beyond the arm's reach (the free phase), a soft wall pushes it
   back (:func:`twin.teleop.reach_wall_force`): added to that force (one tick late), or, with the
   field rendered at the Falcon, the force record's whole content (the constraint force).

**Follow mode, clutch and scale** (:class:`twin.teleop.FollowMode`, through
``Teleop.operate``; states named after CRTK's). The follow mode is DISABLED while the loop is
blocked or homing (FAULT while a latch, ``DIVERGED`` or ``MEASURED_UNSAFE``, holds; the
operator's ``RESET_ERROR`` that clears the latch resets it to DISABLED), ALIGNING from the
teleoperation stage on (by default the tip is brought to the grip's expected pose, then
FOLLOWING once the grip is still: ``LiveConfig.align_mode``), then FOLLOWING: the tip target is
the tip at the hand-over plus ``scale`` times the grip's motion since then. The clutch button
(``LiveConfig.clutch_mask``, default ``Buttons.FORWARD``; never the entry button) held =
CLUTCHED: the arm is held, the grip moves freely, the release re-anchors. The operator's
``SET_SCALE`` (``OperatorCommand.value``, 0.1 to 2) is applied only while CLUTCHED or DISABLED:
``SCALE_SET`` or ``SCALE_REFUSED`` on ``Keys.twin_event`` answers it. State changes go out as
``FOLLOW_<STATE>`` events (at most one per ``event_interval_s``; a held-back change is reported
with its count) and in :class:`~drivers.wire.TwinStatus` (``follow``, ``scale``).

**Event-driven ticks** (``LiveConfig.event_driven``, the default): a subscription on
``Keys.falcon_state`` that only sets a :class:`threading.Event` (no decoding; the tick still takes
the records from the mailbox, with every rule above) wakes the loop thread as soon as a grip
sample arrives, so no sample waits for the clock; without samples the loop still ticks every
``period_s`` (staleness, homing, stops). Ticks are at least ``min_tick_interval_s`` apart: a sample
that arrives sooner waits, and at most one tick is pending (a wake that finds one pending is
counted as ``wakes_superseded``: the pending tick takes the newest record). More than
``WAKE_BURST_LIMIT`` samples between two ticks (a flood: the genuine stream brings one or two) stop the
early wakes for ``WAKE_BACKOFF_S`` (``wake_backoffs``; while the mailbox still shows the flood, the
backoff goes on) and undeclare the wake subscription (``wake_detaches``: no Python runs per flood
record on the bus thread, none takes the GIL from the loop). Meanwhile the loop ticks on a clock at
the genuine Falcon stream's own record interval (an average over accepted records only, which a
flood cannot move), at least ``min_tick_interval_s`` apart and at most a period: the rate its
samples would have woken it at, never faster than the event-driven loop. Every step's budget
is the time since the previous tick (at most ``period_s``): the tip speed cap, the homing speed
and the gate's speed check hold whatever the tick rate.
"""

from __future__ import annotations

import logging
import math
import queue
import re
import threading
import time
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.auth import AuthKey
from drivers.clock import stamp_ns
from drivers.falcon.codec import Buttons
from drivers.guard import Binding, InputStream, StreamGuard
from drivers.throttle import Throttle
from drivers.wire import (
    TEXT_BYTES,
    ApprovalAction,
    ApprovedCommand,
    Decoder,
    Encoder,
    Event,
    FalconForce,
    FalconHoming,
    FalconState,
    GateVerdict,
    GuidanceMode,
    JointRequest,
    Keys,
    OperatorCommand,
    OperatorOp,
    Record,
    RobotFlags,
    RobotState,
    Severity,
    TwinStatus,
    clip_utf8,
    sender_id_for,
)
from twin.approvals import ApprovalHistory
from twin.haptic_link import ABSOLUTE, FollowAnchors, HapticLink, HoldSpring
from twin.observe import DeferredTickObserver, TickObserver, TickReport, gate_report
from twin.step_policy import StepDecision, StepOutcome, decide_step
from twin.teleop import (
    AlignMode,
    Bore,
    FollowConfig,
    FollowError,
    FollowState,
    FollowUpdate,
    Phase,
    Teleop,
    teleop_solver,
)

if TYPE_CHECKING:
    from twin.gate import Verdict

log = logging.getLogger("pcnl.twin.live")

SENDER = "twin-node"
FALCON_SENDER = "falcon-driver"
ROBOT_SENDER = "meca500-driver"
#: the robot flags that must all be set before anything is approved
REQUIRED_ROBOT_FLAGS = RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED
#: any of these robot flags blocks approvals
BLOCKING_ROBOT_FLAGS = RobotFlags.ERROR | RobotFlags.SAFETY_STOP | RobotFlags.PAUSED
_ZERO3 = (0.0, 0.0, 0.0)
_NO_FORCE = FalconForce(_ZERO3)
_REQUIRED_FLAGS, _BLOCKING_FLAGS, _ARMED_FLAG = (
    int(REQUIRED_ROBOT_FLAGS),
    int(BLOCKING_ROBOT_FLAGS),
    int(RobotFlags.ARMED),
)
#: block causes for which no STOP is sent: the driver is not moving the arm in them, and a STOP
#: racing the operator's resume would undo it
NO_STOP_CAUSES = frozenset({"ROBOT_NOT_READY", "ROBOT_DISARMED"})
#: block causes that only the operator's RESET_ERROR clears
LATCHED_CAUSES = frozenset({"DIVERGED", "MEASURED_UNSAFE"})
_DIVERGENCE_RE = re.compile(r"measured arm is (\d+\.\d+) rad from the approved command")


def divergence_text(err_rad: float, limit_rad: float) -> str:
    """The sentence of a DIVERGED latch (:func:`divergence_of` reads it back)."""
    return (
        f"measured arm is {err_rad:.3f} rad from the approved command (limit {limit_rad:.3f} rad); "
        "the operator must reset"
    )


def divergence_of(text: str) -> float | None:
    """The divergence (rad) a DIVERGED latch's sentence gives (also inside a BLOCKED event), or None."""
    m = _DIVERGENCE_RE.search(text)
    return None if m is None else float(m.group(1))


#: event-driven ticks: more Falcon samples than this between two ticks is a flood (the genuine stream
#: brings one or two), and the loop then ticks on a clock, at the genuine stream's own rate, for
#: WAKE_BACKOFF_S: a flood cannot make it tick faster than its rate
WAKE_BURST_LIMIT = 8
WAKE_BACKOFF_S = 0.1


class LiveConfigError(ValueError):
    """A live-loop setting that cannot be used (named in the message)."""


@dataclass(frozen=True)
class LiveConfig:
    """Settings of the live loop (SI units)."""

    rate_hz: float = 500.0
    falcon_stale_s: float = 0.03  # the Falcon publishes at 1 kHz
    robot_stale_s: float = 0.04  # the driver publishes every robot sample (2 ms monitoring)
    divergence_rad: float = 0.05
    button_mask: int = Buttons.CENTER
    valid_for_s: float = 0.03
    input_mailbox: int = 64  # newest records kept per device stream between ticks
    max_verify_per_tick: int = 32  # tags checked per stream per tick at most (a forged flood's cost bound)
    haptics: bool = True
    verdict_rate_hz: float = 50.0
    event_interval_s: float = 0.2  # at most one rejection / bad-record event per interval
    status_rate_hz: float = 5.0
    go_home: bool = True
    home_speed_rad_s: float = 0.5
    home_tolerance_rad: float = 0.01
    sender: str = SENDER
    falcon_sender: str = FALCON_SENDER
    robot_sender: str = ROBOT_SENDER
    operators: tuple[str, ...] = ("operator",)
    timing_samples: int = 20_000  # per-tick compute times kept for the statistics (the last 40 s at 500 Hz)
    # follow mode (twin.teleop.FollowMode); flat fields so that the recorded settings stay plain JSON
    scale: float = 1.0  # motion scale, tip metres per grip metre (0.1 to 2)
    clutch_mask: int = Buttons.FORWARD  # the clutch button (held = CLUTCHED); never the entry button
    clutch_hold_stiffness_n_m: float = 20.0  # while clutched: the gentle pull toward the clutch point
    clutch_hold_max_n: float = 0.5
    align_mode: str = AlignMode.CATCH_UP.value  # "catch_up" or "hold" (twin.teleop.AlignMode)
    event_driven: bool = True  # a new Falcon sample wakes the loop at once (the clock still ticks)
    #: where the guidance field is rendered: "falcon" (the Falcon driver, every device cycle, told by a
    #: HapticGuidance record: twin.haptic_link) or "twin" (the twin evaluates it each tick and sends the force)
    haptics_at: str = "falcon"
    min_tick_interval_s: float = 0.0008  # event-driven ticks are at least this far apart

    def __post_init__(self) -> None:
        def positive(name: str, hi: float = math.inf) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= hi):
                raise LiveConfigError(f"{name} must be positive, finite and <= {hi}, got {v!r}")

        positive("rate_hz", 2000.0)
        positive("falcon_stale_s", 1.0)
        positive("robot_stale_s", 1.0)
        positive("divergence_rad", 1.0)
        positive("valid_for_s", 1.0)  # the driver's own staleness limit (30 ms by default) applies as well
        for name in ("input_mailbox", "max_verify_per_tick"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 4096):
                raise LiveConfigError(f"{name} must be an integer in [1, 4096], got {v!r}")
        positive("verdict_rate_hz", self.rate_hz)
        positive("event_interval_s", 60.0)
        positive("status_rate_hz", 50.0)
        positive("home_speed_rad_s", 2.0)
        positive("home_tolerance_rad", 0.1)
        if not (
            isinstance(self.button_mask, int) and self.button_mask in tuple(Buttons)
        ):  # one of the four buttons (not NONE or ALL)
            raise LiveConfigError(f"button_mask must be one button bit (1, 2, 4 or 8), got {self.button_mask!r}")
        if not (self.sender and self.falcon_sender and self.robot_sender and self.operators and all(self.operators)):
            raise LiveConfigError("sender identities must not be empty")
        if not (isinstance(self.clutch_mask, int) and self.clutch_mask in tuple(Buttons)):
            raise LiveConfigError(f"clutch_mask must be one button bit (1, 2, 4 or 8), got {self.clutch_mask!r}")
        if self.clutch_mask == self.button_mask:
            raise LiveConfigError(
                f"the clutch button ({Buttons(self.clutch_mask).name}) must not be the entry button that engages "
                "the rcm: pick another one"
            )
        positive("min_tick_interval_s", self.period_s)
        if self.haptics_at not in ("falcon", "twin"):
            raise LiveConfigError(f"haptics_at must be 'falcon' or 'twin', got {self.haptics_at!r}")
        self.follow_config()  # its own checks, as LiveConfigError

    def follow_config(self) -> FollowConfig:
        """The follow mode's settings (twin.teleop.FollowConfig) from these."""
        modes = [m.value for m in AlignMode]
        if self.align_mode not in modes:
            raise LiveConfigError(f"align_mode must be one of {modes}, got {self.align_mode!r}")
        try:
            return FollowConfig(
                scale=self.scale,
                align_mode=AlignMode(self.align_mode),
                hold_stiffness_n_m=self.clutch_hold_stiffness_n_m,
                hold_max_n=self.clutch_hold_max_n,
            )
        except (FollowError, ValueError) as exc:
            raise LiveConfigError(f"follow mode: {exc}") from None

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


class Stage(Enum):
    WAITING = "waiting"  # never unblocked yet
    HOMING = "homing"  # approving the gate-checked move to scene.home_q
    TELEOP = "teleop"  # following the operator


class _Outbox:
    """The tick's telemetry (joint request, verdict, force, guidance, status), held until the tick has
    published its approval or stop: the command goes out first, its records right after it, in order."""

    def __init__(self, bus: Any) -> None:
        self.bus = bus
        self._items: list[tuple[str, bytes]] = []
        # a bus that takes them all at once (twin.recording.bus.RecordingBus: one call into the recorder)
        self._publish_many = getattr(bus, "publish_many", None)

    def publish(self, key: str, payload: bytes) -> None:
        self._items.append((key, payload))

    def flush(self) -> None:
        items, self._items = self._items, []
        if not items:
            return
        if self._publish_many is not None:
            self._publish_many(items)
            return
        for key, payload in items:
            self.bus.publish(key, payload)


@dataclass(frozen=True)
class TickResult:
    """What one tick did (for tests and statistics)."""

    stage: Stage
    blocked: str | None  # the blocking cause's code, None when not blocked
    approved: tuple[float, ...] | None  # the q approved this tick, None if nothing was approved
    verdict_ok: bool | None  # the gate's verdict on the requested step (None: no step checked)
    reasons: tuple[str, ...]
    force_n: tuple[float, float, float]
    compute_s: float


class _ObserverThread:
    """Tick observers on a thread of their own (``TwinLoop.add_tick_observer(fn, on_thread=True)``).

    The loop's thread hands over each tick as a tuple of references to that tick's immutable
    state; this thread builds the reports and calls the observers, in tick order. The hand-over
    is a ``queue.SimpleQueue.put`` that wakes nobody (a fraction of a microsecond): waking a
    waiting thread cost the loop about 9 us a tick on these machines. This thread looks every
    ``poll_s`` instead and delivers what has come, yielding the GIL between ticks so that the
    loop never waits for more than one report. Bounded: with ``capacity`` ticks (seconds of them)
    waiting, a new tick is dropped and counted (``dropped``; the loop reports it in an
    ``OBSERVER_BEHIND`` event), never the loop delayed."""

    def __init__(self, deliver, capacity: int = 8192, poll_s: float = 0.005) -> None:
        self._deliver = deliver
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._capacity = int(capacity)
        self._poll_s = float(poll_s)
        self._closing = threading.Event()
        self.handed = 0  # ticks put (dropped ones included)
        self.dropped = 0
        self.delivered = 0
        self.failures = 0  # deliveries that raised past the loop's own handling (e.g. its event bus closed)
        self._thread = threading.Thread(target=self._run, name="twin-tick-observers", daemon=True)
        self._thread.start()

    def put(self, tick: tuple) -> None:
        self.handed += 1
        if self._queue.qsize() >= self._capacity:
            self.dropped += 1
        else:
            self._queue.put(tick)

    def _run(self) -> None:
        q = self._queue
        while True:
            closing = self._closing.wait(self._poll_s)
            while not q.empty():
                try:
                    self._deliver(q.get_nowait())
                except Exception:  # broad on purpose: the observers' thread outlives a failing report of a failure
                    self.failures += 1
                    if self.failures == 1 or self.failures % 1000 == 0:
                        log.exception("tick observers: delivering a tick failed (%d times)", self.failures)
                finally:
                    self.delivered += 1
                time.sleep(0)  # let a loop that waits for the GIL have it between two reports
            if closing:
                return

    def drain(self, timeout_s: float) -> bool:
        """Wait (polling every millisecond: a rare call) until every tick put so far has been delivered or dropped."""
        deadline = time.monotonic() + timeout_s
        while self.delivered + self.dropped < self.handed:
            if time.monotonic() >= deadline or not self._thread.is_alive():
                return False
            time.sleep(0.001)
        return True

    def close(self, timeout_s: float) -> None:
        """Deliver what is waiting, then end the thread."""
        self._closing.set()
        self._thread.join(timeout_s)


class TwinLoop:
    """The live loop on ``bus``; see the module docstring.

    ``gate`` (a :class:`twin.gate.SafetyGate`, built if None), ``world`` (a
    :class:`twin.world.TwinWorld` to mirror the arm into, or None) and ``field`` (a baked field
    with ``force_xyz``, or None for no haptics) are injected so that tests can share them. The
    gate and the world are used only from the thread that calls :meth:`tick`.
    """

    def __init__(
        self,
        bus,
        scene,
        config: LiveConfig = LiveConfig(),
        *,
        key: AuthKey,
        keys: Keys = Keys(),
        gate=None,
        world=None,
        field=None,
        clock_ns=stamp_ns,
        observer_thread: bool = False,
    ):
        if not isinstance(key, AuthKey):
            raise LiveConfigError("the twin needs the deployment key (drivers.auth.AuthKey)")
        self.bus = bus
        self._outbox = _Outbox(bus)
        self.clock_ns = clock_ns  # the clock records are judged by (CLOCK_MONOTONIC; injectable for tests)
        self.scene = scene
        self.config = config
        self.keys = keys
        self.robot = scene.robot()
        self.teleop = Teleop(
            teleop_solver(self.robot, scene.limits, scene.home_q),
            scene.port.center_m,
            period_s=config.period_s,
            follow=config.follow_config(),
            bore=Bore.of_port(scene.port, scene.tool_diameter_m),
        )
        if gate is None:
            from twin.gate import SafetyGate

            gate = SafetyGate(scene)
        self.gate = gate
        self.world = world
        self.field = field if config.haptics else None
        self.home_q = np.asarray(scene.home_q, dtype=float)
        self._home_step = np.full(6, config.home_speed_rad_s * config.period_s)
        self.approval_encoder = Encoder(config.sender, key)
        self.request_encoder = Encoder(config.sender + "/request", key)
        self.telemetry_encoder = Encoder(config.sender + "/telemetry", key)
        #: the guidance the Falcon driver renders itself (haptics_at="falcon"); None: the twin sends the force
        self.haptic_link: HapticLink | None = None
        if config.haptics_at == "falcon":
            try:
                self.haptic_link = HapticLink(self._outbox, self.keys, self.telemetry_encoder, self.field)
            except (ValueError, AttributeError) as exc:
                raise LiveConfigError(
                    f"haptics at the Falcon need a baked field that has a content hash ({exc}); "
                    "pass a baked field, or set haptics_at='twin' (--haptics-at twin)"
                ) from exc
        self.falcon_in = InputStream(
            FalconState,
            key,
            StreamGuard.following("Falcon state", config.falcon_sender, config.falcon_stale_s),
            rate_hz=2000.0,
            burst=16,
            max_age_s=config.falcon_stale_s,
        )
        self.robot_in = InputStream(
            RobotState,
            key,
            StreamGuard.following("robot state", config.robot_sender, config.robot_stale_s),
            rate_hz=2000.0,
            burst=16,
            max_age_s=config.robot_stale_s,
        )
        self.operator_decoder = Decoder(OperatorCommand, key)
        self.operator_guard = StreamGuard(
            "operator command",
            binding=Binding.ANY,
            senders=frozenset(sender_id_for(n) for n in config.operators),
            max_age_s=1.0,
        )
        self._lock = threading.Lock()
        self._falcon: Record[FalconState] | None = None  # latest accepted record
        self._robot: Record[RobotState] | None = None  # latest accepted record
        self._pressed = 0
        self._falcon_buttons: int | None = None  # buttons of the last accepted Falcon record (None: none yet)
        self._reset_requested = False
        self._scale_request: tuple[float, str] | None = None  # the newest SET_SCALE (value, operator), bus thread
        self._follow_last: FollowUpdate | None = None  # the follow mode's last transition, not yet reported
        self._follow_changes = 0
        self._last_follow_event = -math.inf
        self._last_tick_ns: int | None = None  # the previous tick's now_ns (its step budget)
        self._last_run_ns: int | None = None  # when the loop thread last started a tick (CLOCK_MONOTONIC)
        self._latched: tuple[str, str] | None = None  # DIVERGED / MEASURED_UNSAFE until the operator resets
        self._session_events: list[tuple[str, str]] = []
        self._field_throttle = Throttle(1.0)
        #: ticks whose IK step did not converge (the arm held): counted, and reported once an interval
        self._ik_throttle = Throttle(config.event_interval_s)
        #: ticks the teleoperation's reach or joint-speed limit shaped or held (twin.teleop): likewise
        self._limit_throttles = {kind: Throttle(config.event_interval_s) for kind in ("REACH_LIMIT", "SPEED_LIMIT")}
        self._operator_throttle = Throttle(config.event_interval_s)
        self._last_operator_refusal = ""  # why the newest refused operator command was refused (bus thread)
        self._mirrored_key: tuple[int, int, int] | None = None  # (sender, session, seq) of the sample last mirrored
        self.stage = Stage.WAITING
        self.q_base: np.ndarray | None = None
        #: the last approvals by seq: the arm is measured against the one the driver acknowledges
        self.approval_history = ApprovalHistory()
        self._blocked_code: str | None = "START"
        self._last_verdict_pub = -math.inf
        self._last_status_pub = -math.inf
        self._blocked_text = "starting"
        self._last_reject_event = -math.inf
        self._rejects_since_event = 0
        self._last_bad_event = -math.inf
        self._bad_seen = 0
        self._tip_prev: tuple[float, float, float] | None = None
        # counters
        self.ticks = 0
        self.approvals = 0
        self.rejections = 0
        self.holds = 0
        self.overruns = 0
        self.tick_errors = 0
        self.stops_sent = 0
        self._last_stop_why: str | None = None
        self.compute_s: deque = deque(maxlen=config.timing_samples)
        self.publish_s: deque = deque(maxlen=config.timing_samples)  # each approval's bus.publish call
        # tick observers (twin.observe): called with a TickReport at the end of every tick
        self._observers: list[TickObserver] = []  # called on the thread that ticks
        self._thread_observers: list[TickObserver] = []  # called on the observers' own thread
        #: where add_tick_observer puts an observer by default (the node: the viewer on the thread; the
        #: recording is a deferred observer, queued in order with the tick's records: add_deferred_tick_observer)
        self._observer_thread_default = bool(observer_thread)
        self._observer_thread: _ObserverThread | None = None
        self._deferred_observers: list[DeferredTickObserver] = []
        self.observer_errors = 0
        self._observer_throttle = Throttle(1.0)
        self._tick_verdict: Verdict | None = None  # the gate's verdict of this tick's step, for the observers
        self._guidance_args: tuple = (False, None, 0)  # this tick's (guiding, Falcon record, now_ns), for _done
        #: the teleoperation's wall at the edge of the arm's reach (twin.teleop.reach_wall_force): set by the
        #: tick's teleoperation step, zero on every tick that does not teleoperate
        self._wall_force: tuple[float, float, float] = _ZERO3
        self._guidance_inputs: tuple | None = None  # (the follow mode's anchor objects, FollowAnchors, HoldSpring)
        self._observer_drops_seen = 0
        self._last_observer_drop_event = -math.inf
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # event-driven ticks: a Falcon sample sets _wake (on the bus thread); the loop thread waits on it
        self._wake = threading.Event()
        self.wakes = 0
        self.wakes_superseded = 0  # samples that found a tick already pending (it takes the newest record)
        self.event_ticks = 0
        self.clock_ticks = 0
        self.wake_backoffs = 0  # times a flood of samples turned the early wakes off for WAKE_BACKOFF_S
        self._wakes_at_tick = 0
        self._backoff_until_ns = 0
        self._falcon_drained = 0  # Falcon records in the last tick's mailbox (a flood shows here with no wakes)
        self._falcon_interval_ns = 1e9 / config.rate_hz  # the genuine Falcon stream's record interval (averaged)
        self._falcon_drained_tick = 0  # the tick that drained them
        self._detached_tick = 0  # the last tick before the wake subscription was undeclared
        self.wake_detaches = 0  # times a flood had the wake subscription undeclared (no Python per record)
        # the two device streams go to mailboxes that keep the newest records without running Python
        # per sample (a flood costs the loop nothing until a tick scans the newest few); each tick
        # takes the newest acceptable record of each
        self._falcon_box = bus.mailbox(keys.falcon_state, config.input_mailbox)
        self._robot_box = bus.mailbox(keys.robot_state, config.input_mailbox)
        bus.subscribe(keys.robot_operator, self._on_operator)
        self._wake_bus = getattr(bus, "inner", bus)
        self._wake_sub: Any = None
        self._wake_throttle = Throttle(1.0)
        if config.event_driven:
            # the wake carries no data (the tick takes the records from the mailbox): subscribe below a
            # recording bus (twin.recording.bus.RecordingBus.inner), whose recorded inputs are what the
            # ticks drained, so that a replay feeds the same records to the same ticks
            self._wake_sub = self._wake_bus.subscribe(keys.falcon_state, self._on_falcon_sample)

    # ------------------------------------------------------------------ inputs (bus threads)

    def _take_inputs(self, now_ns: int, live_clock: bool, judge_ns: int | None) -> None:
        """Take the newest acceptable record of each device stream (the tick thread only).

        ``live_clock``: the tick runs on the loop's own clock (not a time given by a test or a
        replay); the records are then judged by the clock read after they were drained. A record
        that arrived after the tick's start (a thread descheduled for milliseconds on a loaded
        machine) is not "from the future" for having been stamped after ``now_ns``. ``judge_ns``:
        that time given (a replay: the recorded drain time)."""
        payloads = self._falcon_box.drain()
        robot_payloads = self._robot_box.drain()
        if judge_ns is not None:
            now_ns = max(now_ns, int(judge_ns))
        elif live_clock:
            now_ns = max(now_ns, self.clock_ns())
        self._falcon_drained, self._falcon_drained_tick = len(payloads), self.ticks
        rec, rebound = self.falcon_in.take(payloads, now_ns, self.config.max_verify_per_tick)
        if rebound:
            self._session_events.append(("Falcon state", "Falcon state: a new session (a restarted node) is followed"))
            self._falcon_buttons = None  # a new session: its first record sets the baseline, it is no press
        if rec is not None:
            buttons = rec.message.buttons
            if self._falcon_buttons is not None:
                self._pressed |= buttons & ~self._falcon_buttons & self.config.button_mask
            self._falcon_buttons = buttons
            prev = self._falcon
            if prev is not None and prev.stream == rec.stream and rec.seq > prev.seq and rec.t_mono_ns > prev.t_mono_ns:
                # the genuine stream's own record interval (stamps over sequence numbers: the records the
                # tick skipped count too); only accepted records count, so a flood cannot move it
                interval = (rec.t_mono_ns - prev.t_mono_ns) / (rec.seq - prev.seq)
                self._falcon_interval_ns += 0.1 * (interval - self._falcon_interval_ns)
            self._falcon = rec
        rec, rebound = self.robot_in.take(robot_payloads, now_ns, self.config.max_verify_per_tick)
        if rebound:
            self._session_events.append(("robot state", "robot state: a new session (a restarted driver) is followed"))
        if rec is not None:
            self._robot = rec

    def _on_operator(self, payload: bytes) -> None:
        rec = self.operator_decoder.decode(payload)
        text = self.operator_decoder.last_error if rec is None else None
        if rec is not None:
            verdict = self.operator_guard.check(rec, self.clock_ns())
            if not verdict.ok:
                text = verdict.text
            elif rec.message.op == OperatorOp.RESET_ERROR:
                with self._lock:
                    self._reset_requested = True
                return
            elif rec.message.op == OperatorOp.SET_SCALE:
                with self._lock:  # the newest wins; applied (or refused) by the next tick
                    self._scale_request = (float(rec.message.value), rec.message.operator)
                return
            else:
                return  # other operator commands are the driver's
        self._last_operator_refusal = text or "refused"
        self._operator_throttle.hit()

    def _on_falcon_sample(self, _payload: bytes) -> None:
        """A Falcon sample arrived (bus thread): wake the loop. Nothing is decoded here: the tick takes
        the newest acceptable record from the mailbox with the stream rules."""
        self.wakes += 1
        if self._wake.is_set():
            self.wakes_superseded += 1
        else:
            self._wake.set()

    @property
    def rejected_records(self) -> int:
        """Records refused by the decoders and guards (both input streams)."""
        return self.falcon_in.rejected_total + self.robot_in.rejected_total

    # ------------------------------------------------------------------ outputs

    def event(self, severity: Severity, kind: str, text: str, code: int = 0) -> None:
        msg = Event(int(severity), int(code), clip_utf8(kind, 32), clip_utf8(text, TEXT_BYTES))
        self.bus.publish(self.keys.twin_event, self.telemetry_encoder.encode(msg))

    def _publish_force(self, f) -> None:
        msg = _NO_FORCE if type(f) is tuple and f == (0.0, 0.0, 0.0) else FalconForce(tuple(float(v) for v in f))
        self._outbox.publish(self.keys.falcon_force, self.telemetry_encoder.encode(msg))

    def _publish_verdict(self, seq: int, v, now_s: float) -> None:
        if v.ok and now_s - self._last_verdict_pub < 1.0 / self.config.verdict_rate_hz:
            return
        self._last_verdict_pub = now_s
        angle = -1.0 if v.surface_angle_deg is None else float(v.surface_angle_deg)
        clearance = float(v.min_clearance_m) if math.isfinite(v.min_clearance_m) else -1.0
        msg = GateVerdict(
            seq & 0xFFFFFFFF,
            int(bool(v.ok)),
            clearance,
            angle,
            float(v.check_time_s),
            clip_utf8(",".join(v.codes), TEXT_BYTES),
        )
        self._outbox.publish(self.keys.gate_verdict, self.telemetry_encoder.encode(msg))

    def _approve(self, q: np.ndarray, request_seq: int) -> tuple[float, ...]:
        qt = tuple(float(v) for v in q)
        msg = ApprovedCommand(qt, request_seq, self.config.valid_for_s, ApprovalAction.MOVE)
        data = self.approval_encoder.encode(msg)
        t = time.perf_counter()
        self.bus.publish(self.keys.approved_command, data)
        self.publish_s.append(time.perf_counter() - t)  # the transport's share of the tick (stats)
        self.q_base = np.array(qt)
        self.approval_history.add(self.approval_encoder.last_seq, self.q_base, self._last_tick_ns or 0)
        self.approvals += 1
        return qt

    def send_stop(self, why: str, q=None) -> None:
        """The active stop: an approval with ``action = STOP`` (the driver halts at once); ``why`` goes
        on a (rate-limited) STOP_SENT event when the cause changes."""
        qt = tuple(float(v) for v in (q if q is not None else (self.q_base if self.q_base is not None else (0.0,) * 6)))
        msg = ApprovedCommand(qt, self.request_encoder.last_seq, self.config.valid_for_s, ApprovalAction.STOP)
        self.bus.publish(self.keys.approved_command, self.approval_encoder.encode(msg))
        self.stops_sent += 1
        if why != self._last_stop_why:
            self._last_stop_why = why
            self.event(Severity.WARNING, "STOP_SENT", f"the twin stopped the arm: {why}")

    # ------------------------------------------------------------------ the tick

    def _block_cause(self, now_ns: int, falcon, robot) -> tuple[str, str] | None:
        if robot is None:
            return "NO_ROBOT_STATE", "no robot state received yet"
        age = (now_ns - robot.t_mono_ns) * 1e-9
        if age > self.config.robot_stale_s:
            return (
                "ROBOT_STALE",
                f"robot state is {age * 1e3:.0f} ms old (limit {self.config.robot_stale_s * 1e3:.0f} ms)",
            )
        if falcon is None:
            return "NO_FALCON_STATE", "no Falcon state received yet"
        age = (now_ns - falcon.t_mono_ns) * 1e-9
        if age > self.config.falcon_stale_s:
            return (
                "FALCON_STALE",
                f"Falcon state is {age * 1e3:.0f} ms old (limit {self.config.falcon_stale_s * 1e3:.0f} ms)",
            )
        if falcon.message.homing != FalconHoming.ALL:
            return "FALCON_NOT_HOMED", f"Falcon not homed (homing bits {falcon.message.homing:#x}, need 0x7)"
        # last, so that these two mean "all else is ready: waiting for the robot or the operator"
        flags = int(robot.message.flags)  # plain ints: IntFlag arithmetic costs microseconds a tick
        if (flags & _REQUIRED_FLAGS) != _REQUIRED_FLAGS or flags & _BLOCKING_FLAGS:
            return "ROBOT_NOT_READY", f"robot not connected, activated, homed and running (flags {RobotFlags(flags)!r})"
        if not flags & _ARMED_FLAG:
            return "ROBOT_DISARMED", "the robot driver is halted: the operator must resume (pcnl-twin operator resume)"
        return None

    def _mirror(self, robot) -> str | None:
        """Mirror a new robot sample into the world; returns a block text if it cannot be."""
        key = (robot.sender_id, robot.session_id, robot.seq)
        if key == self._mirrored_key:
            return None
        if self.world is not None:
            from twin.world import JointCommandError

            try:
                self.world.set_joint_state(robot.message.q)
            except JointCommandError as exc:
                return f"measured joints cannot be mirrored: {exc}"
        self._mirrored_key = key
        return None

    def _guide_at_falcon(self, guiding: bool, falcon, now_ns: int) -> tuple[float, float, float]:
        """Tell the Falcon driver what to render this tick (twin.haptic_link); the force record sent
        with it carries the constraint force only (the reach's wall, twin.teleop.reach_wall_force)."""
        assert self.haptic_link is not None
        follow = self.teleop.follow
        state = follow.state
        # the follow mode replaces (never mutates) its anchor arrays: the same objects, the same anchors
        key = (
            follow.anchor_grip_m,
            follow.anchor_tip_m,
            follow.scale,
            follow.clutch_point_m,
            follow.config.hold_stiffness_n_m,
            follow.config.hold_max_n,
        )
        cached = self._guidance_inputs
        if cached is not None and all(a is b for a, b in zip(cached[0], key, strict=True)):
            anchors, hold = cached[1], cached[2]
        else:
            anchors = (
                FollowAnchors(tuple(follow.anchor_grip_m), tuple(follow.anchor_tip_m), follow.scale)
                if follow.anchor_grip_m is not None and follow.anchor_tip_m is not None
                else ABSOLUTE
            )
            hold = (
                HoldSpring(tuple(follow.clutch_point_m), follow.config.hold_stiffness_n_m, follow.config.hold_max_n)
                if follow.clutch_point_m is not None
                else None
            )
            self._guidance_inputs = (key, anchors, hold)
        # the trainee drives the tool while aligning (catching up) and following: guidance on in both
        driving = guiding and falcon is not None and state in (FollowState.ALIGNING, FollowState.FOLLOWING)
        msg = self.haptic_link.tick(
            following=driving,
            clutched=guiding and state is FollowState.CLUTCHED,
            has_target=self.field is not None,
            anchors=anchors,
            hold=hold,
            now_ns=now_ns,
        )
        if falcon is None or msg.mode == int(GuidanceMode.OFF):
            return (0.0, 0.0, 0.0)
        grip = falcon.message.position_workspace_m
        if msg.mode == int(GuidanceMode.HOLD):
            f = self.teleop.follow.hold_force(grip)
            return (0.0, 0.0, 0.0) if f is None else (float(f[0]), float(f[1]), float(f[2]))
        assert self.field is not None
        x = anchors.target(grip)
        v = [anchors.scale * c for c in falcon.message.velocity_workspace_m_s]
        try:
            f = self.field.force_xyz(x[0], x[1], x[2], v[0], v[1], v[2])
        except Exception as exc:  # broad on purpose: what is shown must not stop the loop
            n = self._field_throttle.report(time.monotonic())
            if n is not None:
                log.warning("haptic field failed (%d times since the last report): %s", n, exc)
            return (0.0, 0.0, 0.0)
        return (float(f[0]), float(f[1]), float(f[2]))

    def _force(self, robot) -> tuple[float, float, float]:
        if self.field is None or robot is None:
            return (0.0, 0.0, 0.0)
        q = robot.message.q
        tip = self.robot.tip_xyz(q)  # = the mirrored world's tip (see _report)
        v = self.robot.task_jacobian(q, 0.0)[:3] @ np.asarray(robot.message.qd, dtype=float)
        try:
            f = self.field.force_xyz(float(tip[0]), float(tip[1]), float(tip[2]), float(v[0]), float(v[1]), float(v[2]))
        except Exception as exc:
            n = self._field_throttle.report(time.monotonic())
            if n is not None:
                log.warning("haptic field failed (%d times since the last report): %s", n, exc)
            return (0.0, 0.0, 0.0)
        return (float(f[0]), float(f[1]), float(f[2]))

    def _publish_status(self, now_s: float) -> None:
        if now_s - self._last_status_pub < 1.0 / self.config.status_rate_hz:
            return
        self._last_status_pub = now_s
        msg = TwinStatus(
            self.stage.value,
            clip_utf8(self._blocked_code or "", 32),
            clip_utf8(self._blocked_text, TEXT_BYTES),
            self.teleop.phase.name.lower(),
            self.approvals,
            self.rejections,
            self.stops_sent,
            self.rejected_records,
            self.teleop.follow.state.value,
            self.teleop.follow.scale,
        )
        self._outbox.publish(self.keys.twin_status, self.telemetry_encoder.encode(msg))

    def _set_blocked(self, cause: tuple[str, str] | None) -> None:
        code = cause[0] if cause else None
        self._blocked_text = cause[1] if cause else ""
        if code == self._blocked_code:
            return
        self._blocked_code = code
        if cause is None:
            self._last_stop_why = None
            self.event(Severity.INFO, "UNBLOCKED", "all inputs fresh and the arm mirrored: approvals resume")
        else:
            self.event(Severity.WARNING, f"BLOCKED:{code}", f"no approvals: {cause[1]}")

    def _set_stage(self, stage: Stage, text: str) -> None:
        if stage is not self.stage:
            self.stage = stage
            self.event(Severity.INFO, f"STAGE_{stage.name}", text)

    def _apply_scale(self, value: float, operator: str) -> None:
        """The operator's SET_SCALE (tick thread): applied only while CLUTCHED or DISABLED; answered
        by a SCALE_SET or SCALE_REFUSED event (the console waits for it)."""
        follow = self.teleop.follow
        try:
            s = follow.set_scale(value)
        except FollowError as exc:
            self.event(Severity.WARNING, "SCALE_REFUSED", f"scale {value:g} refused (operator {operator!r}): {exc}")
            return
        self.event(
            Severity.INFO,
            "SCALE_SET",
            f"motion scale set to {s:g} by operator {operator!r} (follow mode {follow.state.name})",
            int(round(s * 1000)),
        )

    def _follow_note(self, update: FollowUpdate | None) -> None:
        """Remember a follow-mode transition for :meth:`_follow_events` (rate-limited)."""
        if update is not None and update.transition is not None:
            self._follow_last = update
            self._follow_changes += 1

    def _follow_events(self, now_s: float) -> None:
        """One FOLLOW_<STATE> event per change, at most one per event_interval_s (FAULT at once); changes
        held back are reported with the state they led to and their count."""
        u, n = self._follow_last, self._follow_changes
        if u is None:
            return
        # FAULT goes out at once: only the operator's reset leaves it, so it cannot repeat faster than resets
        if u.state.name != "FAULT" and now_s - self._last_follow_event < self.config.event_interval_s:
            return
        self._follow_last, self._follow_changes = None, 0
        self._last_follow_event = now_s
        follow = self.teleop.follow
        st = follow.state
        prev = "?" if u.previous is None else u.previous.name
        why = "" if u.transition is None else u.transition.value
        text = f"follow mode {prev} -> {st.name} ({why}; CRTK {st.crtk}), scale {follow.scale:g}"
        if n > 1:
            text += f" ({n} changes since the last report)"
        if st.name == "FAULT" and follow.fault_reason:
            text += f": {follow.fault_reason}"
        self.event(Severity.WARNING if st.name == "FAULT" else Severity.INFO, f"FOLLOW_{st.name}", text, n)

    def _input_events(self, now_s: float) -> None:
        """Rate-limited reports of what the inputs refused (never one event per bad record)."""
        total = self.rejected_records
        if total != self._bad_seen and now_s - self._last_bad_event >= self.config.event_interval_s:
            self._bad_seen = total
            self._last_bad_event = now_s
            last = (
                self.falcon_in.decoder.last_error or self.robot_in.decoder.last_error or "refused by the stream rules"
            )
            self.event(Severity.WARNING, "BAD_RECORD", f"{total} bad input records ignored; last: {last}", total)
        n = self._operator_throttle.pending(now_s)
        if n is not None:
            self.event(
                Severity.WARNING,
                "REJECTED_OPERATOR",
                f"{n} operator commands refused; last: {self._last_operator_refusal}",
                n,
            )
        while self._session_events:
            what, text = self._session_events.pop(0)
            self.event(Severity.WARNING, "SESSION_CHANGED", text)

    def _measured_safe(self, measured: np.ndarray) -> tuple[str, str] | None:
        """None if the gate passes the measured pose; else the MEASURED_UNSAFE cause."""
        rcm = self.teleop.entry if self.teleop.phase is Phase.RCM else None
        v = self.gate.check_pose(measured, rcm_point=rcm)
        if v.ok:
            return None
        return "MEASURED_UNSAFE", "the measured arm is at a pose the gate rejects (" + ",".join(
            v.codes
        ) + "); the operator must reset"

    def add_tick_observer(self, fn: TickObserver, on_thread: bool | None = None) -> None:
        """Call ``fn(report)`` (a :class:`twin.observe.TickReport`) after every tick, in tick order: on
        the thread that ticks, or with ``on_thread`` (default: the loop's ``observer_thread``) on the
        observers' own thread (the tick hands it references to the tick's immutable state, or the
        report when one was built for the observers on the loop's thread). Either way it must
        return at once. An observer whose records must stay in order with what the loop publishes
        (the session recorder: the replay relies on it) belongs on the loop's thread, or is a
        deferred one (:meth:`add_deferred_tick_observer`). One that
        raises is counted (``observer_errors``) and reported in a rate-limited ``OBSERVER_FAILED``
        event; it never stops the loop."""
        if self._observer_thread_default if on_thread is None else on_thread:
            if self._observer_thread is None:
                self._observer_thread = _ObserverThread(self._deliver_on_thread)
            self._thread_observers.append(fn)
        else:
            self._observers.append(fn)

    def add_deferred_tick_observer(self, fn: DeferredTickObserver) -> None:
        """Call ``fn(build, tick)`` after every tick, on the loop's thread and in tick order, where
        ``tick`` is a tuple of references to the tick's immutable state and ``build(*tick)`` makes its
        :class:`twin.observe.TickReport`. ``fn`` must only keep them (it must return at once): the
        report is built later, on the observer's own thread. For an observer that must stay in order
        with what the loop publishes but whose report can wait (the session recorder's
        :meth:`~twin.recording.writer.SessionRecorder.record_tick_later`: its writer thread builds
        it between the records queued around it). One that raises is counted like any observer."""
        self._deferred_observers.append(fn)

    def drain_observers(self, timeout_s: float = 5.0) -> bool:
        """Wait until the observers have seen every tick so far (at once without ``observer_thread``);
        False if they had not within ``timeout_s``."""
        return True if self._observer_thread is None else self._observer_thread.drain(timeout_s)

    def close_observers(self, timeout_s: float = 5.0) -> None:
        """Deliver what is waiting, then stop the observers' thread (if any). :meth:`stop` calls it."""
        if self._observer_thread is not None:
            self._observer_thread.close(timeout_s)

    def tick(self, now_ns: int | None = None, judge_ns: int | None = None) -> TickResult:
        """One loop tick (called by the loop thread, or directly by tests), then the tick observers.
        ``judge_ns``: when the tick's drained inputs are judged, if not by the clock read after the
        drain (a replay gives the recorded drain time; see :meth:`_take_inputs`)."""
        live_clock = now_ns is None
        now_ns = self.clock_ns() if now_ns is None else int(now_ns)
        try:
            result = self._tick(now_ns, live_clock, judge_ns)
        finally:
            self._outbox.flush()  # a tick that raised: what it made still goes out (nothing if _done ran)
        self._follow_events(now_ns * 1e-9)
        if self._observers or self._thread_observers or self._deferred_observers:
            # references to what the report shows, every one immutable or replaced (never changed) by the loop
            tp = self.teleop
            tick: tuple = (now_ns, result, self._robot, self._falcon, self._tick_verdict, self.stage, tp.phase)
            tick += (tp.entry, tp.follow.state, self._blocked_text)
            for fn in self._deferred_observers:
                try:
                    fn(self._report, tick)
                except Exception as exc:
                    self._observer_failed(now_ns, exc)
            report = self._deliver(tick, self._observers) if self._observers else None
            if self._observer_thread is not None:
                self._observer_thread.put((now_ns, tick, report))
        if self._observer_thread is not None:
            self._observer_thread_events(now_ns * 1e-9)
        return result

    def _deliver(self, tick: tuple, observers: list, report: TickReport | None = None) -> TickReport | None:
        """Build the tick's report (unless given) and call ``observers`` with it; returns the report."""
        if report is None:
            try:
                report = self._report(*tick)
            except Exception as exc:  # broad on purpose: a report that cannot be built must not stop the loop
                self._observer_failed(tick[0], exc)
                return None
        for fn in observers:
            try:
                fn(report)
            except Exception as exc:
                self._observer_failed(tick[0], exc)
        return report

    def _deliver_on_thread(self, item: tuple) -> None:
        now_ns, tick, report = item
        if report is None and self._observers:
            return  # the report could not be built on the loop's thread (counted there)
        self._deliver(tick, self._thread_observers, report)

    def _observer_failed(self, now_ns: int, exc: Exception) -> None:
        self.observer_errors += 1
        n = self._observer_throttle.report(now_ns * 1e-9)
        if n is not None:
            text = f"a tick observer failed {n} times since the last report: {type(exc).__name__}: {exc}"
            self.event(Severity.WARNING, "OBSERVER_FAILED", text, n)

    def _observer_thread_events(self, now_s: float) -> None:
        ot = self._observer_thread
        assert ot is not None
        if ot.dropped != self._observer_drops_seen and now_s - self._last_observer_drop_event >= 1.0:
            n, self._observer_drops_seen = ot.dropped - self._observer_drops_seen, ot.dropped
            self._last_observer_drop_event = now_s
            self.event(
                Severity.ERROR,
                "OBSERVER_BEHIND",
                f"the tick observers (viewer, recording) fell {n} ticks behind and those ticks were dropped "
                f"({ot.dropped} in all)",
                n,
            )

    def _report(self, now_ns, result, robot, falcon, v, stage, phase, entry, follow_state, blocked_text) -> TickReport:
        q = tip = None
        if robot is not None:
            q = robot.message.q
            # the chain's own FK of the measured joints (memoised): the mirrored pybullet arm's tip to 1e-9 m
            # (unit_tests/test_world.py), without writing the mirror into pybullet every tick
            tip = self.robot.tip_xyz(q)
        engaged = phase is Phase.RCM
        teleop = stage is Stage.TELEOP
        return TickReport(  # the wire's tuples are floats already; numpy vectors go through tolist (cheap)
            t_s=now_ns * 1e-9,
            now_ns=now_ns,
            mode="shadow",
            stage=("ENGAGED" if engaged else "VERTICAL") if teleop else stage.name,
            q_rad=q,
            tip_m=tip,
            tip_target_m=falcon.message.position_workspace_m
            if teleop and result.blocked is None and falcon is not None
            else None,
            rcm_m=tuple(np.asarray(entry, dtype=float).tolist()) if engaged and entry is not None else None,
            force_n=result.force_n,
            blocked_code=result.blocked,
            blocked_text=blocked_text if result.blocked else None,
            approved=result.approved is not None,
            gate=None if v is None else gate_report(v),
            follow=follow_state.name,
        )

    def _tick(self, now_ns: int, live_clock: bool = False, judge_ns: int | None = None) -> TickResult:
        t0 = time.perf_counter()
        self._tick_verdict = None
        now_s = now_ns * 1e-9
        # this step's time budget: the time since the previous tick, at most one period
        # (the tip speed cap, the homing speed and the gate's speed check hold at any tick rate)
        last, self._last_tick_ns = self._last_tick_ns, now_ns
        period = self.config.period_s
        dt = period if last is None else min(period, max(self.config.min_tick_interval_s, (now_ns - last) * 1e-9))
        self.ticks += 1
        self._take_inputs(now_ns, live_clock, judge_ns)
        falcon, robot, pressed = self._falcon, self._robot, self._pressed
        self._pressed = 0
        with self._lock:
            reset, self._reset_requested = self._reset_requested, False
            scale_request, self._scale_request = self._scale_request, None
        self._input_events(now_s)
        if scale_request is not None:
            self._apply_scale(*scale_request)
        if reset and self._latched is not None:
            self.event(Severity.INFO, "OPERATOR_RESET", f"operator reset: {self._latched[0]} cleared (re-checked now)")
            self._latched = None
            self.q_base = None  # re-base onto the measured pose, if the gate passes it
            self._follow_note(self.teleop.follow.reset())
        cause = self._block_cause(now_ns, falcon, robot)
        fresh_robot = cause is None or cause[0] not in ("NO_ROBOT_STATE", "ROBOT_STALE")
        if fresh_robot:
            text = self._mirror(robot)
            if text is not None and cause is None:
                cause = ("MIRROR_FAILED", text)
        measured = np.asarray(robot.message.q, dtype=np.float64) if fresh_robot and robot is not None else None
        if (
            self._latched is None
            and robot is not None
            and measured is not None
            and self.q_base is not None
            and (cause is None)
        ):
            # against the approval the driver says it applied (not one still on its way: twin.approvals);
            # the newest when that one is not held
            oldest_ns = now_ns - int((self.config.valid_for_s + self.config.robot_stale_s) * 1e9)
            acked = self.approval_history.get(robot.message.approved_seq, oldest_ns)
            err = float(np.max(np.abs(measured - (self.q_base if acked is None else acked))))
            if err > self.config.divergence_rad:
                self._latched = ("DIVERGED", divergence_text(err, self.config.divergence_rad))
        if self._latched is None and measured is not None and (cause is not None or self.q_base is None):
            # about to re-base onto the measured pose: only onto one the gate passes
            self._latched = self._measured_safe(measured)
        if self._latched is not None:
            cause = self._latched
        # guidance only while the trainee teleoperates: no push on the hand while the arm waits or homes;
        # while clutched, the clutch's gentle hold instead of the field
        guiding = fresh_robot and cause is None and self.stage is Stage.TELEOP
        wall, self._wall_force = (self._wall_force if guiding else _ZERO3), _ZERO3  # the tick before's, for below
        force: tuple[float, float, float] | None
        if self.haptic_link is not None:
            # the Falcon driver renders the field: its guidance is made in _done, after the command has
            # gone out (it shows this tick's follow state); ``force`` None until then
            self._guidance_args = (guiding, falcon, now_ns)
            force = None
        else:
            hold = self.teleop.follow.hold_force(falcon.message.position_workspace_m) if guiding and falcon else None
            force = (
                (float(hold[0]), float(hold[1]), float(hold[2]))
                if hold is not None
                else self._force(robot if guiding else None)
            )
            if wall is not _ZERO3 and hold is None:  # the reach's wall, one tick late as the clutch's hold
                force = (force[0] + wall[0], force[1] + wall[1], force[2] + wall[2])
            self._publish_force(force)
        self._set_blocked(cause)
        if cause is not None:  # no teleoperation motion while blocked; FAULT while a latch holds
            if self._latched is not None:
                self._follow_note(self.teleop.follow.fault(cause[1]))
            else:
                self._follow_note(self.teleop.follow.disable())
        self._publish_status(now_s)
        if cause is not None:
            if cause[0] not in NO_STOP_CAUSES:
                self.send_stop(cause[0], measured)
            if measured is not None and self._latched is None:
                self.q_base = measured.copy()
                self.approval_history.clear()  # re-based: the arm is measured against what follows
            return self._done(t0, cause[0], None, None, (), force)
        # not blocked: both streams are fresh (see _block_cause)
        assert measured is not None and falcon is not None
        if self.q_base is None:
            self.q_base = measured.copy()
            self.approval_history.clear()
        if self.stage is Stage.WAITING:
            if self.config.go_home and float(np.max(np.abs(measured - self.home_q))) > self.config.home_tolerance_rad:
                self._set_stage(Stage.HOMING, "moving the arm to the scene's home pose under gate approval")
            else:
                self._set_stage(Stage.TELEOP, "teleoperation: the tip follows the Falcon grip")
        if self.stage is Stage.HOMING:
            if float(np.max(np.abs(measured - self.home_q))) <= self.config.home_tolerance_rad and np.allclose(
                self.q_base, self.home_q, atol=1e-9, rtol=0
            ):
                self._set_stage(Stage.TELEOP, "home pose reached: teleoperation, the tip follows the Falcon grip")
            else:
                delta = self.home_q - self.q_base
                home_step = self._home_step * (dt / period)
                scale = min(1.0, float(np.min(home_step / np.maximum(np.abs(delta), 1e-12))))
                return self._step(t0, self.q_base + scale * delta, None, force, now_s, dt)
        self._follow_note(self.teleop.follow.enable())  # DISABLED -> ALIGNING (a latch, FAULT, blocks above)
        step = self.teleop.operate(
            falcon.message.position_workspace_m,
            self.q_base,
            now_s,
            entry_pressed=bool(pressed),
            clutch_held=bool(falcon.message.buttons & self.config.clutch_mask),
            dt_s=dt,
        )
        self._follow_note(step.follow)
        if guiding:
            self._wall_force = step.wall_force_n
        if step.event:
            kind = step.event.split(":", 1)[0]
            if kind == "IK_FAILED":
                # the arm holds where the tool cannot reach: say so (a trainee or trainer sees why nothing
                # moves), once an interval, with what the solver got to
                n = self._ik_throttle.report(now_s)
                if n is not None:
                    self.event(
                        Severity.WARNING,
                        "IK_FAILED",
                        f"IK cannot reach the tip (tip error {step.tip_error_m * 1e3:.2f} mm, constraint "
                        f"{step.rcm_error_m * 1e3:.2f} mm): arm held; {n} tick(s) since the last report",
                        n,
                    )
            elif kind in self._limit_throttles:
                # at the edge of the reach (the tool slides along it, or holds) or of the joints' speed: a
                # trainee pushing past it would otherwise raise one event a tick
                n = self._limit_throttles[kind].report(now_s)
                if n is not None:
                    text = step.event.split(":", 1)[-1]
                    self.event(Severity.WARNING, kind, f"{text}; {n} tick(s) since the last report", n)
            else:
                self.event(Severity.INFO if kind in ("ENGAGED", "RELEASED") else Severity.WARNING, kind, step.event)
        rcm = step.rcm_point if step.phase is Phase.RCM else None
        if step.q_request is None:
            return self._carry_out(t0, decide_step(self.gate, self.q_base, None, rcm_point=rcm), force, now_s)
        return self._step(t0, step.q_request, rcm, force, now_s, dt)

    def _step(self, t0: float, q_request, rcm, force, now_s: float, dt: float) -> TickResult:
        q_request = np.asarray(q_request, dtype=float)
        engaged = rcm is not None
        req = JointRequest(
            tuple(float(v) for v in q_request),
            int(engaged),
            tuple(float(v) for v in (rcm if engaged else (0.0, 0.0, 0.0))),
        )
        self._outbox.publish(self.keys.joint_request, self.request_encoder.encode(req))
        seq = self.request_encoder.last_seq
        decision = decide_step(self.gate, self.q_base, q_request, rcm_point=rcm, period_s=dt)
        return self._carry_out(t0, decision, force, now_s, seq)

    def _carry_out(self, t0: float, decision: StepDecision, force, now_s: float, seq: int | None = None) -> TickResult:
        """Publish what :func:`twin.step_policy.decide_step` decided: the verdict, the approval
        (the request, its safe part or the held pose) or, when even the held pose fails, a stop."""
        v = decision.verdict
        self._tick_verdict = v
        # a verdict exists only for a request, and a request always has its seq
        request_seq = self.request_encoder.last_seq if seq is None else seq
        if v is not None:
            self._publish_verdict(request_seq, v, now_s)
        q_command = decision.q_command  # None only for HOLD_UNSAFE
        if decision.outcome is StepOutcome.APPROVED:
            assert q_command is not None
            return self._done(t0, None, self._approve(q_command, request_seq), True, (), force)
        codes = () if v is None else tuple(v.codes)
        if v is not None:
            self.rejections += 1
            self._rejects_since_event += 1
            if now_s - self._last_reject_event >= self.config.event_interval_s:
                self._last_reject_event = now_s
                text = f"step rejected ({self._rejects_since_event} since the last report): " + "; ".join(
                    r.text for r in v.reasons
                )
                self.event(Severity.WARNING, "GATE_REJECTED", text, self._rejects_since_event)
                self._rejects_since_event = 0
        if decision.outcome is StepOutcome.LIMITED:
            assert q_command is not None
            return self._done(t0, None, self._approve(q_command, request_seq), False, codes, force)
        verdict_ok = None if v is None else False
        self.holds += 1
        if decision.outcome is StepOutcome.HELD:
            assert q_command is not None
            return self._done(t0, None, self._approve(q_command, request_seq), verdict_ok, codes, force)
        hold_codes = () if decision.hold_verdict is None else tuple(decision.hold_verdict.codes)
        self.send_stop("HOLD_UNSAFE")
        if now_s - self._last_reject_event >= self.config.event_interval_s:
            self._last_reject_event = now_s
            self.event(
                Severity.ERROR,
                "HOLD_UNSAFE",
                "the held pose fails the gate: the arm is stopped; the operator must resume",
            )
        return self._done(t0, None, None, verdict_ok, codes + hold_codes, force)

    def _done(self, t0, blocked, approved, verdict_ok, codes, force) -> TickResult:
        if force is None:
            # haptics at the Falcon: the guidance; the force record carries the constraint force only (the
            # reach's wall); ``force`` is what the driver renders, for the tick's observers (viewer, recording)
            force = self._guide_at_falcon(*self._guidance_args)
            wall = self._wall_force  # this tick's (the force record carries the constraint force only)
            self._publish_force(wall)
            if wall is not _ZERO3:
                force = (force[0] + wall[0], force[1] + wall[1], force[2] + wall[2])
        self._outbox.flush()  # the tick's telemetry, after its approval or stop
        dt = time.perf_counter() - t0
        self.compute_s.append(dt)
        return TickResult(self.stage, blocked, approved, verdict_ok, tuple(codes), force, dt)

    # ------------------------------------------------------------------ the thread

    def start(self) -> TwinLoop:
        if self._thread is not None:
            raise RuntimeError("the twin loop is already running")
        self._stop.clear()
        self._wake.clear()
        self._last_run_ns = None
        self._thread = threading.Thread(target=self._run, name="twin-live-loop", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop thread, then stop the arm (a STOP approval): a twin that goes away stops it at once."""
        self._stop.set()
        self._wake.set()  # an event-driven loop waits on this
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None
        try:
            self.send_stop("SHUTDOWN")
        except Exception as exc:
            log.warning("final stop not sent: %s", exc)
        if not self.drain_observers():
            log.warning("the tick observers had not seen every tick when the loop stopped")

    def _run(self) -> None:
        period_ns = int(round(1e9 / self.config.rate_hz))
        next_ns = time.monotonic_ns()
        while not self._stop.is_set():
            if self.config.event_driven:
                if not self._wait_for_tick(period_ns):
                    break
            else:
                next_ns += period_ns
                delay_ns = next_ns - time.monotonic_ns()
                if delay_ns > 0:
                    if self._stop.wait(delay_ns * 1e-9):
                        break
                elif delay_ns < -period_ns:
                    self.overruns += 1
                    next_ns = time.monotonic_ns()  # fell behind by more than a tick: do not burst
                self.clock_ticks += 1
            self._run_tick()

    def _wait_for_tick(self, period_ns: int) -> bool:
        """Event-driven: wait until a Falcon sample arrives (at least ``min_tick_interval_s`` after the
        previous tick) or a period has passed since the previous tick; False when stopping. Every wait
        has its deadline: at most one period."""
        last = self._last_run_ns
        now = time.monotonic_ns()
        if last is not None and now - last > 2 * period_ns:
            self.overruns += 1  # the previous tick (or this thread) ran late by more than a period
        deadline = now if last is None else last + period_ns
        burst, self._wakes_at_tick = self.wakes - self._wakes_at_tick, self.wakes
        if self._wake_sub is None and self._falcon_drained_tick > self._detached_tick + 1:
            # no wakes while the subscription is off: the mailbox counts the samples (from the second tick
            # after the detach on: the first one drains what the wakes counted already)
            burst = self._falcon_drained
        if burst > WAKE_BURST_LIMIT:  # a flood: tick on the clock only for a while
            if now >= self._backoff_until_ns:
                self.wake_backoffs += 1
            self._backoff_until_ns = now + int(WAKE_BACKOFF_S * 1e9)
            self._detach_wake()
        elif now >= self._backoff_until_ns:
            self._attach_wake()
        if now < self._backoff_until_ns:
            # a flood: no wakes, but the loop keeps the rate the genuine stream's samples would have woken it
            # at (its own record interval, at least min_tick_interval_s apart, at most a period)
            woke = False
            if last is not None:
                step_ns = max(self.config.min_tick_interval_s * 1e9, min(float(period_ns), self._falcon_interval_ns))
                deadline = min(deadline, last + int(step_ns))
            if self._stop.wait(max(0, deadline - now) * 1e-9):
                return False
        else:
            woke = self._wake.wait(max(0, deadline - now) * 1e-9)
        if self._stop.is_set():
            return False
        if woke:
            earliest = (last or 0) + int(self.config.min_tick_interval_s * 1e9)
            gap_ns = earliest - time.monotonic_ns()
            if gap_ns > 0 and self._stop.wait(gap_ns * 1e-9):  # too soon after the previous tick: the sample waits
                return False
            self.event_ticks += 1
        else:
            self.clock_ticks += 1
        self._wake.clear()  # before the tick: a sample that arrives during it wakes the next one at once
        return True

    def _detach_wake(self) -> None:
        """A flood: undeclare the wake subscription, so that no Python runs per record on the bus's
        thread (each call took the GIL from the loop); the mailbox keeps the newest records."""
        if self._wake_sub is not None:
            sub, self._wake_sub = self._wake_sub, None
            self.wake_detaches += 1
            self._detached_tick = self.ticks
            try:
                sub.unsubscribe()
            except Exception as exc:  # broad on purpose: the bus is closing; the loop goes on on its clock
                self._wake_problem("undeclared", exc)

    def _attach_wake(self) -> None:
        """The flood is over: a sample wakes the loop again."""
        if self._wake_sub is None and not self._stop.is_set():
            try:
                self._wake_sub = self._wake_bus.subscribe(self.keys.falcon_state, self._on_falcon_sample)
            except Exception as exc:  # broad on purpose: the loop still ticks on its clock (tried again next tick)
                self._wake_problem("declared", exc)

    def _wake_problem(self, what: str, exc: Exception) -> None:
        n = self._wake_throttle.report(time.monotonic())
        if n is not None:
            log.warning("the wake subscription could not be %s (%d times): %s", what, n, exc)

    def _run_tick(self) -> None:
        self._last_run_ns = time.monotonic_ns()
        try:
            self.tick()
        except Exception as exc:
            self.tick_errors += 1
            log.exception("twin tick failed")
            try:
                self.event(Severity.ERROR, "TICK_FAILED", f"tick failed, nothing approved: {exc}")
            except Exception:
                pass

    def stats(self) -> dict:
        """Counters and per-tick compute statistics (microseconds)."""
        a = np.asarray(self.compute_s, dtype=float) * 1e6
        out: dict[str, Any] = {
            "ticks": self.ticks,
            "approvals": self.approvals,
            "rejections": self.rejections,
            "holds": self.holds,
            "ik_failures": self._ik_throttle.total,
            "reach_limited": self._limit_throttles["REACH_LIMIT"].total,
            "speed_limited": self._limit_throttles["SPEED_LIMIT"].total,
            "overruns": self.overruns,
            "tick_errors": self.tick_errors,
            "rejected_records": self.rejected_records,
            "stops_sent": self.stops_sent,
            "observer_errors": self.observer_errors,
            "observer_dropped": 0 if self._observer_thread is None else self._observer_thread.dropped,
            "falcon_superseded": self.falcon_in.superseded,
            "falcon_flood_dropped": self.falcon_in.flood_dropped,
            "falcon_foreign_dropped": self.falcon_in.foreign_dropped,
            "robot_superseded": self.robot_in.superseded,
            "robot_flood_dropped": self.robot_in.flood_dropped,
            "falcon_old_dropped": self.falcon_in.old_dropped,
            "robot_old_dropped": self.robot_in.old_dropped,
            "stage": self.stage.value,
            "follow": self.teleop.follow.state.value,
            "scale": self.teleop.follow.scale,
            "event_driven": self.config.event_driven,
            "event_ticks": self.event_ticks,
            "clock_ticks": self.clock_ticks,
            "wakes": self.wakes,
            "wakes_superseded": self.wakes_superseded,
            "wake_backoffs": self.wake_backoffs,
            "wake_detaches": self.wake_detaches,
        }
        if a.size:
            out["compute_median_us"] = float(np.median(a))
            out["compute_p99_us"] = float(np.percentile(a, 99))
            out["compute_max_us"] = float(a.max())
            out["compute_n"] = int(a.size)
        p = np.asarray(self.publish_s, dtype=float) * 1e6
        if p.size:  # within the compute: the approval's publish (the transport, e.g. a Zenoh put)
            out["approval_publish_median_us"] = float(np.median(p))
            out["approval_publish_p99_us"] = float(np.percentile(p, 99))
        return out
