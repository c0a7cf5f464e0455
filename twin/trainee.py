"""A simulated trainee for pure-sim rehearsal: intent, hand dynamics, imperfections, learning.

Pure numpy, deterministic for a given seed. The trainee plans a route
(above the port -> the port -> a stone), moves along it with minimum-jerk
segments, presses the entry button when the tip rests at the port, and has
the imperfections a trainee has: a slow wandering error of a few millimetres
and a small physiological tremor. The hand is a mass-spring-damper pulled
toward the (imperfect) intent and pushed by the haptic force, so that haptic
guidance changes the motion the way it would on a Falcon.

**The parameters a person reads** (:class:`TraineeParams`, SI units in the names):

- ``speed_m_s``: cruising speed of each planned movement;
- ``reaction_delay_s``: the pause between one movement and the next (perceive the error, decide);
- ``hesitation_s``: the extra pause at the kidney: at the port before pressing the entry button,
  and before each correction inside the kidney;
- ``corrections_near_kidney`` and ``aim_error_fraction``: the access from the port to the stone is
  one primary movement and that many corrective movements; each but the last aims at the stone
  with an error of ``aim_error_fraction`` times the distance still to go (the last one aims true);
- ``wander_amplitude_m`` and ``wander_period_s``: the slow error off the ideal line, a sum of
  sinusoids per axis with periods drawn in the range;
- ``tremor_amplitude_m`` and ``tremor_frequency_hz``: physiological tremor (per axis, frequencies
  drawn within +-2 Hz of the centre);
- ``learning_rate_per_trial`` and ``practice_trials``: the imperfections (wander, aim error,
  hesitation) shrink by the factor ``(1 - learning_rate_per_trial) ** practice_trials``, where
  ``practice_trials`` is the practice before this trial (:meth:`TraineeParams.skill_factor`);
- ``haptic_compliance``: how the hand responds to the haptic force (1 = a passive hand, the force
  acts on it as on the Falcon's grip; above 1 the trainee also follows the guidance actively;
  below 1 resists it); ``haptic_learning_gain``: a trial with haptics counts as
  ``1 + haptic_learning_gain`` trials of practice (how much the trainee learns from the guidance;
  used by the cohort study, :mod:`twin.training.study`, to set ``practice_trials``);
- ``port_focus_radius_m`` and ``stone_focus_radius_m``: the wander fades out within these distances
  of the port and of the stone, where the trainee concentrates; ``inside_wander_fraction``: the part
  of the wander left once the tool is in the body (after the entry press: the tissue holds the tool).

Every new parameter's default leaves the model as it was (no hesitation, no corrections, no
learning, a passive hand): ``TraineeParams()`` is the rehearsal's default trainee. A population of
trainees (mean and spread of each parameter) and its calibration to the paper are in
:mod:`twin.training.cohort` and :mod:`twin.training.calibrate`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np


class TraineeParamsError(ValueError):
    """A simulated trainee's parameter out of its domain (the message names it)."""


@dataclass(frozen=True)
class TraineeParams:
    speed_m_s: float = 0.008  # cruising speed of the intent (the paper's users: ~5 mm/s)
    dwell_s: float = 0.6  # pause at the port before pressing the button
    hand_mass_kg: float = 0.25
    hand_stiffness_n_m: float = 150.0
    hand_damping_ratio: float = 0.9
    wander_amplitude_m: float = 0.0025  # slow error, per axis (a trainee's drift off the ideal line)
    wander_period_s: tuple[float, float] = (2.0, 7.0)
    tremor_amplitude_m: float = 0.0002
    seed: int = 0
    tremor_frequency_hz: float = 10.0  # centre of the per-axis tremor frequencies (drawn within +-2 Hz)
    reaction_delay_s: float = 0.0  # pause between two movements
    hesitation_s: float = 0.0  # extra pause at the kidney: before the entry press and before each correction
    corrections_near_kidney: int = 0  # corrective movements after the primary one, port -> stone
    aim_error_fraction: float = 0.0  # aim error of a movement / the distance still to go (all but the last)
    learning_rate_per_trial: float = 0.0  # fraction of the imperfections lost per trial of practice
    practice_trials: float = 0.0  # practice before this trial (haptic trials weigh 1 + haptic_learning_gain)
    haptic_compliance: float = 1.0  # gain on the haptic force felt by the hand (1 = passive hand)
    haptic_learning_gain: float = 0.0  # extra practice a trial with haptics gives
    port_focus_radius_m: float = 0.01  # the wander fades within this distance of the port
    stone_focus_radius_m: float = 0.0  # ... and within this distance of the stone (0: it does not)
    inside_wander_fraction: float = 1.0  # the wander left once the tool is in the body (after the entry press)

    def __post_init__(self) -> None:
        positive = (
            "speed_m_s",
            "hand_mass_kg",
            "hand_stiffness_n_m",
            "hand_damping_ratio",
            "tremor_frequency_hz",
            "port_focus_radius_m",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise TraineeParamsError(f"trainee parameter {name} must be a finite number > 0, got {v!r}")
        non_negative = (
            "dwell_s",
            "wander_amplitude_m",
            "tremor_amplitude_m",
            "reaction_delay_s",
            "hesitation_s",
            "aim_error_fraction",
            "practice_trials",
            "haptic_compliance",
            "haptic_learning_gain",
            "stone_focus_radius_m",
            "inside_wander_fraction",
        )
        for name in non_negative:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise TraineeParamsError(f"trainee parameter {name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.learning_rate_per_trial) and 0.0 <= self.learning_rate_per_trial < 1.0):
            raise TraineeParamsError(
                f"trainee parameter learning_rate_per_trial must be in [0, 1), got {self.learning_rate_per_trial!r}"
            )
        if not (isinstance(self.corrections_near_kidney, int) and 0 <= self.corrections_near_kidney <= 20):
            raise TraineeParamsError(
                "trainee parameter corrections_near_kidney must be an integer 0..20, "
                f"got {self.corrections_near_kidney!r}"
            )
        lo, hi = self.wander_period_s
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise TraineeParamsError(
                f"trainee parameter wander_period_s must be (low, high) seconds with 0 < low <= high, "
                f"got {self.wander_period_s!r}"
            )

    def skill_factor(self) -> float:
        """How much of the trainee's imperfections are left after ``practice_trials`` of practice."""
        return float((1.0 - self.learning_rate_per_trial) ** self.practice_trials)


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


@dataclass(frozen=True)
class Segment:
    start: np.ndarray
    end: np.ndarray
    t0: float
    duration: float


class SimulatedTrainee:
    """Plans the route and integrates the hand at a fixed step ``dt_s``."""

    def __init__(self, start_m, port_m, stone_m, params: TraineeParams = TraineeParams()):
        self.p = params
        start = np.asarray(start_m, float)
        port = np.asarray(port_m, float)
        stone = np.asarray(stone_m, float)
        self.port = port
        self.stone = stone
        self.skill = params.skill_factor()
        rng = np.random.default_rng(params.seed)
        lo, hi = params.wander_period_s
        self._wander_w = 2 * math.pi / rng.uniform(lo, hi, size=(3, 3))
        self._wander_phase = rng.uniform(0, 2 * math.pi, size=(3, 3))
        f = params.tremor_frequency_hz
        self._tremor_w = 2 * math.pi * rng.uniform(max(f - 2.0, 0.1), f + 2.0, size=3)
        self._tremor_phase = rng.uniform(0, 2 * math.pi, size=3)
        hesitation = params.hesitation_s * self.skill
        waypoints = [start, port]
        self.segments: list[Segment] = []
        t = 0.0
        for a, b in itertools.pairwise(waypoints):
            d = max(float(np.linalg.norm(b - a)) / params.speed_m_s, 0.5)
            self.segments.append(Segment(a, b, t, d))
            t += d
        self.press_time_s = t + params.dwell_s + params.reaction_delay_s + hesitation
        t = self.press_time_s + 0.2
        here = port
        moves = params.corrections_near_kidney + 1
        for k in range(moves):
            goal = stone
            if k < moves - 1 and params.aim_error_fraction > 0.0:
                to_go = float(np.linalg.norm(stone - here))
                sigma = params.aim_error_fraction * self.skill * to_go / math.sqrt(3.0)
                goal = stone + rng.normal(0.0, sigma, size=3)
            d = max(float(np.linalg.norm(goal - here)) / params.speed_m_s, 0.5)
            self.segments.append(Segment(here, goal, t, d))
            t += d
            if k < moves - 1:
                t += params.reaction_delay_s + hesitation
            here = goal
        self.end_time_s = t + 1.0
        self.x = start.copy()
        self.v = np.zeros(3)
        self._pressed = False

    def intent(self, t: float) -> np.ndarray:
        """Where the trainee means the tip to be at time t (no imperfections)."""
        seg = self.segments[0]
        for s in self.segments:
            if t >= s.t0:
                seg = s
        return seg.start + _min_jerk((t - seg.t0) / seg.duration) * (seg.end - seg.start)

    def error(self, t: float) -> np.ndarray:
        """The trainee's imperfection at time t: slow wander plus tremor.

        The wander fades out near the port (within ``port_focus_radius_m``: the button
        press needs the tip in the sheath, and the tissue holds the tool near the entry)
        and, if ``stone_focus_radius_m`` > 0, near the stone, where the trainee
        concentrates; practice shrinks it (:meth:`TraineeParams.skill_factor`)."""
        amp = self.p.wander_amplitude_m * self.skill
        wander = amp / math.sqrt(3) * np.sin(self._wander_w * t + self._wander_phase).sum(axis=1)
        tremor = self.p.tremor_amplitude_m * np.sin(self._tremor_w * t + self._tremor_phase)
        here = self.intent(t)
        focus = min(1.0, float(np.linalg.norm(here - self.port)) / self.p.port_focus_radius_m)
        if t >= self.press_time_s:
            focus *= self.p.inside_wander_fraction
        if self.p.stone_focus_radius_m > 0.0:
            focus *= min(1.0, float(np.linalg.norm(here - self.stone)) / self.p.stone_focus_radius_m)
        return focus * wander + tremor

    def button_pressed(self, t: float) -> bool:
        """The press edge of the entry button (true once, at the press time)."""
        if not self._pressed and t >= self.press_time_s:
            self._pressed = True
            return True
        return False

    def step(self, t: float, dt_s: float, force_n) -> np.ndarray:
        """Integrate the hand one step under the haptic force; returns the grip position."""
        m, k = self.p.hand_mass_kg, self.p.hand_stiffness_n_m
        c = 2.0 * self.p.hand_damping_ratio * math.sqrt(k * m)
        target = self.intent(t) + self.error(t)
        f = self.p.haptic_compliance * np.asarray(force_n, float)
        # semi-implicit Euler, stable for dt << sqrt(m/k)
        acc = (k * (target - self.x) - c * self.v + f) / m
        self.v = self.v + dt_s * acc
        self.x = self.x + dt_s * self.v
        return self.x.copy()

    def done(self, t: float) -> bool:
        return t >= self.end_time_s
