"""Teleoperation logic: the procedure's phases and the tip-to-joints step (paper section 4.4).

Pure logic on numpy arrays (no I/O, no pybullet): the rehearsal loop and the
live loop both call :meth:`Teleop.step` with the operator's tip target and
the latest button edges, then pass the requested joints to the safety gate.

Phases:

1. ``FREE``: the tool is outside the body and kept vertical; the tip follows
   the operator (``RcmSolver.solve_free``).
2. The operator places the tip in the sheath and presses the entry button:
   if the tip is within ``engage_radius_m`` of the port, the tip position is
   recorded as the entry point (the remote centre of motion).
3. ``RCM``: the shaft is kept through the entry point while the tip follows
   the operator (``RcmSolver.solve``). Pressing the button again with the tip
   back at or above the entry releases the RCM.

A target the IK cannot reach does not produce a request: the step reports
``ik_converged=False`` and the loop holds the arm where it is.

The operator's target is shaped before the IK, as a sheath shapes a real
tool (:meth:`Teleop.shape_target`): the tip moves at most ``max_tip_speed_m_s``
per tick, and in the RCM phase the tip's motion across the shaft is limited
to ``max_pivot_rate_rad_s`` times the insertion depth. At the entry (zero
depth) the tool can only be pushed in along its axis; the deeper it is, the
faster it may pivot. Without this, a tiny sideways motion at the entry would
ask the arm to swing the whole tool at once (the RCM problem is degenerate
when the tip is at the entry point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
import numpy.typing as npt

from ik import RcmSolver


class Phase(Enum):
    FREE = "free"
    RCM = "rcm"


@dataclass(frozen=True)
class TeleopStep:
    """One step's outcome. ``q_request`` is None when nothing should be requested."""

    phase: Phase
    q_request: np.ndarray | None
    rcm_point: np.ndarray | None
    ik_converged: bool
    tip_error_m: float
    rcm_error_m: float
    event: str = ""  # "ENGAGED", "RELEASED", "ENGAGE_REFUSED:<why>", "IK_FAILED"


class Teleop:
    """The phase state machine and the IK call of one teleoperation loop."""

    def __init__(
        self,
        solver: RcmSolver,
        port_center_m: npt.ArrayLike,
        engage_radius_m: float = 0.003,
        max_tip_error_m: float = 1e-4,
        *,
        period_s: float = 0.002,
        max_tip_speed_m_s: float = 0.05,
        max_pivot_rate_rad_s: float = 0.5,
    ) -> None:
        for name, v in (
            ("period_s", period_s),
            ("max_tip_speed_m_s", max_tip_speed_m_s),
            ("max_pivot_rate_rad_s", max_pivot_rate_rad_s),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        self.period_s = float(period_s)
        self.max_tip_speed_m_s = float(max_tip_speed_m_s)
        self.max_pivot_rate_rad_s = float(max_pivot_rate_rad_s)
        self.solver = solver
        self.port_center = np.asarray(port_center_m, dtype=float).reshape(3)
        self.engage_radius_m = float(engage_radius_m)
        self.max_tip_error_m = float(max_tip_error_m)
        self.phase = Phase.FREE
        self.entry: np.ndarray | None = None

    def _rcm_entry(self) -> np.ndarray:
        """The entry point of the RCM phase (recorded when it was engaged)."""
        if self.entry is None:
            raise RuntimeError("the RCM phase has no entry point")
        return self.entry

    def step(self, tip_target_m: npt.ArrayLike, q_current: npt.ArrayLike, button_pressed: bool = False) -> TeleopStep:
        """Advance one loop tick; ``button_pressed`` is the entry button's press edge."""
        target = np.asarray(tip_target_m, dtype=float)
        q_current = np.asarray(q_current, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            return TeleopStep(self.phase, None, self.entry, False, math.inf, math.inf, "BAD_TARGET")
        event = ""
        if button_pressed:
            event = self._toggle(q_current)
        target = self.shape_target(target, q_current)
        if self.phase is Phase.FREE:
            r = self.solver.solve_free(target, q_current)
        else:
            r = self.solver.solve(target, self._rcm_entry(), q_current)
        ok = r.converged or (r.tip_error <= self.max_tip_error_m and r.rcm_error <= self.max_tip_error_m)
        if not ok:
            return TeleopStep(self.phase, None, self.entry, False, r.tip_error, r.rcm_error, event or "IK_FAILED")
        return TeleopStep(self.phase, r.q, self.entry, True, r.tip_error, r.rcm_error, event)

    def shape_target(self, target: np.ndarray, q_current: npt.ArrayLike) -> np.ndarray:
        """The tip target actually solved for this tick (see the module docstring)."""
        robot = self.solver.robot
        tip = robot.tip(q_current)
        delta = target - tip
        step_max = self.max_tip_speed_m_s * self.period_s
        if self.phase is Phase.RCM:
            axis = robot.tool_axis(q_current)  # toward the tip, i.e. into the body
            along = float(np.dot(delta, axis))
            perp = delta - along * axis
            depth = max(0.0, float(np.dot(tip - self._rcm_entry(), axis)))
            perp_max = self.max_pivot_rate_rad_s * depth * self.period_s
            n = float(np.linalg.norm(perp))
            if n > perp_max:
                perp = perp * (perp_max / n)
            delta = along * axis + perp
        n = float(np.linalg.norm(delta))
        if n > step_max:
            delta = delta * (step_max / n)
        return tip + delta

    def _toggle(self, q_current: npt.ArrayLike) -> str:
        tip = self.solver.robot.tip(q_current)
        if self.phase is Phase.FREE:
            dist = float(np.linalg.norm(tip - self.port_center))
            if dist > self.engage_radius_m:
                return (
                    f"ENGAGE_REFUSED:tip is {dist * 1e3:.1f} mm from the port "
                    f"(limit {self.engage_radius_m * 1e3:.1f} mm)"
                )
            self.entry = tip.copy()
            self.phase = Phase.RCM
            return "ENGAGED"
        # Release only with the tip back at or above the entry (nothing inserted).
        axis = self.solver.robot.tool_axis(q_current)
        depth = float(np.dot(tip - self._rcm_entry(), axis))
        if depth > 0.5 * self.engage_radius_m:
            return f"RELEASE_REFUSED:tip is {depth * 1e3:.1f} mm inside the entry"
        self.phase = Phase.FREE
        self.entry = None
        return "RELEASED"
