"""The Meca500 R3 model: the one place its geometry and limits are written down.

Everything else (the URDF in ``assets/meca500``, the twin, the gate, the mock
robot, the drivers) derives from the constants in this module; tests prove
that each derived file agrees.

Units are SI: metres and radians (radians per second for speeds).

Sources:
- MDH table: the paper's Table 1 (``shared/reference/paper-notes.md``),
  modified Denavit-Hartenberg in Craig's convention,
  ``T(i-1 -> i) = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)``.
- Joint limits: the paper's Table 2 (default and modified sets). They agree
  with the ranges Mecademic publishes for the Meca500 R3 (J1 +-175 deg,
  J2 -70..+90 deg, J3 -135..+70 deg, J4 +-170 deg, J5 +-115 deg, J6 +-180 deg).
- Joint speed limits: Mecademic, "Programming manual for Meca500 (R3 & R4),
  firmware 9.2.x" (revision 1, 2022-11-02), section 2.1.6 MoveJointsVel: the
  admissible joint velocities are +-150, +-150, +-180, +-300, +-300 and
  +-500 deg/s for J1..J6 (checked for this project on 2026-12-12).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class MdhRow:
    """One row of a modified-DH table (Craig): alpha_{i-1}, a_{i-1}, d_i, theta offset."""

    alpha_rad: float
    a_m: float
    d_m: float
    theta_offset_rad: float


_D = math.radians

#: Table 1 of the paper, joints 1..6.
MDH: tuple[MdhRow, ...] = (
    MdhRow(_D(0.0), 0.000, 0.135, 0.0),
    MdhRow(_D(-90.0), 0.000, 0.000, _D(-90.0)),
    MdhRow(_D(0.0), 0.135, 0.000, 0.0),
    MdhRow(_D(-90.0), 0.038, 0.120, 0.0),
    MdhRow(_D(90.0), 0.000, 0.000, 0.0),
    MdhRow(_D(-90.0), 0.000, 0.070, 0.0),
)

#: The tool frame row of Table 1: alpha_6 = -90 deg, a_6 = 0, d = -L (tip) or -dc.
TOOL_ALPHA_RAD: float = _D(-90.0)
TOOL_A_M: float = 0.0

#: Default tool (nephroscope / sheath stand-in) dimensions.
DEFAULT_TOOL_LENGTH_M: float = 0.150
DEFAULT_TOOL_DIAMETER_M: float = 0.003

#: Check value from the paper / Mecademic: the flange origin at q = 0.
ZERO_POSE_FLANGE_M: tuple[float, float, float] = (0.190, 0.0, 0.308)

N_JOINTS: int = 6


@dataclass(frozen=True)
class JointLimits:
    """Lower and upper joint limits in radians, one pair per joint."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    name: str = "custom"

    def __post_init__(self) -> None:
        if len(self.lower) != N_JOINTS or len(self.upper) != N_JOINTS:
            raise ValueError(f"joint limits need {N_JOINTS} lower and upper values")
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
                raise ValueError(f"joint {i + 1} limits must be finite with lower < upper, got [{lo}, {hi}]")

    @property
    def lower_array(self) -> np.ndarray:
        return np.array(self.lower, dtype=float)

    @property
    def upper_array(self) -> np.ndarray:
        return np.array(self.upper, dtype=float)

    def with_joint(self, joint_index: int, lower: float, upper: float, name: str | None = None) -> JointLimits:
        """A copy with joint ``joint_index`` (0-based) limited to [lower, upper]."""
        lo = list(self.lower)
        hi = list(self.upper)
        lo[joint_index] = float(lower)
        hi[joint_index] = float(upper)
        return JointLimits(tuple(lo), tuple(hi), name or f"{self.name}+j{joint_index + 1}")

    def contains(self, q: npt.ArrayLike, strict: bool = True) -> bool:
        q = np.asarray(q, dtype=float)
        if strict:
            return bool(np.all(q > self.lower_array) and np.all(q < self.upper_array))
        return bool(np.all(q >= self.lower_array) and np.all(q <= self.upper_array))


#: Table 2, default set.
DEFAULT_LIMITS = JointLimits(
    lower=(-3.05, -1.22, -2.36, -2.97, -2.01, -math.pi),
    upper=(3.05, 1.57, 1.22, 2.97, 2.01, math.pi),
    name="default",
)

#: Table 2, modified set: joint 1 limited to [-1.00, 0.40] rad (the Fig. 5 experiment).
MODIFIED_LIMITS = DEFAULT_LIMITS.with_joint(0, -1.00, 0.40, name="modified")

LIMIT_SETS: dict[str, JointLimits] = {"default": DEFAULT_LIMITS, "modified": MODIFIED_LIMITS}

#: Meca500 R3 maximum joint speeds (programming manual fw 9.2.x, section 2.1.6), rad/s.
JOINT_SPEED_LIMITS_DEG_S: tuple[float, ...] = (150.0, 150.0, 180.0, 300.0, 300.0, 500.0)
JOINT_SPEED_LIMITS_RAD_S: tuple[float, ...] = tuple(math.radians(v) for v in JOINT_SPEED_LIMITS_DEG_S)

#: Joint acceleration limits used by the twin's follower and the mock robot, rad/s^2.
#: Mecademic does not publish a number; the robot's default SetJointAcc (100 %)
#: reaches full speed in roughly 0.1 s, which this value reproduces.
JOINT_ACCEL_LIMITS_RAD_S2: tuple[float, ...] = tuple(10.0 * v for v in JOINT_SPEED_LIMITS_RAD_S)
