"""Novint Falcon kinematics: encoders, inverse and forward kinematics, force mapping.

Pure math (``math`` and ``numpy``), no I/O, so that the driver, the mock and the
twin share one model. The model is libnifalcon's ``FalconKinematicStamper``
(A. Barrow after R. E. Stamper), restated in ``falcon-protocol.md`` section 4,
with two deliberate differences:

* the third column of the Jacobian is ``sin(theta2) * sin(theta3) / D``
  (libnifalcon has ``sin(theta2) * sin(theta2) / D``, a known bug there; section 4.5);
* forward kinematics is an undamped, warm-started Newton iteration with a
  backtracking line search, converged to 1e-9 rad instead of 0.01 rad.

Device frame (section 4.1): metres, origin at the centre of the arm bases,
+x right, +y up and +z out of the device toward the user; the grip sits at
positive z. Forces are newtons in that frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------- geometry (FalconGeometry.h, section 4.2)

A = 0.060  # thigh length, m
B = 0.1025  # shin (parallelogram) side, m
C = 0.01443  # shin joint to end-effector centre, u component, m
D = 0.01125  # shin to end-effector connection joint, m
E = 0.01125  # knee to shin connection joint, m
F = -0.025  # shin joint to end-effector centre, v component, m
R = 0.0400  # frame origin to leg base, u component, m
S = -0.02309  # frame origin to leg base, v component, m
PHI = (math.pi / 2 + math.pi / 12, -math.pi / 6 + math.pi / 12, -5 * math.pi / 6 + math.pi / 12)
_CPHI = tuple(math.cos(p) for p in PHI)
_SPHI = tuple(math.sin(p) for p in PHI)

WHEEL_SLOTS = 320
SHAFT_DIAMETER_M = 0.01425
ARM_DIAMETER_M = 0.110
THETA_OFFSET_DEG = 35.0
#: arm angle per encoder count, degrees (section 4.3): 0.036434659 deg
DEG_PER_COUNT = (math.pi * SHAFT_DIAMETER_M / (4 * WHEEL_SLOTS)) / (math.pi * ARM_DIAMETER_M / 360.0)

#: libnifalcon's torque-to-command scale (section 4.6): command = -10000 * tau [N m].
COUNTS_PER_NM = 10000.0
#: default safe force limit (CHAI3D's Falcon max force, section 0), N
DEFAULT_MAX_FORCE_N = 8.0
#: motor command saturation (Novint's driver saturates here, section 3.6)
MAX_MOTOR_COMMAND = 4095

#: centre of libnifalcon's HDAL workspace box x, y in [-0.06, 0.06], z in [0.075, 0.175] (section 4.1)
WORKSPACE_CENTER_M = (0.0, 0.0, 0.125)
#: encoder 0 on every arm (theta1 = 35 deg): the home position, about (0, 0, 0.1346) m
HOME_GUESS_M = (0.0, 0.0, 0.1346)

FK_TOLERANCE_RAD = 1e-9


class KinematicsError(ValueError):
    """A position, angle or force the model cannot handle."""


class OutOfWorkspace(KinematicsError):
    """The inverse kinematics has no real solution at this position."""


@dataclass(frozen=True)
class LegAngles:
    """The inverse kinematics of one position: per leg theta1 (active arm),
    theta2 (knee) and theta3 (shin), radians."""

    theta1: tuple[float, float, float]
    theta2: tuple[float, float, float]
    theta3: tuple[float, float, float]


@dataclass(frozen=True)
class FkResult:
    """Forward kinematics result. ``position_m`` is the last good position when
    ``converged`` is False (the caller decides what to do)."""

    position_m: np.ndarray
    converged: bool
    iterations: int
    residual_rad: float


@dataclass(frozen=True)
class MotorCommand:
    """A force turned into motor commands.

    ``force_n`` is the force actually requested after the magnitude limit;
    ``commands`` are the int16 motor values after the +-4095 clamp (which
    scales all three together, so the direction is kept)."""

    commands: tuple[int, int, int]
    force_n: np.ndarray
    torque_nm: np.ndarray
    force_limited: bool
    command_limited: bool


# --------------------------------------------------------------------------- encoders (section 4.3)


def encoder_to_theta(counts) -> np.ndarray:
    """Encoder counts -> arm angles theta1, rad: theta1 = counts * 0.0364347 deg + 35 deg."""
    c = np.asarray(counts, dtype=float)
    return np.radians(c * DEG_PER_COUNT + THETA_OFFSET_DEG)


def theta_to_encoder(theta_rad) -> np.ndarray:
    """Arm angles theta1, rad -> real-valued encoder counts (round them for a device)."""
    t = np.asarray(theta_rad, dtype=float)
    return (np.degrees(t) - THETA_OFFSET_DEG) / DEG_PER_COUNT


# --------------------------------------------------------------------------- inverse kinematics (section 4.4)


def _leg_ik(i: int, x: float, y: float, z: float) -> tuple[float, float, float]:
    cp, sp = _CPHI[i], _SPHI[i]
    u = cp * x + sp * y - R
    v = -sp * x + cp * y - S
    w = z
    c3 = (v + F) / B
    if not -1.0 <= c3 <= 1.0:
        raise OutOfWorkspace(f"leg {i + 1}: shin angle has no solution at ({x:.4f}, {y:.4f}, {z:.4f}) m")
    th3 = math.acos(c3)
    s3 = math.sin(th3)
    k = u * u + w * w + 2 * C * u + A * A + C * C - D * D - E * E - B * B * s3 * s3 - 2 * B * (D + E) * s3 - 2 * D * E
    l0 = k - 2 * A * u - 2 * A * C
    l1 = -4 * A * w
    l2 = k + 2 * A * u + 2 * A * C
    disc = l1 * l1 - 4 * l0 * l2
    if disc < 0 or l2 == 0:
        raise OutOfWorkspace(f"leg {i + 1}: thigh angle has no real solution at ({x:.4f}, {y:.4f}, {z:.4f}) m")
    t = (-l1 - math.sqrt(disc)) / (2 * l2)
    th1 = 2 * math.atan(t)
    c2 = (-u + A * math.cos(th1) - C) / (-D - E - B * s3)
    if not -1.0 <= c2 <= 1.0:
        raise OutOfWorkspace(f"leg {i + 1}: knee angle has no solution at ({x:.4f}, {y:.4f}, {z:.4f}) m")
    return th1, math.acos(c2), th3


def _xyz(position) -> tuple[float, float, float]:
    p = np.asarray(position, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise KinematicsError(f"position must be 3 finite numbers in metres, got {position!r}")
    return float(p[0]), float(p[1]), float(p[2])


def _ik_tuple(x: float, y: float, z: float):
    return tuple(_leg_ik(i, x, y, z) for i in range(3))


def inverse_kinematics(position_m) -> LegAngles:
    """Position (m, device frame) -> the three legs' angles. Raises :class:`OutOfWorkspace`."""
    legs = _ik_tuple(*_xyz(position_m))
    return LegAngles(tuple(leg[0] for leg in legs), tuple(leg[1] for leg in legs), tuple(leg[2] for leg in legs))


def arm_angles(position_m) -> np.ndarray:
    """theta1 of the three arms (rad) at a position: the quantity the encoders measure."""
    return np.array(inverse_kinematics(position_m).theta1)


def position_to_encoders(position_m) -> np.ndarray:
    """Real-valued encoder counts of a grip position (the mock rounds them)."""
    return theta_to_encoder(arm_angles(position_m))


# --------------------------------------------------------------------------- Jacobian (section 4.5)


def _m_rows(legs):
    rows = []
    for i, (th1, th2, th3) in enumerate(legs):
        s3, c3, c2, s2 = math.sin(th3), math.cos(th3), math.cos(th2), math.sin(th2)
        den = -A * s3 * (math.sin(th1) * c2 - s2 * math.cos(th1))
        if den == 0.0 or not math.isfinite(den):
            raise OutOfWorkspace(f"leg {i + 1} is at a singular configuration")
        cp, sp = _CPHI[i], _SPHI[i]
        rows.append(((cp * c2 * s3 - sp * c3) / den, (sp * c2 * s3 + cp * c3) / den, s2 * s3 / den))
    return rows


def angle_jacobian(position_m) -> np.ndarray:
    """M = d theta1 / d(x, y, z) (rad/m), with the corrected third column
    sin(theta2) sin(theta3) / D (libnifalcon repeats sin(theta2) there)."""
    return np.array(_m_rows(_ik_tuple(*_xyz(position_m))))


def jacobian(position_m) -> np.ndarray:
    """J = M^-1: joint rates (rad/s) -> grip velocity (m/s), as libnifalcon's ``jacobian()``."""
    return np.linalg.inv(angle_jacobian(position_m))


def _det3(m) -> float:
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


def _solve3(m, r) -> tuple[float, float, float]:
    """Solve m x = r for 3x3 m (tuples) by Cramer's rule; fast for scalars."""
    det = _det3(m)
    if det == 0.0 or not math.isfinite(det):
        raise OutOfWorkspace("the arm Jacobian is singular")
    out = []
    for j in range(3):
        mj = [list(row) for row in m]
        for i in range(3):
            mj[i][j] = r[i]
        out.append(_det3(mj) / det)
    return out[0], out[1], out[2]


def _transpose(m):
    return tuple(tuple(m[i][j] for i in range(3)) for j in range(3))


# --------------------------------------------------------------------------- forward kinematics (section 4.5)


class ForwardKinematics:
    """Warm-started Newton forward kinematics: arm angles -> grip position.

    Each call starts from the previous solution (the first from ``start_m``).
    Step: p <- p + M(p)^-1 (theta_target - theta1(p)), halved until the residual
    decreases and the IK stays real; stops when max |residual| < ``tol_rad``.
    If the warm start fails it retries once from ``start_m``. A failed solve
    keeps the previous position and reports ``converged=False``.
    """

    def __init__(self, start_m=HOME_GUESS_M, tol_rad: float = FK_TOLERANCE_RAD, max_iterations: int = 40):
        self.start_m = _xyz(start_m)
        self.tol_rad = float(tol_rad)
        self.max_iterations = int(max_iterations)
        self._p = self.start_m

    def reset(self, start_m=None) -> None:
        self._p = self.start_m if start_m is None else _xyz(start_m)

    @property
    def last_position_m(self) -> np.ndarray:
        return np.array(self._p)

    def _newton(self, target, p):
        try:
            legs = _ik_tuple(*p)
        except OutOfWorkspace:
            return None, 0, math.inf
        res = [target[i] - legs[i][0] for i in range(3)]
        err = max(abs(v) for v in res)
        for it in range(self.max_iterations):
            if err < self.tol_rad:
                return p, it, err
            try:
                step = _solve3(_m_rows(legs), res)
            except OutOfWorkspace:
                return None, it, err
            g = 1.0
            for _ in range(30):
                q = (p[0] + g * step[0], p[1] + g * step[1], p[2] + g * step[2])
                try:
                    legs_q = _ik_tuple(*q)
                except OutOfWorkspace:
                    g *= 0.5
                    continue
                res_q = [target[i] - legs_q[i][0] for i in range(3)]
                err_q = max(abs(v) for v in res_q)
                if err_q < err:
                    break
                g *= 0.5
            else:
                return None, it + 1, err
            p, legs, res, err = q, legs_q, res_q, err_q
        return (p, self.max_iterations, err) if err < self.tol_rad else (None, self.max_iterations, err)

    def solve(self, theta1_rad) -> FkResult:
        t = np.asarray(theta1_rad, dtype=float).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise KinematicsError(f"arm angles must be 3 finite numbers in radians, got {theta1_rad!r}")
        target = (float(t[0]), float(t[1]), float(t[2]))
        p, its, err = self._newton(target, self._p)
        if p is None and self._p != self.start_m:
            p, its2, err = self._newton(target, self.start_m)
            its += its2
        if p is None:
            return FkResult(np.array(self._p), False, its, err)
        self._p = p
        return FkResult(np.array(p), True, its, err)

    def solve_encoders(self, counts) -> FkResult:
        return self.solve(encoder_to_theta(counts))


def forward_kinematics(theta1_rad, start_m=HOME_GUESS_M) -> FkResult:
    """One cold forward-kinematics solve (see :class:`ForwardKinematics`)."""
    return ForwardKinematics(start_m).solve(theta1_rad)


# --------------------------------------------------------------------------- forces (section 4.6)


def _force3(force_n, what="force") -> tuple[float, float, float]:
    f = np.asarray(force_n, dtype=float).reshape(-1)
    if f.shape != (3,) or not np.all(np.isfinite(f)):
        raise KinematicsError(f"{what} must be 3 finite numbers in newtons, got {force_n!r}")
    return float(f[0]), float(f[1]), float(f[2])


def joint_torques(position_m, force_n) -> np.ndarray:
    """tau = J^T F (N m) with J = M^-1, i.e. solve M^T tau = F."""
    rows = _m_rows(_ik_tuple(*_xyz(position_m)))
    return np.array(_solve3(_transpose(rows), _force3(force_n)))


def motor_commands(
    position_m,
    force_n,
    max_force_n: float = DEFAULT_MAX_FORCE_N,
    max_command: int = MAX_MOTOR_COMMAND,
    counts_per_nm: float = COUNTS_PER_NM,
) -> MotorCommand:
    """Cartesian force at a grip position -> the three motor commands.

    1. |F| is limited to ``max_force_n`` (direction kept);
    2. tau = J^T F;
    3. command = -counts_per_nm * tau, truncated toward zero as libnifalcon does;
    4. if any |command| exceeds ``max_command`` all three are scaled down together.
    """
    if not (max_force_n > 0 and math.isfinite(max_force_n)):
        raise KinematicsError(f"max_force_n must be positive and finite, got {max_force_n}")
    if not (0 < max_command <= 32767):
        raise KinematicsError(f"max_command must be in 1..32767, got {max_command}")
    fx, fy, fz = _force3(force_n)
    mag = math.sqrt(fx * fx + fy * fy + fz * fz)
    force_limited = mag > max_force_n
    if force_limited:
        k = max_force_n / mag
        fx, fy, fz = fx * k, fy * k, fz * k
    rows = _m_rows(_ik_tuple(*_xyz(position_m)))
    tau = _solve3(_transpose(rows), (fx, fy, fz))
    raw = [-counts_per_nm * t for t in tau]
    peak = max(abs(v) for v in raw)
    command_limited = peak > max_command
    if command_limited:
        raw = [v * (max_command / peak) for v in raw]
    c1, c2, c3 = (max(-max_command, min(max_command, int(v))) for v in raw)
    return MotorCommand((c1, c2, c3), np.array((fx, fy, fz)), np.array(tau), force_limited, command_limited)


def force_from_commands(position_m, commands, counts_per_nm: float = COUNTS_PER_NM) -> np.ndarray:
    """Inverse of the force mapping (for the mock): tau = -command / counts_per_nm,
    F = J^-T tau = M^T tau (N, device frame)."""
    c = np.asarray(commands, dtype=float).reshape(-1)
    if c.shape != (3,):
        raise KinematicsError(f"need 3 motor commands, got {commands!r}")
    m = angle_jacobian(position_m)
    return m.T @ (-c / counts_per_nm)
