"""RCM-constrained inverse kinematics (paper section 2.2, eqs. 9-18).

The task is the 6-vector ``x = [tip, c]`` where ``c`` is a point on the tool
at distance ``dc`` from the frame-6 origin. In phase 3 of the procedure
(section 4.4) ``c`` is held at the fixed entry point (remote centre of
motion) and ``dc = L - |tip - rcm|`` follows from the insertion depth; in
phase 1 ``c`` sits just above the tip so that the tool stays vertical.

The loop is the damped pseudo-inverse proportional controller of eqs. 16-18
run in the arctangent-saturated joint space of eqs. 10-14::

    Jc   = J(theta) diag(d theta / d ups)          (eqs. 12-14)
    Jdag = Jc^T (Jc Jc^T + mu I)^-1                (eq. 16)
    ups <- ups + k Jdag e,  e = x_d - x            (eqs. 17-18)

so every iterate, and the returned ``q``, lies strictly inside the joint
limits. One addition to the paper makes cold solves robust: the task error
fed to the step is clamped to ``max_task_step_m`` per iteration, because a
full Newton step from far away drives joints into the flat part of the
arctangent where the solver stalls.

A cold solve (no useful warm start, e.g. from q = 0) can end in a local
minimum of the task error or stall where the arctangent is flat:
:meth:`RcmSolver.solve_cold` then restarts the same loop from a small fixed
set of seed configurations spread over the joint space (a Halton set inside
the limits, :func:`seed_configurations`), nearest first by the forward
kinematics of eqs. 1-5, and returns the first solve that converges.
:meth:`RcmSolver.solve`, the teleoperation's warm-started call, never
restarts: a jump to another branch of the arm is the caller's decision.

Two implementations of the same loop: the compiled kernel ``ik._ckernel``
(ik/_ckernel.c, a line-by-line transcription that rounds like the Python,
built by setup.py when a C compiler exists) and the scalar-Python reference
``RcmSolver._run_python`` (no numpy: for 6x6 problems numpy's per-call
overhead dominates). ``RcmSolver(backend="auto")`` uses the kernel when it is
built (:func:`ckernel` returns it, else None), unless the environment variable
``PCNL_IK_PURE_PYTHON=1`` (:data:`PURE_PYTHON_ENV`) forces the Python loop;
``backend="c"`` / ``"python"`` choose explicitly, whatever the environment.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from .dls import dls_step, posture_step
from .kinematics import (
    TOOL_DIR6,
    FloatArray,
    Meca500,
    PointLike,
    Rot9,
    Vec3,
    joint_axes,
    task_jacobian_rows,
    tool_point,
)
from .params import DEFAULT_LIMITS, MDH, N_JOINTS, TOOL_A_M, JointLimits
from .reparam import UPS_MAX, clamp_inside, joint_to_ups

if TYPE_CHECKING:
    from ._ckernel import Kernel

_compiled_kernel: ModuleType | None
try:
    from . import _ckernel as _compiled_kernel
except ImportError:  # not built (no C compiler at install time): the Python loop is used
    _compiled_kernel = None

#: Setting this environment variable to 1 makes ``backend="auto"`` use the pure-Python loop.
PURE_PYTHON_ENV = "PCNL_IK_PURE_PYTHON"
BACKENDS = ("auto", "c", "python")
_frombuffer = np.frombuffer


def ckernel() -> ModuleType | None:
    """The compiled kernel module ``ik._ckernel``, or None when it is not built.

    :class:`RcmSolver` asks this when it picks its backend, so replacing it (e.g. with
    ``lambda: None`` in a test) plays a machine without the kernel."""
    return _compiled_kernel


@dataclass(frozen=True)
class IkResult:
    """Outcome of one solve. Errors in metres; ``q`` is always strictly inside the limits."""

    q: FloatArray
    converged: bool
    iterations: int
    tip_error: float
    rcm_error: float

    def __post_init__(self) -> None:
        self.q.setflags(write=False)


def _new_result(q: FloatArray, converged: bool, iterations: int, tip_error: float, rcm_error: float) -> IkResult:
    """The same IkResult as ``IkResult(...)`` at half the cost (the kernel path's hot spot).

    ``q`` must already be read-only (the kernel path's arrays view immutable bytes)."""
    r = _object_new(IkResult)
    d = r.__dict__
    d["q"] = q
    d["converged"] = converged
    d["iterations"] = iterations
    d["tip_error"] = tip_error
    d["rcm_error"] = rcm_error
    return r


_object_new = object.__new__


def _floats(value: Iterable[float], n: int, name: str, what: str) -> list[float]:
    """``value`` as a list of ``n`` finite floats, or ValueError naming ``name``."""
    if type(value) is np.ndarray and value.dtype.kind == "f":
        if value.shape != (n,):
            raise ValueError(f"{name} must be {what} of shape ({n},), got shape {value.shape}")
        out: list[float] = value.tolist()
        s = 0.0
        for v in out:
            s += v * 0.0  # 0.0 for finite v, nan for inf or nan
        if s == 0.0:
            return out
    else:
        try:
            out = [float(v) for v in value]
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be {what} of {n} numbers, got {value!r}") from None
        if len(out) != n:
            raise ValueError(f"{name} must be {what} of shape ({n},), got {len(out)} values")
    isfinite = math.isfinite
    for v in out:
        if not isfinite(v):
            raise ValueError(f"{name} must be finite, got {out}")
    return out


def _vec3(value: Iterable[float], name: str) -> list[float]:
    return _floats(value, 3, name, "a 3-vector in metres")


def _vec6(value: Iterable[float], name: str) -> list[float]:
    return _floats(value, N_JOINTS, name, "joint angles in rad")


def point_to_segment_distance(p: PointLike, a: PointLike, b: PointLike) -> float:
    """Distance from point p to segment ab (3-sequences of floats), metres.

    Scalar ``math`` on purpose: the safety gate calls it many times per check, where numpy's
    per-call overhead would cost more than the arithmetic."""
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    apx, apy, apz = p[0] - a[0], p[1] - a[1], p[2] - a[2]
    den = abx * abx + aby * aby + abz * abz
    t = 0.0 if den == 0.0 else (apx * abx + apy * aby + apz * abz) / den
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    dx, dy, dz = apx - t * abx, apy - t * aby, apz - t * abz
    return math.sqrt(dx * dx + dy * dy + dz * dz)


#: How many seed configurations :meth:`RcmSolver.solve_cold` may restart from.
COLD_SEEDS = 16
_HALTON_BASES = (2, 3, 5, 7, 11, 13)


def _radical_inverse(i: int, base: int) -> float:
    """The i-th (i >= 1) element of the van der Corput sequence in ``base``, in (0, 1)."""
    f, r = 1.0, 0.0
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def seed_configurations(limits: JointLimits, n: int = COLD_SEEDS, inset: float = 0.1) -> list[list[float]]:
    """``n`` joint configurations spread over the limits: the Halton points 1..n (bases 2..13, one
    per joint) mapped into ``[lower + inset range, upper - inset range]`` of each joint. Fixed (no
    random state), so a cold solve is reproducible."""
    if not 0.0 <= inset < 0.5:
        raise ValueError(f"inset must be within [0, 0.5), got {inset}")
    out = []
    for i in range(1, int(n) + 1):
        q = []
        for j in range(N_JOINTS):
            lo, hi = limits.lower[j], limits.upper[j]
            q.append(lo + (inset + (1.0 - 2.0 * inset) * _radical_inverse(i, _HALTON_BASES[j])) * (hi - lo))
        out.append(q)
    return out


class RcmSolver:
    """Damped pseudo-inverse IK in the saturated joint space (eqs. 10-18).

    Parameters: ``k`` proportional gain (eq. 18), ``mu`` damping (eq. 16),
    ``tol_m`` convergence tolerance on both task points, ``max_iterations``,
    ``max_task_step_m`` the per-iteration clamp of the task error (cold-solve
    robustness), ``free_height_m`` the constrained point's height above the
    tip in phase 1. ``backend``: ``"auto"`` (the C kernel if it is built and
    ``PCNL_IK_PURE_PYTHON`` is not 1, else Python), ``"c"`` (ImportError if
    the kernel is not built) or ``"python"``; ``self.backend`` is the one in use.

    ``posture_q`` (rad, optional): a rest posture. The first iteration of each solve then
    adds :func:`ik.dls.posture_step`, a pull toward it projected out of the task (gain
    ``posture_gain``, at most ``posture_step_max`` in the saturated coordinates: once a solve,
    so that a tick's share of it does not grow with the iterations it takes). Not in the
    paper: it keeps the one joint direction the two task points leave free (the tool's roll)
    from drifting when the tip goes round closed paths (the wrist wound up until the solution
    flipped to another arm configuration). None: eqs. 10-18 alone.
    """

    def __init__(
        self,
        robot: Meca500 | None = None,
        limits: JointLimits = DEFAULT_LIMITS,
        *,
        k: float = 1.0,
        mu: float = 1e-6,
        tol_m: float = 1e-7,
        max_iterations: int = 200,
        max_task_step_m: float = 0.05,
        free_height_m: float = 0.02,
        backend: str = "auto",
        posture_q: Iterable[float] | None = None,
        posture_gain: float = 0.002,
        posture_step_max: float = 1e-4,
    ) -> None:
        self.robot = robot if robot is not None else Meca500()
        if not isinstance(limits, JointLimits):
            raise ValueError(f"limits must be a JointLimits, got {type(limits).__name__}")
        for name, v in (
            ("k", k),
            ("mu", mu),
            ("tol_m", tol_m),
            ("max_task_step_m", max_task_step_m),
            ("free_height_m", free_height_m),
            ("posture_gain", posture_gain),
            ("posture_step_max", posture_step_max),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if free_height_m >= self.robot.tool_length:
            raise ValueError(
                f"free_height_m ({free_height_m}) must be shorter than the tool ({self.robot.tool_length} m)"
            )
        if int(max_iterations) < 1:
            raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
        self.limits = limits
        self.k = float(k)
        self.mu = float(mu)
        self.tol_m = float(tol_m)
        self.max_iterations = int(max_iterations)
        self.max_task_step_m = float(max_task_step_m)
        self.free_height_m = float(free_height_m)
        self._lo = list(limits.lower)
        self._hi = list(limits.upper)
        self._half_range = [(hi - lo) / math.pi for lo, hi in zip(self._lo, self._hi, strict=True)]
        self._mid = [0.5 * (hi + lo) for lo, hi in zip(self._lo, self._hi, strict=True)]
        self.posture_gain = float(posture_gain)
        self.posture_step_max = float(posture_step_max)
        self._ups_rest: list[float] | None = None
        if posture_q is not None:
            rest = _vec6(posture_q, "posture_q")
            self._ups_rest = [
                joint_to_ups(clamp_inside(rest[i], self._lo[i], self._hi[i]), self._lo[i], self._hi[i])
                for i in range(6)
            ]
        # (q array, q list, ups) of the last answer: the warm start of eq. 11 without a tan/atan round trip.
        self._warm: tuple[FloatArray, list[float], list[float] | tuple[float, ...]] | None = None
        # (q, frame-6 origin, R6, tip) of each seed configuration, built on the first cold restart
        self._seed_fk: list[tuple[list[float], Vec3, Rot9, Vec3]] | None = None
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        kernel_module = ckernel()
        if backend == "auto":
            backend = "python" if kernel_module is None or os.environ.get(PURE_PYTHON_ENV, "") == "1" else "c"
        if backend == "c" and kernel_module is None:
            raise ImportError(
                "backend='c' needs the compiled ik._ckernel, which is not built (pip install -e . with a C compiler)"
            )
        self.backend = backend
        self._kernel: Kernel | None = None
        if backend == "c" and kernel_module is not None:  # (not None: checked above)
            self._kernel = kernel_module.Kernel(
                alpha=[r.alpha_rad for r in MDH],
                a=[r.a_m for r in MDH],
                d=[r.d_m for r in MDH],
                offset=[r.theta_offset_rad for r in MDH],
                tool_dir=TOOL_DIR6,
                tool_a=TOOL_A_M,
                half_range=self._half_range,
                mid=self._mid,
                ups_max=UPS_MAX,
            )

    # ------------------------------------------------------------------ public

    def solve(
        self,
        tip_target: Iterable[float],
        rcm_point: Iterable[float],
        q0: Iterable[float],
        max_iterations: int | None = None,
    ) -> IkResult:
        """Phase 3: the shaft passes through ``rcm_point`` while the tip goes to ``tip_target``.

        ``dc = L - |tip_target - rcm_point|``. An insertion deeper than the
        tool cannot be reached: the best effort is returned with
        ``converged=False``.
        """
        tip = _vec3(tip_target, "tip_target")
        rcm = _vec3(rcm_point, "rcm_point")
        warm = self._warm
        q = warm[1] if warm is not None and q0 is warm[0] else _vec6(q0, "q0")  # our last q is read-only and valid
        depth = math.dist(tip, rcm)  # insertion depth l; dc = L - l
        L = self.robot.tool_length
        feasible = depth <= L
        dc = max(0.0, L - depth)
        return self._run(tip, rcm, dc, q, max_iterations, feasible)

    def solve_cold(
        self,
        tip_target: Iterable[float],
        rcm_point: Iterable[float],
        q0: Iterable[float] | None = None,
        max_iterations: int | None = None,
        max_restarts: int = COLD_SEEDS,
    ) -> IkResult:
        """Phase 3 like :meth:`solve`, for a target with no useful warm start: the loop of eqs.
        10-18 from ``q0`` (default q = 0); if that does not converge, from up to ``max_restarts``
        of :func:`seed_configurations`, the seeds whose tip and constrained point (FK, eqs. 1-5,
        at this target's ``dc``) lie nearest the target first. Returns the first converged solve,
        else the attempt with the smallest task error (``converged=False``); an unreachable target
        therefore costs ``1 + max_restarts`` full solves. ``iterations`` counts every attempt's."""
        tip = _vec3(tip_target, "tip_target")
        rcm = _vec3(rcm_point, "rcm_point")
        q = [0.0] * N_JOINTS if q0 is None else _vec6(q0, "q0")
        depth = math.dist(tip, rcm)
        L = self.robot.tool_length
        feasible = depth <= L
        dc = max(0.0, L - depth)
        r = self._run(tip, rcm, dc, q, max_iterations, feasible)
        if r.converged or not feasible or max_restarts <= 0:
            return r
        best, total = r, r.iterations
        for seed in self._seeds_nearest(tip, rcm, dc)[: int(max_restarts)]:
            r = self._run(tip, rcm, dc, seed, max_iterations, feasible)
            total += r.iterations
            if r.converged:
                best = r
                break
            if r.tip_error**2 + r.rcm_error**2 < best.tip_error**2 + best.rcm_error**2:
                best = r
        return _new_result(best.q, best.converged, total, best.tip_error, best.rcm_error)

    def _seeds_nearest(self, tip: list[float], c_d: list[float], dc: float) -> list[list[float]]:
        """The seed configurations ordered by |tip(seed) - tip| + |c(seed) - c_d| (eqs. 1-5)."""
        if self._seed_fk is None:
            table = []
            for q in seed_configurations(self.limits):
                origins, _, R6 = joint_axes(q)
                table.append((q, origins[5], R6, tool_point(origins[5], R6, self.robot.tool_length)))
            self._seed_fk = table
        scored = []
        for q, o6, R6, tip_s in self._seed_fk:
            c_s = tool_point(o6, R6, dc)
            scored.append((math.dist(tip_s, tip) + math.dist(c_s, c_d), q))
        scored.sort(key=lambda x: x[0])
        return [q for _, q in scored]

    def solve_free(
        self, tip_target: Iterable[float], q0: Iterable[float], max_iterations: int | None = None
    ) -> IkResult:
        """Phase 1: the tool is kept vertical (tip down), the constrained point
        ``free_height_m`` above the tip."""
        tip = _vec3(tip_target, "tip_target")
        warm = self._warm
        q = warm[1] if warm is not None and q0 is warm[0] else _vec6(q0, "q0")
        c = (tip[0], tip[1], tip[2] + self.free_height_m)
        return self._run(tip, c, self.robot.tool_length - self.free_height_m, q, max_iterations, True)

    # ------------------------------------------------------------------ loop

    def _run(
        self,
        tip_d: list[float],
        c_d: list[float] | Vec3,
        dc: float,
        q0: list[float],
        max_iterations: int | None,
        feasible: bool,
    ) -> IkResult:
        if self._kernel is None:
            return self._run_python(tip_d, c_d, dc, q0, max_iterations, feasible)
        cached = self._warm
        if cached is not None and cached[1] == q0:
            ups, q = cached[2], q0  # warm start from our own last answer
        else:
            lo, hi = self._lo, self._hi
            ups = [joint_to_ups(clamp_inside(q0[i], lo[i], hi[i]), lo[i], hi[i]) for i in range(6)]
            q = None  # the kernel applies eq. 11
        n_max = self.max_iterations if max_iterations is None else int(max_iterations)
        qb, ups_best, converged, it, tip_err, rcm_err = self._kernel.run(
            tip_d,
            c_d,
            dc,
            self.robot.tool_length,
            ups,
            q,
            self.k,
            self.mu,
            self.tol_m,
            self.max_task_step_m,
            n_max,
            self._ups_rest,
            self.posture_gain,
            self.posture_step_max,
        )
        q_arr = _frombuffer(qb)  # read-only: a view of immutable bytes
        self._warm = (q_arr, q_arr.tolist(), ups_best)
        return _new_result(q_arr, converged and feasible, it, tip_err, rcm_err)

    def _run_python(
        self,
        tip_d: list[float],
        c_d: list[float] | Vec3,
        dc: float,
        q0: list[float],
        max_iterations: int | None,
        feasible: bool,
    ) -> IkResult:
        """The reference loop (eqs. 10-18) that ik/_ckernel.c transcribes."""
        lo, hi, hr, mid = self._lo, self._hi, self._half_range, self._mid
        L = self.robot.tool_length
        atan = math.atan
        cached = self._warm
        if cached is not None and cached[1] == q0:
            # Warm start from our own last answer: reuse its ups exactly (no tan/atan round trip).
            ups = cached[2]
            q = q0
        else:
            ups = [joint_to_ups(clamp_inside(q0[i], lo[i], hi[i]), lo[i], hi[i]) for i in range(6)]
            q = [hr[i] * atan(ups[i]) + mid[i] for i in range(6)]
        k, mu, tol2 = self.k, self.mu, self.tol_m * self.tol_m
        ups_rest, k0, cap = self._ups_rest, self.posture_gain, self.posture_step_max
        emax = self.max_task_step_m
        n_max = self.max_iterations if max_iterations is None else int(max_iterations)
        best = None
        converged = False
        it = 0
        while True:
            origins, zaxes, R6 = joint_axes(q)
            tip = tool_point(origins[5], R6, L)
            cpt = tool_point(origins[5], R6, dc)
            e = [
                tip_d[0] - tip[0],
                tip_d[1] - tip[1],
                tip_d[2] - tip[2],
                c_d[0] - cpt[0],
                c_d[1] - cpt[1],
                c_d[2] - cpt[2],
            ]
            et2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
            ec2 = e[3] * e[3] + e[4] * e[4] + e[5] * e[5]
            score = et2 + ec2
            if best is None or score < best[0]:
                best = (score, q, tip, origins[5], ups)
            if et2 < tol2 and ec2 < tol2:
                converged = True
                break
            if it >= n_max:
                break
            it += 1
            en = math.sqrt(score)
            if en > emax:
                s = emax / en
                e = [v * s for v in e]
            J = task_jacobian_rows(tip, cpt, origins, zaxes)
            dd = [hr[i] / (1.0 + ups[i] * ups[i]) for i in range(6)]  # eq. 14
            du = dls_step(J, dd, e, mu, k)  # eqs. 12-18
            if ups_rest is not None and it == 1:  # the posture term, once a solve (see the class docstring)
                pn = posture_step(J, dd, mu, [ups[i] - ups_rest[i] for i in range(6)], k0, cap)
                du = tuple(du[i] + pn[i] for i in range(6))
            new_ups = []
            for i in range(6):
                u = ups[i] + du[i]
                if u > UPS_MAX:
                    u = UPS_MAX
                elif u < -UPS_MAX:
                    u = -UPS_MAX
                elif u != u:  # NaN guard: keep the previous iterate
                    u = ups[i]
                new_ups.append(u)
            ups = new_ups
            q = [hr[i] * atan(ups[i]) + mid[i] for i in range(6)]
        _, q_best, tip, flange, ups_best = best  # the best iterate seen (the last one when converged)
        q_arr = _frombuffer(np.array(q_best, dtype=float).tobytes())  # read-only for good, like the kernel path's
        self._warm = (q_arr, q_arr.tolist(), ups_best)
        tip_err = math.dist(tip, tip_d)
        rcm_err = point_to_segment_distance(c_d, flange, tip)
        return IkResult(q_arr, bool(converged and feasible), it, tip_err, rcm_err)
