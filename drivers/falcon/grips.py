"""The simulated hands that hold the mock Falcon's grip.

A grip has ``position_m`` and ``velocity_m_s`` (device frame), ``step(t, dt, force_n)`` (advance
to mock time ``t`` under the motors' force, N) and ``buttons(t)`` (the held :class:`~drivers.falcon.codec.Buttons`).
:class:`ScriptedGrip` follows a path and ignores the forces; :class:`HandModel` is a
mass-spring-damper pulled toward a hand target and pushed by the motor forces.
:func:`homing_motion` makes a hand path that does the homing gesture first.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from . import kinematics as kin

Path3 = Callable[[float], "np.ndarray | tuple[float, float, float]"]

#: a comfortable place to hold the grip (the middle of the workspace box)
REST_M = (0.0, 0.0, 0.125)


def _p3(v) -> np.ndarray:
    return np.asarray(v, dtype=float).reshape(3)


class ScriptedGrip:
    """The grip follows ``path(t)`` exactly and ignores the motor forces
    (which are recorded in ``last_force_n``). ``buttons(t)`` gives the held buttons."""

    def __init__(self, path: Path3 = lambda t: REST_M, buttons: Callable[[float], int] | None = None):
        self.path = path
        self._buttons = buttons
        self.position_m = _p3(path(0.0))
        self.velocity_m_s = np.zeros(3)
        self.last_force_n = np.zeros(3)

    def step(self, t: float, dt: float, force_n: np.ndarray) -> None:
        new = _p3(self.path(t))
        if dt > 0:
            self.velocity_m_s = (new - self.position_m) / dt
        self.position_m = new
        self.last_force_n = np.array(force_n, dtype=float)

    def buttons(self, t: float) -> int:
        return int(self._buttons(t)) if self._buttons else 0


class HandModel:
    """A hand holding the grip: m x'' = k (target(t) - x) - c x' + F_motor.

    Defaults (0.15 kg, 150 N/m, 6.6 N s/m, damping ratio 0.7) make 1 N of
    guidance move the grip by about 7 mm at rest. Integrated by semi-implicit
    Euler; a step that would leave the kinematic workspace stops the grip there
    (a mechanical stop).
    """

    def __init__(
        self,
        target: Path3 = lambda t: REST_M,
        mass_kg: float = 0.15,
        stiffness_n_m: float = 150.0,
        damping_n_s_m: float = 6.6,
        buttons: Callable[[float], int] | None = None,
        start_m=None,
    ):
        if not (mass_kg > 0 and stiffness_n_m >= 0 and damping_n_s_m >= 0):
            raise ValueError("hand model needs mass > 0, stiffness >= 0 and damping >= 0")
        self.target = target
        self.mass_kg = float(mass_kg)
        self.stiffness_n_m = float(stiffness_n_m)
        self.damping_n_s_m = float(damping_n_s_m)
        self._buttons = buttons
        self.position_m = _p3(target(0.0) if start_m is None else start_m)
        self.velocity_m_s = np.zeros(3)
        self.last_force_n = np.zeros(3)

    def step(self, t: float, dt: float, force_n: np.ndarray) -> None:
        f = np.asarray(force_n, dtype=float)
        self.last_force_n = f
        acc = (
            self.stiffness_n_m * (_p3(self.target(t)) - self.position_m) - self.damping_n_s_m * self.velocity_m_s + f
        ) / self.mass_kg
        v = self.velocity_m_s + acc * dt
        p = self.position_m + v * dt
        try:
            kin.inverse_kinematics(p)
        except kin.KinematicsError:
            self.velocity_m_s = np.zeros(3)
            return
        self.velocity_m_s, self.position_m = v, p

    def buttons(self, t: float) -> int:
        return int(self._buttons(t)) if self._buttons else 0


def homing_motion(
    then: Path3 = lambda t: REST_M,
    start_s: float = 0.1,
    out_z_m: float = 0.172,
    in_z_m: float = 0.115,
    duration_s: float = 0.6,
) -> Path3:
    """A hand path that does the homing gesture: it rests at ``then(0)`` until
    ``start_s``, pulls the grip out to ``out_z_m`` and pushes it in to ``in_z_m``
    over ``duration_s``, then blends (over 0.3 s) into ``then(t - end)``."""
    end = start_s + duration_s

    def path(t: float):
        rest = _p3(then(0.0))
        if t < start_s:
            return rest
        if t < end:
            s = (t - start_s) / duration_s
            if s < 0.5:
                z = rest[2] + (out_z_m - rest[2]) * math.sin(math.pi * s)  # out
                return np.array([rest[0], rest[1], z])
            z_top = out_z_m
            w = (s - 0.5) / 0.5
            return np.array([rest[0], rest[1], z_top + (in_z_m - z_top) * math.sin(0.5 * math.pi * w)])
        blend = min(1.0, (t - end) / 0.3)
        return (1 - blend) * np.array([rest[0], rest[1], in_z_m]) + blend * _p3(then(t - end))

    return path
