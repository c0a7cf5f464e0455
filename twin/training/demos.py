"""Expert demonstrations from the rig: a recorded session becomes a demonstration, and a folder of
demonstrations is checked before a field is built from it.

**Recording a demonstration** (:func:`demonstration_from_recording`). An expert performs the access
with the haptic field off, live or on the mock rig, and the session is recorded (the twin node's
MCAP recording, a rehearsal's, or ``pcnl-twin record`` from outside). The access is one trial:

- from a recording with tick reports (``pcnl-twin/tick``: the twin node, the rehearsal), the joint
  angles ``q_rad`` of every tick and the engagement of the remote centre of motion (``rcm_m`` set),
  inside the trial's ``trial/begin`` .. ``trial/end`` window;
- from a recording of the bus only (``pcnl-twin record``, ``demos record --connect``), the measured
  joints of the robot's state (``<prefix>/meca500/state``) and the engagement from the twin's status
  (``<prefix>/twin/status``, phase ``rcm``; a few hertz, so the start is known to a status period).
  The records are read as the user's own file, without verifying their tags.

The demonstration is trimmed to the access: the engagement of the RCM (fixed in the sheath) that
reaches the stone, up to the first sample whose tip (forward kinematics, the scene's tool) is within
``goal_radius_m`` of the stone, preceded by the descent to the port from ``approach_m`` (60 mm, as
the generated demonstrations) above the port plane: the field's stiffness profile needs each path
to start outside the body and cross the port (the funnel toward the entry point,
:func:`haptics.profile.signed_arc_from_port`). A trial that never reaches the stone, or that has no
approach from outside, is not a demonstration (:class:`DemoRecordError`). It is resampled in time
to ``rate_hz`` (50 Hz, as the generated demonstrations of ``assets/demos``; the field re-samples
along the path itself, section 3.1) by linear interpolation of each joint, and named
``<stone>-...`` (:func:`demo_name`) so that the twin's per-target field
(``haptics.defaults.default_field(target=...)``) picks it for its stone.

**Checking demonstrations** (:func:`check_demonstration`). Each demonstration's six criteria
(:func:`twin.assessment.score_trial`), its poses replayed through the safety gate step by step
(:meth:`twin.gate.SafetyGate.check` at the demonstration's own sample period; the RCM, once the
tip is past it, at the pivot that the shaft lines of the samples more than 5 mm inside share),
whether it reaches its stone, and whether the field's stiffness profile can use it (it must start
outside the body and cross the port). One the gate rejects anywhere, that misses the
stone or that the field cannot use is rejected: a field built from it would pull trainees along a
path the twin forbids.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from haptics.demos import Demonstration, tip_path
from twin.assessment import AssessmentError, TrialScore
from twin.recording.trials import nearest_stone, recorded_trials, score_samples
from twin.recording.writer import TOPIC_TICK

DEFAULT_RATE_HZ = 50.0
DEFAULT_GOAL_RADIUS_M = 0.002
#: The descent kept before the engagement: the generated demonstrations start this far above the port.
DEFAULT_APPROACH_M = 0.060


class DemoRecordError(ValueError):
    """A recording that holds no usable access for a demonstration (the message says why)."""


@dataclass(frozen=True)
class AccessSamples:
    """The samples of one trial: times (s), joints (M, 6) and whether the RCM was engaged (M,)."""

    trial: str
    stone: str | None
    t_s: np.ndarray
    q_rad: np.ndarray
    engaged: np.ndarray
    source: str  # "ticks" or "bus"


@dataclass(frozen=True)
class RecordedDemo:
    """A demonstration cut from a recording, and where it came from."""

    demo: Demonstration
    trial: str
    stone: str
    source: str
    engaged_at_s: float  # the RCM engagement, on the demonstration's clock (after the descent)
    duration_s: float
    samples_in: int  # recorded samples inside the access
    closest_m: float  # the tip's closest approach to the stone centre


def demo_name(stone: str, out: str | Path) -> str:
    """The name of a demonstration of ``stone`` written to ``out``: the file's stem when it already
    starts with ``<stone>-``, else ``<stone>-<stem>``, so that the twin's per-target field
    (``haptics.defaults.default_field(target=...)``) picks it for its stone."""
    stem = Path(out).stem
    name = stem if stem == stone or stem.startswith(f"{stone}-") else f"{stone}-{stem}"
    if "\n" in name or not name.strip():
        raise DemoRecordError(f"demonstration name {name!r} must be a single non-empty line")
    return name


def trim_access(
    engaged: np.ndarray,
    tips_m: np.ndarray,
    stone_m: np.ndarray,
    port_m: np.ndarray,
    port_axis: np.ndarray,
    goal_radius_m: float = DEFAULT_GOAL_RADIUS_M,
    approach_m: float = DEFAULT_APPROACH_M,
) -> tuple[int, int, int, float]:
    """``(first, engaged, last, closest_m)``: the sample range of the access (inclusive) and its
    engagement sample. ``last`` is the first sample within ``goal_radius_m`` of the stone while
    engaged; ``engaged`` the start of that engagement; ``first`` the last sample before it whose tip
    was ``approach_m`` or more outside the port plane (else the first sample of the descent that is
    outside it at all). :class:`DemoRecordError` if there is no such access."""
    if not engaged.any():
        raise DemoRecordError(
            "the trial never engaged the remote centre of motion (the entry button in the sheath): no access"
        )
    dist = np.linalg.norm(tips_m - np.asarray(stone_m, float), axis=1)
    closest = float(np.min(np.where(engaged, dist, np.inf)))
    hits = np.nonzero(engaged & (dist <= goal_radius_m))[0]
    if not hits.size:
        raise DemoRecordError(
            f"the tip never came within {goal_radius_m * 1e3:g} mm of the stone while engaged "
            f"(closest {closest * 1e3:.2f} mm): not a demonstration of this access"
        )
    last = int(hits[0])
    start = last
    while start > 0 and engaged[start - 1]:
        start -= 1
    height = -((tips_m - np.asarray(port_m, float)) @ np.asarray(port_axis, float))  # > 0 outside the body
    high = np.nonzero(height[: start + 1] >= approach_m)[0]
    if high.size:
        first = int(high[-1])
    else:
        outside = height[: start + 1] > 0
        if not outside.any():
            raise DemoRecordError(
                "the recording has no approach from outside the body before the engagement (the field needs the "
                "descent to the port): start recording with the tool above the port"
            )
        first = int(np.argmax(outside))
    return first, start, last, closest


def resample_joints(t_s: np.ndarray, q_rad: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Times from 0 at about ``rate_hz`` (both ends kept) and the joints interpolated linearly to them."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise DemoRecordError(f"rate_hz must be a positive number, got {rate_hz!r}")
    t = np.asarray(t_s, float) - float(t_s[0])
    total = float(t[-1])
    if total <= 0:
        raise DemoRecordError("the access lasts no time (one sample): nothing to resample")
    n = max(2, int(round(total * rate_hz)) + 1)
    grid = np.linspace(0.0, total, n)
    q = np.stack([np.interp(grid, t, q_rad[:, j]) for j in range(6)], axis=1)
    return grid, q


def _tick_samples(rec: Any, stone_centers: Mapping[str, Any]) -> list[AccessSamples]:
    trials = recorded_trials(rec, stone_centers)
    if not trials:
        return []
    ticks: list[tuple[int, list[float] | None, bool]] = []
    for m in rec.records((TOPIC_TICK,)):
        try:
            obj = json.loads(m.data)
        except ValueError:
            continue
        if isinstance(obj, dict):
            ticks.append((m.log_time_ns, obj.get("q_rad"), obj.get("rcm_m") is not None))
    times = np.array([t for t, _, _ in ticks], dtype=np.int64)
    out = []
    for tr in trials:
        lo = int(np.searchsorted(times, tr.begin_ns, side="left"))
        hi = len(times) if tr.end_ns is None else int(np.searchsorted(times, tr.end_ns, side="right"))
        window = [(t, q, e) for t, q, e in ticks[lo:hi] if q is not None and len(q) == 6]
        if not window:
            continue
        t_s = np.array([(t - tr.begin_ns) * 1e-9 for t, _, _ in window])
        q = np.array([q for _, q, _ in window], dtype=float)
        engaged = np.array([e for _, _, e in window], dtype=bool)
        out.append(AccessSamples(tr.name, tr.stone, t_s, q, engaged, "ticks"))
    return out


def _bus_samples(rec: Any, prefix: str = "pcnl") -> list[AccessSamples]:
    from drivers.auth import TAG_BYTES
    from drivers.wire import HEADER, Keys, RobotState, TwinStatus, peek_header

    keys = Keys(prefix)
    states: list[tuple[int, tuple[float, ...]]] = []
    status: list[tuple[int, bool]] = []
    for m in rec.records((keys.robot_state, keys.twin_status)):
        h = peek_header(m.data)
        if h is None:
            continue
        body = m.data[HEADER.size : -TAG_BYTES]
        try:
            if m.topic == keys.robot_state and h.schema_id == RobotState.SCHEMA_ID:
                states.append((m.log_time_ns, cast(RobotState, RobotState.unpack_payload(body)).q))
            elif m.topic == keys.twin_status and h.schema_id == TwinStatus.SCHEMA_ID:
                rcm = cast(TwinStatus, TwinStatus.unpack_payload(body)).phase == "rcm"
                status.append((m.log_time_ns, rcm))
        except Exception:  # a damaged record is skipped: the file is the user's own, read as is
            continue
    if not states or not status:
        return []
    t_states = np.array([t for t, _ in states], dtype=np.int64)
    t_status = np.array([t for t, _ in status], dtype=np.int64)
    flags = np.array([e for _, e in status], dtype=bool)
    idx = np.searchsorted(t_status, t_states, side="right") - 1
    engaged = np.where(idx >= 0, flags[np.clip(idx, 0, None)], False)
    t0 = int(t_states[0])
    return [
        AccessSamples(
            "bus", None, (t_states - t0) * 1e-9, np.array([q for _, q in states], dtype=float), engaged, "bus"
        )
    ]


def access_samples(rec: Any, stone_centers: Mapping[str, Any], prefix: str = "pcnl") -> list[AccessSamples]:
    """Every trial of a recording as samples (tick reports when it has them, else the bus records)."""
    return _tick_samples(rec, stone_centers) or _bus_samples(rec, prefix)


def demonstration_from_recording(
    recording: str | Path,
    scene: Any,
    stone: str,
    *,
    name: str | None = None,
    trial: str | None = None,
    goal_radius_m: float = DEFAULT_GOAL_RADIUS_M,
    rate_hz: float = DEFAULT_RATE_HZ,
    approach_m: float = DEFAULT_APPROACH_M,
    prefix: str = "pcnl",
) -> RecordedDemo:
    """The demonstration of ``stone`` in a session recording (module docstring).

    ``scene`` (a :class:`twin.scene.Scene`) gives the tool and the stone; ``name`` the demonstration's
    name (default ``<stone>-recorded``, see :func:`demo_name`). ``trial`` picks a trial by
    name; by default the last trial toward ``stone`` that reaches it. :class:`DemoRecordError` (or
    :class:`twin.recording.reader.RecordingFileError` for an unreadable file) with a sentence."""
    from ik import Meca500
    from twin.recording.reader import open_recording

    if stone not in scene.stone_centers:
        raise DemoRecordError(f"unknown stone {stone!r}; the scene has {sorted(scene.stone_centers)}")
    stone_m = np.asarray(scene.stone_centers[stone], float)
    rec = open_recording(recording)
    candidates = access_samples(rec, scene.stone_centers, prefix)
    if not candidates:
        raise DemoRecordError(
            f"{recording}: no trial with joint samples in this recording (neither tick reports nor the robot's "
            "state and the twin's status on the bus)"
        )
    if trial is not None:
        chosen = [c for c in candidates if c.trial == trial]
        if not chosen:
            raise DemoRecordError(f"{recording}: no trial {trial!r}; the trials are {[c.trial for c in candidates]}")
    else:
        chosen = [c for c in candidates if c.stone in (stone, None)]
        if not chosen:
            raise DemoRecordError(
                f"{recording}: no trial toward {stone!r}; the trials are "
                + ", ".join(f"{c.trial} ({c.stone})" for c in candidates)
            )
    robot = Meca500(scene.tool_length_m)
    port = np.asarray(scene.port.center_m, float)
    axis = np.asarray(scene.port.axis, float)
    problems = []
    for c in reversed(chosen):
        tips = np.array([robot.tip(q) for q in c.q_rad])
        try:
            first, start, last, closest = trim_access(c.engaged, tips, stone_m, port, axis, goal_radius_m, approach_m)
            t, q = resample_joints(c.t_s[first : last + 1], c.q_rad[first : last + 1], rate_hz)
        except DemoRecordError as exc:
            problems.append(f"trial {c.trial}: {exc}")
            continue
        demo = Demonstration(name or f"{stone}-recorded", t, q, scene.tool_length_m, source=str(recording))
        return RecordedDemo(
            demo,
            c.trial,
            stone,
            c.source,
            float(c.t_s[start] - c.t_s[first]),
            float(t[-1]),
            last - first + 1,
            closest,
        )
    raise DemoRecordError(f"{recording}: no access to {stone!r} in this recording: " + "; ".join(problems))


# ---------------------------------------------------------------------------------------------- checking


@dataclass(frozen=True)
class DemoCheck:
    """What :func:`check_demonstration` found for one demonstration."""

    name: str
    source: str
    stone: str | None
    score: TrialScore | None
    reached: bool
    closest_m: float
    gate_steps: int  # steps replayed through the gate
    gate_rejected: int  # of them, rejected
    gate_codes: tuple[str, ...]  # the codes of the rejections, each once, in order of appearance
    first_rejection: str  # the first rejected step, for people ("" if none)
    problems: tuple[str, ...]  # why it is rejected; empty when accepted

    @property
    def accepted(self) -> bool:
        return not self.problems


def stone_of(demo_name: str, stone_names: Sequence[str]) -> str | None:
    """The stone a demonstration is named after (``<stone>`` or ``<stone>-...``), longest match first."""
    for s in sorted(stone_names, key=len, reverse=True):
        if demo_name == s or demo_name.startswith(f"{s}-"):
            return s
    return None


def pivot_point(
    frame6_m: np.ndarray, tips_m: np.ndarray, prior_m: np.ndarray, prior_weight: float = 1e-3
) -> np.ndarray:
    """The point closest (least squares) to the shaft lines ``frame6 -> tip``, pulled slightly toward
    ``prior_m`` so that a straight insertion (parallel lines) still has one answer."""
    d = tips_m - frame6_m
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    eye = np.eye(3)
    proj = eye[None, :, :] - d[:, :, None] * d[:, None, :]
    a = proj.sum(axis=0) + prior_weight * len(d) * eye
    b = np.einsum("nij,nj->i", proj, tips_m) + prior_weight * len(d) * prior_m
    return np.linalg.solve(a, b)


def check_demonstration(
    demo: Demonstration, scene: Any, gate: Any, *, goal_radius_m: float = DEFAULT_GOAL_RADIUS_M
) -> DemoCheck:
    """Criteria, gate replay and stone reached for one demonstration (module docstring)."""
    from ik import Meca500

    problems: list[str] = []
    if abs(demo.tool_length_m - scene.tool_length_m) > 1e-9:
        problems.append(
            f"recorded with a {demo.tool_length_m * 1e3:g} mm tool, the scene's is {scene.tool_length_m * 1e3:g} mm"
        )
    robot = Meca500(demo.tool_length_m)
    tips = tip_path(demo)
    frames6 = np.array([robot.flange(q)[:3, 3] for q in demo.q_rad])
    stone = stone_of(demo.name, list(scene.stone_centers)) or nearest_stone(tips[-1:], scene.stone_centers)
    score: TrialScore | None = None
    closest = math.nan
    reached = False
    if stone is None:
        problems.append("the scene has no stone to judge it against")
    else:
        stone_m = np.asarray(scene.stone_centers[stone], float)
        dist = np.linalg.norm(tips - stone_m, axis=1)
        closest = float(dist.min())
        reached = closest <= goal_radius_m
        if not reached:
            problems.append(
                f"misses {stone}: the tip comes no closer than {closest * 1e3:.2f} mm to its centre "
                f"(a demonstration must reach within {goal_radius_m * 1e3:g} mm)"
            )
        try:
            score = score_samples(demo.t_s, tips, stone_m)
        except AssessmentError as exc:
            problems.append(f"cannot be scored: {exc}")
    # the field's stiffness profile needs a path that starts outside the body and crosses the port
    from haptics.profile import geometry_from_scene, signed_arc_from_port

    try:
        signed_arc_from_port(tips, geometry_from_scene(scene), demo.name)
    except ValueError as exc:
        problems.append(f"the field cannot use it: {exc}")
    # the RCM: from the first sample whose tip is in the sheath (inside the port's bore, at or above the
    # skin point) or deeper, the shaft pivots about one point; before it the tool moves freely
    port = np.asarray(scene.port.center_m, float)
    axis = np.asarray(scene.port.axis, float)
    axial = (tips - port) @ axis
    radial = np.linalg.norm((tips - port) - axial[:, None] * axis, axis=1)
    in_sheath = (radial <= scene.port.radius_m) & (axial >= -scene.port.length_m)
    start = int(np.argmax(in_sheath)) if in_sheath.any() else len(tips)
    deep = np.nonzero(axial > 0.005)[0]
    rcm = None
    if deep.size:
        rcm = pivot_point(frames6[deep], tips[deep], port)
    period = float(np.median(np.diff(demo.t_s)))
    steps = rejected = 0
    codes: list[str] = []
    first_text = ""
    for k in range(1, len(demo.q_rad)):
        pivot = rcm if (rcm is not None and k >= start and (tips[k] - rcm) @ axis >= -1e-4) else None
        v = gate.check(demo.q_rad[k - 1], demo.q_rad[k], rcm_point=pivot, period_s=max(period, 1e-3))
        steps += 1
        if not v.ok:
            rejected += 1
            for c in v.codes:
                if c not in codes:
                    codes.append(c)
            if not first_text:
                first_text = f"step {k} at {demo.t_s[k]:.2f} s: " + "; ".join(r.text for r in v.reasons)
    if rejected:
        problems.append(f"the gate rejects {rejected} of its {steps} steps ({', '.join(codes)}); first: {first_text}")
    return DemoCheck(
        demo.name,
        demo.source,
        stone,
        score,
        reached,
        closest,
        steps,
        rejected,
        tuple(codes),
        first_text,
        tuple(problems),
    )
