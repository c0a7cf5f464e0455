"""Forward kinematics and the analytic task Jacobian of the Meca500 with a rigid tool.

Paper section 2.1, eqs. 1-9 (restated in ``shared/reference/paper-notes.md``):
modified DH (Craig) chain ``T(i-1 -> i) = RotX(alpha_{i-1}) TransX(a_{i-1})
RotZ(theta_i) TransZ(d_i)`` (eq. 1); the tool tip and the constrained point are
points on the tool, ``p = [a_6, -d sin(alpha_6), d cos(alpha_6)]`` in frame 6
with ``d = -L`` or ``d = -dc`` (eqs. 2-5); the task is ``x = [tip, c]`` (6x1)
and ``J = dx/dq`` (eq. 9), computed analytically from the joint axes
(``dp/dq_i = z_i x (p - o_i)`` for revolute joints).

The hot path is written in scalar ``math`` on Python floats: for 6x6 problems
numpy's per-call overhead costs more than the arithmetic. The public methods
accept and return numpy arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from .params import DEFAULT_TOOL_LENGTH_M, MDH, N_JOINTS, TOOL_A_M, TOOL_ALPHA_RAD

#: A point or direction as three floats.
Vec3 = tuple[float, float, float]
#: A rotation matrix, row-major, as nine floats.
Rot9 = tuple[float, float, float, float, float, float, float, float, float]
#: A frame's pose: (rotation, origin).
Pose = tuple[Rot9, Vec3]
FloatArray = npt.NDArray[np.float64]
#: Three (or six) floats given as a sequence or a float array.
PointLike = Sequence[float] | FloatArray

# Per-joint constants of the MDH table, unpacked once.
_CA = tuple(math.cos(r.alpha_rad) for r in MDH)
_SA = tuple(math.sin(r.alpha_rad) for r in MDH)
_A = tuple(r.a_m for r in MDH)
_DD = tuple(r.d_m for r in MDH)
_OFF = tuple(r.theta_offset_rad for r in MDH)


#: Unit direction of the tool in frame 6, from the tool row: d = -dist gives
#: p = dist * (0, sin(alpha_6), -cos(alpha_6)) + (a_6, 0, 0) (eqs. 4-5); components below
#: 1e-15 are exactly 0. The IK, the C kernel and the safety gate all use it.
def _snap_tiny(c: float) -> float:
    return 0.0 if abs(c) < 1e-15 else c


TOOL_DIR6: Vec3 = (_snap_tiny(0.0), _snap_tiny(math.sin(TOOL_ALPHA_RAD)), _snap_tiny(-math.cos(TOOL_ALPHA_RAD)))


def mdh_matrix(alpha: float, a: float, theta: float, d: float) -> FloatArray:
    """The 4x4 modified-DH link transform RotX(alpha) TransX(a) RotZ(theta) TransZ(d) (eq. 1)."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def frame_poses(q: Sequence[float]) -> list[Pose]:
    """Scalar FK (eq. 1): poses of frames 0..6 as (R row-major 9-tuple, origin 3-tuple).

    ``q`` is 6 floats (rad). This is the one implementation of the chain in
    Python: the IK's inner loop, the safety gate and every FK method of
    :class:`Meca500` (``frames`` included) read it (the C kernel in
    ``_ckernel.c`` does the same arithmetic in the same order, and its tests
    prove the results are bit-identical).
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    px = py = pz = 0.0
    out: list[Pose] = [((r00, r01, r02, r10, r11, r12, r20, r21, r22), (px, py, pz))]
    cos, sin = math.cos, math.sin
    for i in range(6):
        th = q[i] + _OFF[i]
        ct, st = cos(th), sin(th)
        ca, sa, a, d = _CA[i], _SA[i], _A[i], _DD[i]
        # Local rotation L = [[ct,-st,0],[st ca, ct ca, -sa],[st sa, ct sa, ca]], translation t = (a, -sa d, ca d)
        tx, ty, tz = a, -sa * d, ca * d
        px, py, pz = (
            px + r00 * tx + r01 * ty + r02 * tz,
            py + r10 * tx + r11 * ty + r12 * tz,
            pz + r20 * tx + r21 * ty + r22 * tz,
        )
        l10, l11, l12 = st * ca, ct * ca, -sa
        l20, l21, l22 = st * sa, ct * sa, ca
        r00, r01, r02 = (
            r00 * ct + r01 * l10 + r02 * l20,
            -r00 * st + r01 * l11 + r02 * l21,
            r01 * l12 + r02 * l22,
        )
        r10, r11, r12 = (
            r10 * ct + r11 * l10 + r12 * l20,
            -r10 * st + r11 * l11 + r12 * l21,
            r11 * l12 + r12 * l22,
        )
        r20, r21, r22 = (
            r20 * ct + r21 * l10 + r22 * l20,
            -r20 * st + r21 * l11 + r22 * l21,
            r21 * l12 + r22 * l22,
        )
        out.append(((r00, r01, r02, r10, r11, r12, r20, r21, r22), (px, py, pz)))
    return out


_POSES: dict[tuple[float, ...], list[Pose]] = {}
_POSES_MAX = 128


def cached_frame_poses(q: Sequence[float]) -> list[Pose]:
    """:func:`frame_poses` of ``q``, remembered: the loops ask for the same q several times (the gate
    checks the step to q, the next tick's teleoperation starts from it, the observers show it).
    Keyed by the exact floats; the returned list is shared: do not change it. Safe across threads
    (one dict operation at a time; a race only computes a pose twice)."""
    key = tuple(q)
    hit = _POSES.get(key)
    if hit is None:
        hit = frame_poses(key)
        if len(_POSES) >= _POSES_MAX:
            _POSES.clear()
        _POSES[key] = hit
    return hit


def joint_axes(q: Sequence[float]) -> tuple[list[Vec3], list[Vec3], Rot9]:
    """Joint origins and z axes of frames 1..6 (index 0 = frame 1), and frame 6's rotation (9-tuple)."""
    poses = cached_frame_poses(q)
    return [p for _, p in poses[1:]], [(R[2], R[5], R[8]) for R, _ in poses[1:]], poses[6][0]


def tool_point(o6: Sequence[float], R6: Rot9, dist: float) -> Vec3:
    """Point at distance ``dist`` along the tool from the frame-6 origin ``o6`` with frame 6's
    rotation ``R6`` (row-major 9-tuple) (eqs. 4-5)."""
    ux, uy, uz = TOOL_DIR6
    lx, ly, lz = TOOL_A_M + dist * ux, dist * uy, dist * uz
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R6
    return (
        o6[0] + r00 * lx + r01 * ly + r02 * lz,
        o6[1] + r10 * lx + r11 * ly + r12 * lz,
        o6[2] + r20 * lx + r21 * ly + r22 * lz,
    )


def _task(q: Sequence[float], tool_length: float, dc: float) -> tuple[Vec3, Vec3, list[Vec3], list[Vec3]]:
    """(tip, constrained point, origins, zaxes) for scalar q."""
    origins, zaxes, R6 = joint_axes(q)
    o6 = origins[5]
    return tool_point(o6, R6, tool_length), tool_point(o6, R6, dc), origins, zaxes


def task_jacobian_rows(
    tip: Sequence[float], cpt: Sequence[float], origins: Sequence[Vec3], zaxes: Sequence[Vec3]
) -> list[list[float]]:
    """6x6 Jacobian d[tip, cpt]/dq as a list of 6 rows (eq. 9): dp/dq_i = z_i x (p - o_i),
    from the joint origins and axes of :func:`joint_axes`."""
    rows = [[0.0] * 6 for _ in range(6)]
    for i in range(6):
        zx, zy, zz = zaxes[i]
        ox, oy, oz = origins[i]
        dx, dy, dz = tip[0] - ox, tip[1] - oy, tip[2] - oz
        rows[0][i] = zy * dz - zz * dy
        rows[1][i] = zz * dx - zx * dz
        rows[2][i] = zx * dy - zy * dx
        dx, dy, dz = cpt[0] - ox, cpt[1] - oy, cpt[2] - oz
        rows[3][i] = zy * dz - zz * dy
        rows[4][i] = zz * dx - zx * dz
        rows[5][i] = zx * dy - zy * dx
    return rows


# ---------------------------------------------------------------------- reach (the elbow)
# The MDH table has no shoulder offset (a_0 = a_1 = 0): joint 2's axis meets the base axis at the
# shoulder, and the wrist centre (frames 4 and 5, where joints 4-6 meet) lies in the arm's plane.
# The shoulder-to-wrist distance is then the law of cosines of the upper arm (a_2) and the
# forearm (a_3 and d_4 of the table) about the elbow.

#: The shoulder: where joint 2's axis meets the base axis (base frame, m).
SHOULDER_M: Vec3 = (0.0, 0.0, MDH[0].d_m)
_UPPER_ARM_M: float = MDH[2].a_m
_FOREARM_M: float = math.hypot(MDH[3].a_m, MDH[3].d_m)
#: The longest shoulder-to-wrist distance (m): the arm stretched, the elbow singularity. There the
#: task Jacobian loses the radial direction, and a tip that must come back inward cannot (its
#: first-order motion is zero), so the teleoperation keeps the elbow a margin from it
#: (``twin.teleop.ELBOW_MARGIN_RAD``).
WRIST_REACH_MAX_M: float = _UPPER_ARM_M + _FOREARM_M
#: Joint 3's angle at the stretch (rad): the forearm's direction offset by the elbow's link angle.
ELBOW_STRETCH_Q3_RAD: float = -0.5 * math.pi + math.atan2(MDH[3].a_m, MDH[3].d_m)


def wrist_centre(q: Sequence[float]) -> Vec3:
    """The wrist centre of ``q`` (base frame, m): the common origin of frames 4 and 5."""
    return cached_frame_poses(q)[4][1]


def wrist_reach_m(q: Sequence[float]) -> float:
    """The shoulder-to-wrist distance of ``q`` (m); at most :data:`WRIST_REACH_MAX_M`."""
    return math.dist(wrist_centre(q), SHOULDER_M)


def wrist_reach_limit_m(elbow_margin_rad: float) -> float:
    """The shoulder-to-wrist distance (m) with the elbow bent ``elbow_margin_rad`` from the stretch
    (``|q3 - ELBOW_STRETCH_Q3_RAD|``): the law of cosines of the upper arm and the forearm."""
    m = float(elbow_margin_rad)
    if not (math.isfinite(m) and 0.0 <= m <= math.pi):
        raise ValueError(f"elbow_margin_rad must be in [0, pi], got {elbow_margin_rad}")
    a, b = _UPPER_ARM_M, _FOREARM_M
    return math.sqrt(a * a + b * b + 2.0 * a * b * math.cos(m))


def _as_q(q: npt.ArrayLike, name: str = "q") -> list[float]:
    # the loops' own joint vectors (float64 arrays, wire tuples) without numpy's checks (microseconds each)
    fast: list[float] | None = None
    if type(q) is np.ndarray and q.dtype == np.float64 and q.shape == (N_JOINTS,):
        fast = q.tolist()
    elif isinstance(q, tuple) and len(q) == N_JOINTS:
        fast = list(q)
    if fast is not None:
        isfinite = math.isfinite
        if all(type(v) is float and isfinite(v) for v in fast):
            return fast
    arr = np.asarray(q, dtype=float)
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} must have shape ({N_JOINTS},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    out: list[float] = arr.tolist()
    return out


class Meca500:
    """The Meca500 R3 with a rigid straight tool of ``tool_length`` metres.

    All positions are in the robot base frame (origin at the centre of the
    base), metres; joint angles in radians.
    """

    def __init__(self, tool_length: float = DEFAULT_TOOL_LENGTH_M) -> None:
        tool_length = float(tool_length)
        if not math.isfinite(tool_length) or tool_length <= 0.0:
            raise ValueError(f"tool_length must be a positive finite length in metres, got {tool_length}")
        self.tool_length = tool_length
        self._tool_transform = mdh_matrix(TOOL_ALPHA_RAD, TOOL_A_M, 0.0, -tool_length)

    def __repr__(self) -> str:
        return f"Meca500(tool_length={self.tool_length!r})"

    # ------------------------------------------------------------------ FK

    def frames(self, q: npt.ArrayLike) -> list[FloatArray]:
        """4x4 transforms of the base (identity), frames 1..6 (:func:`frame_poses`) and the
        tool-tip frame (frame 6 times the tool row of the MDH table)."""
        out: list[FloatArray] = []
        for R, o in frame_poses(_as_q(q)):
            T = np.empty((4, 4))
            T[:3, :3] = np.array(R).reshape(3, 3)
            T[:3, 3] = o
            T[3] = (0.0, 0.0, 0.0, 1.0)
            out.append(T)
        out.append(out[-1] @ self._tool_transform)
        return out

    def flange(self, q: npt.ArrayLike) -> FloatArray:
        """4x4 transform of frame 6 (the flange) in the base frame."""
        origins, _, R6 = joint_axes(_as_q(q))
        T = np.eye(4)
        T[:3, :3] = np.array(R6).reshape(3, 3)
        T[:3, 3] = origins[5]
        return T

    def point_on_tool(self, q: npt.ArrayLike, d: float) -> FloatArray:
        """The point at distance ``d`` (m) along the tool from the frame-6 origin (eqs. 4-5)."""
        origins, _, R6 = joint_axes(_as_q(q))
        return np.array(tool_point(origins[5], R6, float(d)))

    def tip(self, q: npt.ArrayLike) -> FloatArray:
        """The tool tip (d = tool length)."""
        return self.point_on_tool(q, self.tool_length)

    def tip_xyz(self, q: npt.ArrayLike) -> Vec3:
        """:meth:`tip` as a tuple of three floats (no array: the loops' per-tick reports)."""
        poses = cached_frame_poses(_as_q(q))
        R6, o6 = poses[6]
        return tool_point(o6, R6, self.tool_length)

    def tool_axis(self, q: npt.ArrayLike) -> FloatArray:
        """Unit vector along the tool, from the frame-6 origin toward the tip."""
        _, _, R6 = joint_axes(_as_q(q))
        axis: FloatArray = np.array(R6).reshape(3, 3) @ np.array(TOOL_DIR6)
        return axis

    def task(self, q: npt.ArrayLike, dc: float) -> FloatArray:
        """x = [tip, point_on_tool(dc)] (6,) (eqs. 2-3)."""
        tip, cpt, _, _ = _task(_as_q(q), self.tool_length, float(dc))
        return np.array(tip + cpt)

    def task_jacobian(self, q: npt.ArrayLike, dc: float) -> FloatArray:
        """Analytic 6x6 Jacobian d[tip, point_on_tool(dc)]/dq (eq. 9)."""
        tip, cpt, origins, zaxes = _task(_as_q(q), self.tool_length, float(dc))
        return np.array(task_jacobian_rows(tip, cpt, origins, zaxes))
