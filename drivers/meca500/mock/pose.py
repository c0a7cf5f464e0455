"""The mock Meca500's pose maths: the flange pose it reports for a joint configuration, and back.

Poses are the robot's: the flange reference frame (FRF) in the world reference frame (WRF), as
x, y, z in mm and mobile XYZ Euler angles in degrees. The kinematics are :class:`ik.kinematics.Meca500`
(the one MDH table); Mecademic's FRF is MDH frame 6 turned 180 deg about z.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ik.kinematics import Meca500

N_JOINTS = 6
DEG_PER_RAD = 180.0 / math.pi

_FRF_FROM_F6 = np.diag([-1.0, -1.0, 1.0])  # Mecademic's flange frame is MDH frame 6 turned 180 deg about z


def _rot_xyz(a: float, b: float, c: float) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rx @ ry @ rz


def pose_from_joints(kin: Meca500, q_rad) -> tuple[float, ...]:
    """FRF pose in the WRF as the robot reports it: x,y,z mm and mobile XYZ Euler angles deg."""
    t = kin.flange(list(q_rad))
    r = t[:3, :3] @ _FRF_FROM_F6
    b = math.asin(max(-1.0, min(1.0, r[0, 2])))
    if abs(r[0, 2]) < 1.0 - 1e-9:
        a = math.atan2(-r[1, 2], r[2, 2])
        c = math.atan2(-r[0, 1], r[0, 0])
    else:  # gimbal lock: put everything in alpha
        a = math.atan2(r[2, 1], r[1, 1])
        c = 0.0
    p = t[:3, 3] * 1000.0
    return (float(p[0]), float(p[1]), float(p[2]), a * DEG_PER_RAD, b * DEG_PER_RAD, c * DEG_PER_RAD)


def pose_matrix(pose) -> np.ndarray:
    """The 4x4 transform (metres) of MDH frame 6 for a robot pose (x,y,z mm, XYZ Euler deg)."""
    x, y, z, a, b, c = pose
    m = np.eye(4)
    m[:3, :3] = _rot_xyz(math.radians(a), math.radians(b), math.radians(c)) @ _FRF_FROM_F6.T
    m[:3, 3] = (x / 1000.0, y / 1000.0, z / 1000.0)
    return m


def solve_pose(kin: Meca500, target: np.ndarray, q0, iterations: int = 80, tol_m: float = 1e-6) -> list[float] | None:
    """Damped least-squares IK of MDH frame 6 to the 4x4 ``target`` from ``q0``; None if not reached."""
    q = np.array(q0, dtype=float)
    for _ in range(iterations):
        t = kin.flange(q)
        ep = target[:3, 3] - t[:3, 3]
        re = target[:3, :3] @ t[:3, :3].T
        angle = math.acos(max(-1.0, min(1.0, (np.trace(re) - 1.0) / 2.0)))
        if angle < 1e-9:
            eo = np.zeros(3)
        else:
            axis = np.array([re[2, 1] - re[1, 2], re[0, 2] - re[2, 0], re[1, 0] - re[0, 1]])
            n = np.linalg.norm(axis)
            eo = axis / n * angle if n > 1e-12 else np.zeros(3)
        err = np.concatenate([ep, 0.1 * eo])  # 0.1 m per rad weighting
        if np.linalg.norm(err) < tol_m:
            return [float(v) for v in q]
        jac = np.zeros((6, N_JOINTS))
        h = 1e-6
        for i in range(N_JOINTS):
            dq = q.copy()
            dq[i] += h
            td = kin.flange(dq)
            jac[:3, i] = (td[:3, 3] - t[:3, 3]) / h
            rd = td[:3, :3] @ t[:3, :3].T
            jac[3:, i] = 0.1 * np.array([rd[2, 1] - rd[1, 2], rd[0, 2] - rd[2, 0], rd[1, 0] - rd[0, 1]]) / (2 * h)
        lam = 1e-4
        q = q + jac.T @ np.linalg.solve(jac @ jac.T + lam * np.eye(6), err)
    return None


def plan_pose(
    kin: Meca500, q_rad, pose, linear: bool, limit_violation: Callable[[list[float]], str | None]
) -> list | str:
    """The joint targets of a move from ``q_rad`` to ``pose``: one for ``MovePose``, up to 50 along
    the straight line for ``MoveLin``; or the robot's error text when the pose or the line is out of
    reach (``limit_violation(q)`` names a joint limit that ``q`` breaks, None if none)."""
    if not linear:
        q = solve_pose(kin, pose_matrix(pose), q_rad)
        if q is None:
            return f"Pose {tuple(round(p, 3) for p in pose)} is out of reach."
        bad = limit_violation(q)
        return f"Pose out of reach: {bad}" if bad else [q]
    start = np.array(pose_from_joints(kin, q_rad))
    goal = np.array(pose, dtype=float)
    steps = int(min(50, max(2, math.ceil(np.linalg.norm(goal[:3] - start[:3]) / 5.0))))
    # position on the straight line, orientation by slerp (Euler angles are degenerate at beta = 90 deg)
    from scipy.spatial.transform import Rotation, Slerp

    r0 = Rotation.from_matrix(pose_matrix(start)[:3, :3] @ _FRF_FROM_F6)
    r1 = Rotation.from_matrix(pose_matrix(goal)[:3, :3] @ _FRF_FROM_F6)
    slerp = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))
    path, q = [], list(q_rad)
    for k in range(1, steps + 1):
        s = k / steps
        target = np.eye(4)
        target[:3, :3] = slerp([s]).as_matrix()[0] @ _FRF_FROM_F6.T
        target[:3, 3] = ((1 - s) * start[:3] + s * goal[:3]) / 1000.0
        q = solve_pose(kin, target, q)
        if q is None:
            return f"Linear path to {tuple(round(v, 3) for v in pose)} leaves the workspace."
        bad = limit_violation(q)
        if bad:
            return f"Linear path out of reach: {bad}"
        path.append(q)
    return path
