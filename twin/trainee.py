"""A simulated trainee for pure-sim rehearsal: intent, hand dynamics, imperfections.

Pure numpy, deterministic for a given seed. The trainee plans a route
(above the port -> the port -> a stone), moves along it with minimum-jerk
segments, presses the entry button when the tip rests at the port, and has
the imperfections a trainee has: a slow wandering error of a few millimetres
and a small physiological tremor (8-12 Hz). The hand is a mass-spring-damper
pulled toward the (imperfect) intent and pushed by the haptic force, so that
haptic guidance changes the motion the way it would on a Falcon.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np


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
        waypoints = [start, port]
        self.segments: list[Segment] = []
        t = 0.0
        for a, b in itertools.pairwise(waypoints):
            d = max(float(np.linalg.norm(b - a)) / params.speed_m_s, 0.5)
            self.segments.append(Segment(a, b, t, d))
            t += d
        self.press_time_s = t + params.dwell_s
        t = self.press_time_s + 0.2
        d = max(float(np.linalg.norm(stone - port)) / params.speed_m_s, 0.5)
        self.segments.append(Segment(port, stone, t, d))
        self.end_time_s = t + d + 1.0
        rng = np.random.default_rng(params.seed)
        lo, hi = params.wander_period_s
        self._wander_w = 2 * math.pi / rng.uniform(lo, hi, size=(3, 3))
        self._wander_phase = rng.uniform(0, 2 * math.pi, size=(3, 3))
        self._tremor_w = 2 * math.pi * rng.uniform(8.0, 12.0, size=3)
        self._tremor_phase = rng.uniform(0, 2 * math.pi, size=3)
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

        The wander fades out near the port and at the stone, where the
        trainee concentrates (and where the button press needs the tip in
        the sheath)."""
        wander = self.p.wander_amplitude_m / math.sqrt(3) * np.sin(self._wander_w * t + self._wander_phase).sum(axis=1)
        tremor = self.p.tremor_amplitude_m * np.sin(self._tremor_w * t + self._tremor_phase)
        focus = min(1.0, float(np.linalg.norm(self.intent(t) - self.port)) / 0.01)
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
        f = np.asarray(force_n, float)
        # semi-implicit Euler, stable for dt << sqrt(m/k)
        acc = (k * (target - self.x) - c * self.v + f) / m
        self.v = self.v + dt_s * acc
        self.x = self.x + dt_s * self.v
        return self.x.copy()

    def done(self, t: float) -> bool:
        return t >= self.end_time_s
