"""Trials of a live session, and the six criteria of a recorded trial.

In shadow mode a trial is one engagement of the remote centre of motion: it begins on the first
tick whose report has an RCM (the trainee pressed the entry button with the tip in the sheath) and
ends on the first tick without one (released, or the session ended). :class:`LiveTrials` is a
tick observer that records the boundaries on ``trial/begin`` and ``trial/end`` (the channels the
rehearsal uses too) and, on ``trial/end``, the six criteria of :mod:`twin.assessment`, computed on
the recorder's thread (never on the loop's).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from twin.assessment import AssessmentError, TrialScore, score_trial
from twin.observe import TickReport
from twin.recording.writer import TOPIC_TICK, TOPIC_TRIAL_BEGIN, TOPIC_TRIAL_END, SessionRecorder

_NUM = {"type": "number"}
LIVE_TRIAL_BEGIN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "pcnl-twin live trial begin (the RCM engaged)",
    "type": "object",
    "properties": {
        "trial": {"type": "string"},
        "stone": {"type": ["string", "null"]},
        "haptics": {"type": "boolean"},
        "rate_hz": _NUM,
        "t_s": _NUM,
        "source": {"type": "string"},
    },
    "required": ["trial", "stone", "haptics", "rate_hz", "t_s", "source"],
}
LIVE_TRIAL_END_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "pcnl-twin live trial end (the six criteria of section 4.5)",
    "type": "object",
    "properties": {
        "trial": {"type": "string"},
        "t_s": _NUM,
        "samples": {"type": "integer"},
        "stone": {"type": ["string", "null"]},
        "score": {"type": ["object", "null"], "properties": {name: {} for name in TrialScore.__dataclass_fields__}},
        "score_error": {"type": ["string", "null"]},
        "rejected_ticks": {"type": "integer"},
    },
    "required": ["trial", "t_s", "samples", "stone", "score", "score_error"],
}


def nearest_stone(tips: np.ndarray, stone_centers: Mapping[str, Any]) -> str | None:
    """The stone the tip came closest to (the trial's target when none was named)."""
    if not len(tips) or not stone_centers:
        return None
    best = min(
        stone_centers, key=lambda n: float(np.min(np.linalg.norm(tips - np.asarray(stone_centers[n], float), axis=1)))
    )
    return str(best)


def score_samples(times_s: ArrayLike, tips_m: ArrayLike, stone_m: ArrayLike) -> TrialScore:
    """The six criteria of tip samples taken at (about) a constant step: the step is their mean
    spacing. :class:`twin.assessment.AssessmentError` for unusable samples."""
    t = np.asarray(times_s, dtype=float)
    if len(t) < 2:
        raise AssessmentError(f"a trial needs at least 2 tip samples to score, got {len(t)}")
    dt = float(t[-1] - t[0]) / (len(t) - 1)
    return score_trial(np.asarray(tips_m, dtype=float), dt, stone_m)


class LiveTrials:
    """A tick observer that records a live session's trials (module docstring). In the twin node
    it follows the recorder's ticks on the writer thread (``SessionRecorder.record_loop``: its
    records are written right after the tick that made them); :meth:`finish` goes there too
    (``recorder.on_writer(trials.finish)``). Cheap either way: it appends the tip and, at a
    trial's end, hands the samples to the recorder."""

    def __init__(
        self,
        recorder: SessionRecorder,
        stone_centers: Mapping[str, Any],
        *,
        stone: str | None,
        haptics: bool,
        rate_hz: float,
    ):
        self.recorder = recorder
        self.stone_centers = {k: np.asarray(v, float) for k, v in stone_centers.items()}
        self.stone = stone
        self.haptics = bool(haptics)
        self.rate_hz = float(rate_hz)
        self.count = 0
        self._name: str | None = None
        self._times: list[float] = []
        self._tips: list[tuple[float, ...]] = []
        self._rejected = 0
        self._last: TickReport | None = None

    def __call__(self, report: TickReport) -> None:
        self._last = report
        engaged = report.rcm_m is not None
        if engaged and self._name is None:
            self.count += 1
            self._name = f"{self.stone or 'trial'}-live-{self.count}"
            self._times, self._tips, self._rejected = [], [], 0
            self.recorder.record_json(
                TOPIC_TRIAL_BEGIN,
                {
                    "trial": self._name,
                    "stone": self.stone,
                    "haptics": self.haptics,
                    "rate_hz": self.rate_hz,
                    "t_s": report.t_s,
                    "source": "live",
                },
                report.now_ns,
                LIVE_TRIAL_BEGIN_SCHEMA,
            )
        if self._name is None:
            return
        if not engaged:
            self._end(report.t_s, report.now_ns)
            return
        if report.tip_m is not None:
            self._times.append(report.t_s)
            self._tips.append(report.tip_m)
        if report.gate is not None and not report.gate.ok:
            self._rejected += 1

    def finish(self) -> None:
        """End the trial under way, if any (at the end of the session)."""
        if self._name is not None and self._last is not None:
            self._end(self._last.t_s, self._last.now_ns)

    def _end(self, t_s: float, now_ns: int) -> None:
        name, times, tips, rejected = self._name, self._times, self._tips, self._rejected
        self._name = None
        stone, centers = self.stone, self.stone_centers

        def end_record() -> dict:
            arr = np.asarray(tips, dtype=float).reshape(-1, 3)
            target = stone if stone is not None else nearest_stone(arr, centers)
            score, error = None, None
            try:
                if target is None:
                    raise AssessmentError("no stone to score against")
                s = score_samples(times, arr, centers[target])
                score = {
                    k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in s.as_dict().items()
                }
            except AssessmentError as exc:
                error = str(exc)
            return {
                "trial": name,
                "t_s": t_s,
                "samples": len(times),
                "stone": target,
                "score": score,
                "score_error": error,
                "rejected_ticks": rejected,
            }

        self.recorder.record_computed(TOPIC_TRIAL_END, end_record, now_ns, LIVE_TRIAL_END_SCHEMA)


@dataclass(frozen=True)
class RecordedTrial:
    """One trial of a recording: its window, its tick series and its six criteria."""

    name: str
    stone: str | None
    begin_ns: int
    end_ns: int | None  # None: the recording ends inside the trial
    t_s: np.ndarray  # (M,) seconds since the trial's begin
    tip_m: np.ndarray  # (M, 3), NaN where the tick had no tip
    force_n: np.ndarray  # (M, 3)
    clearance_m: np.ndarray  # (M,) the gate's minimum clearance, NaN where no step was checked (or none is near)
    angle_deg: np.ndarray  # (M,) the kidney-surface angle, NaN where the shaft is not in the kidney
    rejected: np.ndarray  # (M,) bool: the gate rejected the tick's step
    score: TrialScore | None
    score_error: str | None
    score_source: str  # "recorded" (trial/end) or "computed" (from the tick series)


def _nan3(v: Any) -> tuple[float, float, float]:
    return (math.nan, math.nan, math.nan) if v is None else (float(v[0]), float(v[1]), float(v[2]))


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def recorded_trials(rec: Any, stone_centers: Mapping[str, Any] | None = None) -> list[RecordedTrial]:
    """The trials of a recording (``trial/begin`` .. ``trial/end``, live or rehearsal), with their
    tick series; the criteria from ``trial/end`` when it has them, else computed from the tips
    (against ``stone_centers``, e.g. the recording's scene)."""
    ticks: list[tuple[int, dict]] = []
    begins: list[tuple[int, dict]] = []
    ends: dict[str, tuple[int, dict]] = {}
    for m in rec.records((TOPIC_TICK, TOPIC_TRIAL_BEGIN, TOPIC_TRIAL_END)):
        try:
            obj = json.loads(m.data)
        except ValueError:
            continue
        if not isinstance(obj, dict):
            continue
        if m.topic == TOPIC_TICK:
            ticks.append((m.log_time_ns, obj))
        elif m.topic == TOPIC_TRIAL_BEGIN:
            begins.append((m.log_time_ns, obj))
        elif isinstance(obj.get("trial"), str):
            ends[obj["trial"]] = (m.log_time_ns, obj)
    times = np.array([t for t, _ in ticks], dtype=np.int64)
    out: list[RecordedTrial] = []
    for begin_ns, b in begins:
        name = str(b.get("trial", f"trial-{len(out) + 1}"))
        end_ns, e = ends.get(name, (None, {}))
        lo = int(np.searchsorted(times, begin_ns, side="left"))
        hi = len(times) if end_ns is None else int(np.searchsorted(times, end_ns, side="right"))
        window = [obj for _, obj in ticks[lo:hi]]
        t_s = (times[lo:hi] - begin_ns) * 1e-9
        tip = np.array([_nan3(o.get("tip_m")) for o in window]).reshape(-1, 3)
        force = np.array([_nan3(o.get("force_n")) for o in window]).reshape(-1, 3)
        gates = [o.get("gate") or {} for o in window]
        clearance = np.array([_num(g.get("min_clearance_m")) for g in gates])
        angle = np.array([_num(g.get("surface_angle_deg")) for g in gates])
        rejected = np.array([bool(g) and not g.get("ok", True) for g in gates], dtype=bool)
        stone = e.get("stone") or b.get("stone") or None
        score, error, source = None, None, "recorded"
        recorded = e.get("score")
        if isinstance(recorded, dict) and set(TrialScore.__dataclass_fields__) <= set(recorded):
            try:
                score = TrialScore(**{k: recorded[k] for k in TrialScore.__dataclass_fields__})
            except TypeError:
                score = None
        if score is None:
            source = "computed"
            ok = np.all(np.isfinite(tip), axis=1)
            centers = {k: np.asarray(v, float) for k, v in (stone_centers or {}).items()}
            if stone is None:
                stone = nearest_stone(tip[ok], centers)
            stone_m = b.get("stone_m") or (centers.get(stone) if stone is not None else None)
            try:
                if stone_m is None:
                    raise AssessmentError("no stone to score against (none named, and no scene to find one)")
                score = score_samples(t_s[ok], tip[ok], stone_m)
            except AssessmentError as exc:
                error = e.get("score_error") or str(exc)
        out.append(
            RecordedTrial(
                name, stone, begin_ns, end_ns, t_s, tip, force, clearance, angle, rejected, score, error, source
            )
        )
    return out
