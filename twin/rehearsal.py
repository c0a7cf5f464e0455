"""Pure-sim rehearsal: simulated trainee -> IK -> safety gate -> twin arm -> haptic field.

No hardware and no network: every piece is the one the live loop uses
(``ik.RcmSolver`` through :class:`twin.teleop.Teleop`, :class:`twin.gate.SafetyGate`,
the baked :class:`haptics.baked.BakedField`, and the pybullet :class:`twin.world.TwinWorld`
whose velocity-limited follower stands in for the arm). The loop runs on
simulated time at ``rate_hz`` (faster than real time; nothing here sleeps).

Every tick:

1. the trainee's hand moves under its intent and the haptic force of the
   previous tick (:mod:`twin.trainee`);
2. the teleoperation step (:meth:`twin.teleop.Teleop.operate`, the live loop's) maps the grip
   through the follow mode (relative to the engagement, times the scale) and solves the IK
   (phase 1 free, phase 3 through the recorded entry point);
3. the gate checks the step from the last approved command to the request and
   :func:`twin.step_policy.decide_step` (the live loop's policy) gives the arm's
   command: the approved request, else the farthest safe point of the step, else
   the last command held if the gate passes it as a pose now (if not, the arm
   keeps its last command and the tick is recorded as ``HOLD_UNSAFE``);
4. the twin's arm follows the approved command under the joint speed limits;
5. the haptic force at the twin's tip is looked up in the baked field.

The trial is scored with the six criteria of section 4.5.

**Follow mode and scale.** The follow mode is enabled at the start; the simulated trainee
holds the grip still at the tip until the follow mode hands over (ALIGNING -> FOLLOWING after
``FollowConfig.still_s``), then starts its plan (its clock counts from the hand-over). The
trainee plans and errs in the tip's space, as one who has adapted to the scale: the grip the
teleoperation sees is ``tip at the start + (hand - tip at the start) / scale``, so that with any
scale the tip goes where the trainee means it to (``follow.scale``; the ``--scale`` of
``pcnl-twin rehearse``). The simulated trainee never clutches.

After every tick the loop calls its tick observers (a viewer, for instance) with a
:class:`twin.observe.TickReport` (mode ``"rehearsal"``, simulated clock); an observer that
raises is counted in :attr:`RehearsalResult.observer_errors` and never stops the trial.

**The recording.** Given a ``recorder`` (a :class:`twin.recording.writer.SessionRecorder`),
the trial records what it produces as it goes, on the simulated clock (``clock_start_s`` plus
the trial's time; a session runs its trials one after another on one clock): the tick report
of every tick (``record_tick``), and the JSON channels of :data:`TOPICS`, each with its JSON
schema (:data:`SCHEMAS`):

- ``trial/begin`` (the channel the live session's trials use too, ``source`` ``"rehearsal"``):
  the trial's name, stone, haptics, trainee seed, rate, and ``t_s`` on the session's clock;
- ``rehearsal/sample``: one per tick, the per-trial log's columns (``t_s`` the trial's own
  time, ``tip_m``, ``grip_m``, ``force_n``, ``rcm_engaged``);
- ``rehearsal/gate``: one per tick whose requested step was not approved as asked (the
  outcome of :func:`twin.step_policy.decide_step`, the gate's codes and sentences);
- ``rehearsal/event``: the teleoperation events (``ENGAGED``, ...) and ``HOLD_UNSAFE``;
- ``trial/end``: the six criteria of :mod:`twin.assessment` and the gate's counters.

Every record's log time is the session's clock at its tick; the ``t_s`` of samples, gate
records and events is the trial's own time, as in :class:`RehearsalResult`.

The recording is the one log: the per-trial CSVs are an export of it
(:mod:`twin.recording.export`, ``pcnl-twin export FILE.mcap --csv DIR``).
"""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from ik import Meca500, point_to_segment_distance
from twin.assessment import TrialScore, score_trial
from twin.observe import Joints, TickObserver, TickReport, Vec3, gate_report
from twin.recording.writer import TOPIC_TRIAL_BEGIN, TOPIC_TRIAL_END
from twin.step_policy import StepOutcome, decide_step
from twin.teleop import Bore, FollowConfig, FollowState, Phase, Teleop, teleop_solver
from twin.trainee import SimulatedTrainee, TraineeParams

if TYPE_CHECKING:
    from haptics.baked import BakedField
    from twin.gate import SafetyGate
    from twin.scene import Scene
    from twin.world import TwinWorld

#: The simulated trainee of a trial unless told otherwise (frozen, so shared).
DEFAULT_TRAINEE = TraineeParams()
#: The follow mode's settings unless told otherwise (frozen, so shared).
DEFAULT_FOLLOW = FollowConfig()

#: The recording's JSON channels (see the module docstring).
TOPIC_SAMPLE = "rehearsal/sample"
TOPIC_GATE = "rehearsal/gate"
TOPIC_EVENT = "rehearsal/event"
TOPICS = (TOPIC_TRIAL_BEGIN, TOPIC_SAMPLE, TOPIC_GATE, TOPIC_EVENT, TOPIC_TRIAL_END)

#: A trial's name: it names the trial's exported CSV file, so no path separators.
TRIAL_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")

_NUMBER = {"type": "number"}
_VEC3 = {"type": "array", "items": _NUMBER, "minItems": 3, "maxItems": 3}
_TRIAL = {"type": "string", "pattern": "^" + TRIAL_NAME_RE.pattern + "$"}
_CODES = {"type": "array", "items": {"type": "string"}}


def _schema(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": sorted(properties),
        "additionalProperties": False,
    }


#: topic -> the JSON schema of its records.
SCHEMAS: dict[str, dict[str, Any]] = {
    TOPIC_TRIAL_BEGIN: _schema(
        "pcnl-twin rehearsal trial begin",
        {
            "trial": _TRIAL,
            "source": {"const": "rehearsal"},
            "t_s": _NUMBER,
            "stone": {"type": "string"},
            "haptics": {"type": "boolean"},
            "seed": {"type": "integer"},
            "rate_hz": _NUMBER,
            "stone_m": _VEC3,
            "aim_m": _VEC3,
        },
    ),
    TOPIC_SAMPLE: _schema(
        "pcnl-twin rehearsal sample (one per control tick)",
        {
            "trial": _TRIAL,
            "t_s": _NUMBER,
            "tip_m": _VEC3,
            "grip_m": _VEC3,
            "force_n": _VEC3,
            "rcm_engaged": {"type": "boolean"},
        },
    ),
    TOPIC_GATE: _schema(
        "pcnl-twin rehearsal step not approved as asked",
        {
            "trial": _TRIAL,
            "t_s": _NUMBER,
            "outcome": {"enum": [o.value for o in StepOutcome]},
            "codes": _CODES,
            "text": {"type": "string"},
            "hold_codes": _CODES,
        },
    ),
    TOPIC_EVENT: _schema(
        "pcnl-twin rehearsal event",
        {"trial": _TRIAL, "t_s": _NUMBER, "event": {"type": "string"}},
    ),
    TOPIC_TRIAL_END: _schema(
        "pcnl-twin rehearsal trial end (the six criteria of section 4.5)",
        {
            "trial": _TRIAL,
            "t_s": _NUMBER,
            "stone": {"type": "string"},
            "samples": {"type": "integer"},
            "score_error": {"type": "null"},
            "score": {
                "type": "object",
                "properties": {
                    **{name: _NUMBER for name in TrialScore.__dataclass_fields__ if name != "reached_goal"},
                    "reached_goal": {"type": "boolean"},
                },
                "required": sorted(TrialScore.__dataclass_fields__),
            },
            "approved": {"type": "integer"},
            "rejected": {"type": "integer"},
            "held_ticks": {"type": "integer"},
            "reject_codes": {"type": "object", "additionalProperties": {"type": "integer"}},
            "max_rcm_drift_m": _NUMBER,
            "min_surface_angle_deg": {"type": ["number", "null"]},
            "gate_median_us": {"type": ["number", "null"]},
            "observer_errors": {"type": "integer"},
        },
    ),
}


class TrialRecorder(Protocol):
    """What the rehearsal needs of a session recorder (:class:`twin.recording.writer.SessionRecorder`)."""

    def record_json(
        self, topic: str, obj: dict[str, Any], log_time_ns: int, schema: dict[str, Any] | None = None
    ) -> None: ...

    def record_tick(self, report: TickReport) -> None: ...


def trial_name(stone: str, haptics: bool, seed: int | None = None) -> str:
    """The trial's name (and its exported CSV's stem): ``<stone>-haptics|nohaptics[-trainee<seed>]``."""
    name = f"{stone}-{'haptics' if haptics else 'nohaptics'}" + ("" if seed is None else f"-trainee{seed}")
    if not TRIAL_NAME_RE.fullmatch(name):
        raise ValueError(f"trial name {name!r} must match {TRIAL_NAME_RE.pattern} (it names a file)")
    return name


@dataclass(frozen=True)
class RehearsalResult:
    stone: str
    haptics: bool
    score: TrialScore
    t_s: np.ndarray  # (M,)
    tip_m: np.ndarray  # (M, 3) twin tip
    grip_m: np.ndarray  # (M, 3) trainee's grip (tip target)
    force_n: np.ndarray  # (M, 3)
    phase_rcm: np.ndarray  # (M,) bool
    q_rad: np.ndarray  # (M, 6) the twin arm's joints
    approved: int
    rejected: int
    held_ticks: int
    reject_codes: dict[str, int] = field(default_factory=dict)
    events: tuple[str, ...] = ()
    max_rcm_drift_m: float = 0.0
    min_surface_angle_deg: float | None = None
    wall_time_s: float = 0.0
    gate_median_us: float = 0.0
    trial: str = ""
    observer_errors: int = 0  # ticks on which a tick observer raised
    observer_error: str = ""  # the first such error, for people


def _vec(v: Any) -> list[float]:
    return [float(x) for x in v]


def _v3(v: Any) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def _joints(q: Any) -> Joints:
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(q[4]), float(q[5]))


class _Observers:
    """Calls each observer with a tick report; an observer that raises is counted, never propagated."""

    def __init__(self, observers: Sequence[TickObserver]):
        self.observers = tuple(observers)
        self.errors = 0
        self.first_error = ""

    def __call__(self, report: TickReport) -> None:
        for observer in self.observers:
            try:
                observer(report)
            except Exception as exc:  # an observer must never stop the trial
                self.errors += 1
                if not self.first_error:
                    self.first_error = f"tick observer {observer!r} raised {type(exc).__name__}: {exc}"


def run_rehearsal(
    scene: Scene,
    gate: SafetyGate,
    world: TwinWorld,
    baked_field: BakedField | None,
    stone: str,
    *,
    haptics: bool = True,
    rate_hz: float = 500.0,
    trainee_params: TraineeParams = DEFAULT_TRAINEE,
    max_time_s: float = 120.0,
    aim_m: ArrayLike | None = None,
    observers: Sequence[TickObserver] = (),
    recorder: TrialRecorder | None = None,
    trial: str | None = None,
    clock_start_s: float = 0.0,
    follow: FollowConfig = DEFAULT_FOLLOW,
    keep_in_bore: bool = True,
) -> RehearsalResult:
    """One simulated trial toward ``stone``; see the module docstring.

    ``aim_m`` overrides where the simulated trainee aims (default: the stone's
    centre); tests use it to play a trainee heading into a no-go structure.
    ``keep_in_bore`` False: the rcm phase's target is not kept in the port's bore
    (``twin.teleop.Bore``), so that only the gate stands between such a trainee and
    the structure (the tests of the gate).
    ``observers`` are called after every tick; ``recorder`` records the trial (module
    docstring) under the name ``trial`` (default :func:`trial_name` of the stone and
    haptics), on the simulated clock starting at ``clock_start_s``. A recorder that raises
    stops the trial: a recording that was asked for is never silently incomplete.
    ``follow`` configures the follow mode (its scale, clutch hold; module docstring)."""
    if stone not in scene.stone_centers:
        raise ValueError(f"unknown stone {stone!r}; the scene has {sorted(scene.stone_centers)}")
    if haptics and baked_field is None:
        raise ValueError("a trial with haptics needs a baked field (baked_field is None)")
    name = trial_name(stone, haptics) if trial is None else trial
    if not TRIAL_NAME_RE.fullmatch(name):
        raise ValueError(f"trial name {name!r} must match {TRIAL_NAME_RE.pattern} (it names a file)")
    if not (math.isfinite(clock_start_s) and clock_start_s >= 0.0):
        raise ValueError(f"clock_start_s must be finite and >= 0, got {clock_start_s}")
    dt = 1.0 / float(rate_hz)
    robot = Meca500(scene.tool_length_m)
    solver = teleop_solver(robot, scene.limits, scene.home_q)
    port = np.asarray(scene.port.center_m, float)
    bore = Bore.of_port(scene.port, scene.tool_diameter_m) if keep_in_bore else None
    teleop = Teleop(solver, port, period_s=dt, follow=follow, bore=bore)
    teleop.follow.enable()
    stone_c = np.asarray(scene.stone_centers[stone], float)
    notify = _Observers(observers)

    q_cmd = np.asarray(scene.home_q, float).copy()
    world.set_joint_state(q_cmd)
    start_tip = robot.tip(q_cmd)
    aim = stone_c if aim_m is None else np.asarray(aim_m, float).reshape(3)
    op = SimulatedTrainee(start_tip, port, aim, trainee_params)

    def clock_ns(t_s: float) -> int:
        return int(round((clock_start_s + t_s) * 1e9))

    if recorder is not None:
        begin = {
            "trial": name,
            "source": "rehearsal",
            "t_s": float(clock_start_s),
            "stone": stone,
            "haptics": bool(haptics),
            "seed": int(trainee_params.seed),
            "rate_hz": float(rate_hz),
            "stone_m": _vec(stone_c),
            "aim_m": _vec(aim),
        }
        recorder.record_json(TOPIC_TRIAL_BEGIN, begin, clock_ns(0.0), SCHEMAS[TOPIC_TRIAL_BEGIN])

    ts, tips, grips, forces, phases, qs = [], [], [], [], [], []
    approved = rejected = held = 0
    codes: Counter[str] = Counter()
    events: list[str] = []
    gate_times: list[float] = []
    max_drift = 0.0
    min_angle: float | None = None
    force = (0.0, 0.0, 0.0)
    prev_tip = world.tip()
    t = 0.0
    t_handover: float | None = None  # when the follow mode first handed over: the trainee's clock starts
    hand = start_tip.copy()
    wall0 = time.perf_counter()
    while t < max_time_s and (t_handover is None or not op.done(t - t_handover)):
        t += dt
        now_ns = clock_ns(t)
        tick_events: list[str] = []
        pressed = False
        if t_handover is not None:
            hand = op.step(t - t_handover, dt, force)
            pressed = op.button_pressed(t - t_handover)
        grip = start_tip + (hand - start_tip) / teleop.follow.scale
        step = teleop.operate(grip, q_cmd, t, entry_pressed=pressed)
        if step.event:
            tick_events.append(step.event)
        fu = step.follow
        if fu is not None and fu.transition is not None:
            tick_events.append(f"FOLLOW_{fu.state.name}:{fu.transition.value}")
        if t_handover is None and teleop.follow.state is FollowState.FOLLOWING:
            t_handover = t
        rcm = step.rcm_point if step.phase is Phase.RCM else None
        decision = decide_step(gate, q_cmd, step.q_request, rcm_point=rcm, period_s=dt)
        verdict = decision.verdict
        if verdict is not None:
            gate_times.append(verdict.check_time_s)
        if decision.outcome is StepOutcome.APPROVED and verdict is not None:
            approved += 1
            if verdict.surface_angle_deg is not None:
                min_angle = (
                    verdict.surface_angle_deg if min_angle is None else min(min_angle, verdict.surface_angle_deg)
                )
        if decision.rejected and verdict is not None:
            rejected += 1
            codes.update(verdict.codes)
        if decision.held:
            held += 1
        unsafe = decision.hold_verdict if decision.outcome is StepOutcome.HOLD_UNSAFE else None
        if unsafe is not None:
            tick_events.append("HOLD_UNSAFE:" + ",".join(unsafe.codes))
        else:
            q_cmd = np.array(decision.q_command)
        world.command(q_cmd)
        world.step(dt)
        tip = world.tip()
        v = (tip - prev_tip) / dt
        prev_tip = tip
        hold = teleop.follow.hold_force(grip)
        if hold is not None:  # clutched: no guidance, only the gentle pull toward the clutch point
            force = (float(hold[0]), float(hold[1]), float(hold[2]))
        elif haptics and baked_field is not None:
            force = baked_field.force_xyz(
                float(tip[0]), float(tip[1]), float(tip[2]), float(v[0]), float(v[1]), float(v[2])
            )
        else:  # no field: nothing (not the clutch's hold of a tick before)
            force = (0.0, 0.0, 0.0)
        wall = step.wall_force_n
        if hold is None and wall != (0.0, 0.0, 0.0):  # the reach's wall (twin.teleop.reach_wall_force), as live
            force = (float(force[0]) + wall[0], float(force[1]) + wall[1], float(force[2]) + wall[2])
        engaged = teleop.phase is Phase.RCM
        if engaged and teleop.entry is not None:
            drift = point_to_segment_distance(teleop.entry, robot.flange(world.q)[:3, 3], tip)
            max_drift = max(max_drift, drift)
        q_now = world.q
        ts.append(t)
        tips.append(tip)
        grips.append(grip)
        forces.append(force)
        phases.append(engaged)
        qs.append(q_now)
        events.extend(f"{t:.3f}s {e}" for e in tick_events)
        if notify.observers or recorder is not None:
            report = TickReport(
                t_s=clock_start_s + t,
                now_ns=now_ns,
                mode="rehearsal",
                stage="ENGAGED" if engaged else "VERTICAL",
                q_rad=_joints(q_now),
                tip_m=_v3(tip),
                tip_target_m=_v3(grip),
                rcm_m=_v3(teleop.entry) if engaged and teleop.entry is not None else None,
                force_n=_v3(force),
                blocked_code=None if unsafe is None else "HOLD_UNSAFE",
                blocked_text=None if unsafe is None else "; ".join(r.text for r in unsafe.reasons),
                approved=decision.q_command is not None,
                gate=None if verdict is None else gate_report(verdict),
                follow=teleop.follow.state.name,
            )
            notify(report)
        if recorder is not None:
            recorder.record_tick(report)
            sample = {
                "trial": name,
                "t_s": t,
                "tip_m": _vec(tip),
                "grip_m": _vec(grip),
                "force_n": _vec(force),
                "rcm_engaged": engaged,
            }
            recorder.record_json(TOPIC_SAMPLE, sample, now_ns, SCHEMAS[TOPIC_SAMPLE])
            if decision.outcome is not StepOutcome.APPROVED:
                rec = {
                    "trial": name,
                    "t_s": t,
                    "outcome": decision.outcome.value,
                    "codes": list(verdict.codes) if verdict is not None else [],
                    "text": "; ".join(r.text for r in verdict.reasons) if verdict is not None else "no request",
                    "hold_codes": list(decision.hold_verdict.codes) if decision.hold_verdict is not None else [],
                }
                recorder.record_json(TOPIC_GATE, rec, now_ns, SCHEMAS[TOPIC_GATE])
            for e in tick_events:
                recorder.record_json(TOPIC_EVENT, {"trial": name, "t_s": t, "event": e}, now_ns, SCHEMAS[TOPIC_EVENT])
    tip_arr = np.array(tips)
    score = score_trial(tip_arr, dt, stone_c)
    gate_median_us = float(np.median(gate_times) * 1e6) if gate_times else math.nan
    if recorder is not None:
        end = {
            "trial": name,
            "t_s": clock_start_s + t,
            "stone": stone,
            "samples": len(ts),
            "score_error": None,
            "score": {k: bool(v) if k == "reached_goal" else float(v) for k, v in score.as_dict().items()},
            "approved": approved,
            "rejected": rejected,
            "held_ticks": held,
            "reject_codes": dict(codes),
            "max_rcm_drift_m": float(max_drift),
            "min_surface_angle_deg": None if min_angle is None else float(min_angle),
            "gate_median_us": None if math.isnan(gate_median_us) else gate_median_us,
            "observer_errors": notify.errors,
        }
        recorder.record_json(TOPIC_TRIAL_END, end, clock_ns(t), SCHEMAS[TOPIC_TRIAL_END])
    return RehearsalResult(
        stone=stone,
        haptics=haptics,
        score=score,
        t_s=np.array(ts),
        tip_m=tip_arr,
        grip_m=np.array(grips),
        force_n=np.array(forces),
        phase_rcm=np.array(phases),
        q_rad=np.array(qs),
        approved=approved,
        rejected=rejected,
        held_ticks=held,
        reject_codes=dict(codes),
        events=tuple(events),
        max_rcm_drift_m=max_drift,
        min_surface_angle_deg=min_angle,
        wall_time_s=time.perf_counter() - wall0,
        gate_median_us=gate_median_us,
        trial=name,
        observer_errors=notify.errors,
        observer_error=notify.first_error,
    )
