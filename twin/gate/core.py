"""The safety gate's engine, :class:`SafetyGate`. What it checks, the swept-motion bound and
its known limits are described in the package docstring (``twin/gate/__init__.py``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, cast

import fcl
import numpy as np
import numpy.typing as npt
import trimesh

from ik import point_to_segment_distance
from ik.params import JOINT_SPEED_LIMITS_RAD_S, N_JOINTS

from .. import robot_geometry as rg
from ..meshtools import fcl_bvh
from .geometry import (
    CollarCheck,
    CollarTube,
    SurfaceCrossing,
    SurfaceSet,
    estimate_thickness_m,
    prepared_mesh,
    segment_aabb_gap,
    segment_segment_distance,
    sphere_aabb_gap,
)
from .kin import LINK_SPANS_M, KinCache, compose
from .parts import Placement, RobotPart, StaticObstacle, axis_capsule_radius, inflated_geometry, rotation_rows
from .types import BadInput, ConfigurationCheck, GateConfig, GateConfigError, LimitResult, Reason, Verdict

if TYPE_CHECKING:
    from ..scene import Scene

_TISSUE, _KIDNEY, _CS = 0, 1, 2
#: The exact separation bounds hand a pair to fcl unless they prove it more than this apart, so
#: that a pair fcl's own tolerances (GJK, 1e-6) might still call touching is always asked of fcl.
_SKIP_SLACK_M = 1e-6
_SURFACE_NAMES = ("tissue block", "kidney", "collecting system")


class SafetyGate:
    """Checks joint-space steps of the Meca500 against the scene; see the package docstring."""

    def __init__(self, scene: Scene, config: GateConfig | None = None, *, reference: bool = False) -> None:
        self.config = cfg = config or GateConfig()
        #: True: none of the exact shortcuts (the solid separation bounds, the per-structure no-go
        #: boxes, the robot-contact certificate of _robot_contacts) is taken: the slower gate the
        #: differential tests and the benchmark compare this one with (same verdicts, reasons and
        #: sentences: unit_tests/test_gate_differential.py).
        self.reference = bool(reference)
        self.scene = scene
        self.limits = scene.limits
        self._lo = tuple(float(v) for v in scene.limits.lower)
        self._hi = tuple(float(v) for v in scene.limits.upper)
        self._vmax = tuple(float(v) for v in JOINT_SPEED_LIMITS_RAD_S)
        self.tool_length_m = L = float(scene.tool_length_m)
        self.tool_radius_m = r = float(scene.tool_diameter_m) / 2.0
        port = scene.port
        self._port_c = tuple(float(v) for v in port.center_m)
        self._port_ax = tuple(float(v) for v in port.axis)
        self._port_free_r = float(port.radius_m) - r
        self._port_len = float(port.length_m)
        if self._port_free_r <= 0:
            raise GateConfigError(f"the port's inner radius {port.radius_m} m leaves no room for a {2 * r} m shaft")

        # Robot shapes.
        holder, shaft = rg.tool_shapes(L, 2 * r)
        self._parts: list[RobotPart] = []
        for s in rg.LINK_SHAPES + (holder,):
            self._parts.append(RobotPart(s, cfg.link_margin_m, cfg.self_margin_m / 2.0))
        self._shaft = RobotPart(shaft, cfg.link_margin_m, cfg.self_margin_m / 2.0)
        self._parts_all = self._parts + [self._shaft]
        # Two-level broad phase: one bounding sphere per link (all its shapes, with margins),
        # then per shape. The shaft is handled as a segment (its sphere would be 75 mm wide).
        self._link_parts = [[p for p in self._parts if p.link == j] for j in range(7)]
        self._link_c, self._link_r = [], []
        for j in range(7):
            ps = self._link_parts[j]
            c = np.mean([p.local_p for p in ps], axis=0) if ps else np.zeros(3)
            rad = max(
                (float(np.linalg.norm(np.array(p.local_p) - c)) + max(p.r_env, p.r_self) for p in ps), default=0.0
            )
            self._link_c.append(tuple(c.tolist()))
            self._link_r.append(rad)
        self._link_pairs = [
            (a, b)
            for a in range(7)
            for b in range(a + 1, 7)
            if (a, b) not in rg.ADJACENT_PAIRS and self._link_parts[a] and self._link_parts[b]
        ]
        # The shaft against every link but its own (the forearm and wrist included: a 150 mm
        # shaft can swing into them, unlike the flange-mounted holder).
        self._shaft_links = [j for j in range(6) if self._link_parts[j]]
        # Shaft objects for the no-go and clearance queries (cylinder, own geometry each).
        self._shaft_nogo = fcl.CollisionObject(inflated_geometry(shaft, cfg.nogo_margin_m), fcl.Transform())
        # The early-out shaft must contain the no-go shaft, whatever the two settings are.
        self._horizon_m = max(cfg.clearance_horizon_m, cfg.nogo_margin_m)
        self._shaft_horizon = fcl.CollisionObject(inflated_geometry(shaft, self._horizon_m), fcl.Transform())
        self._horizon_reach_m = axis_capsule_radius(shaft, self._horizon_m)
        self._shaft_exact = fcl.CollisionObject(inflated_geometry(shaft, 0.0), fcl.Transform())
        self._shaft_exact_tissue = fcl.CollisionObject(inflated_geometry(shaft, 0.0), fcl.Transform())

        # Static world.
        tissue = prepared_mesh(scene.tissue.mesh, "tissue")
        kidney = prepared_mesh(scene.kidney.mesh, "kidney")
        cs = prepared_mesh(scene.collecting_system.mesh, "collecting_system")
        self._table = StaticObstacle("table", prepared_mesh(scene.table.mesh, "table"))
        self._phantom = [
            StaticObstacle("tissue block", tissue),
            StaticObstacle("port collar", prepared_mesh(scene.port_mesh.mesh, "port")),
        ]
        self._tissue = self._phantom[0]
        # The collar as an exact tube around the port axis, for the shaft (the links meet its
        # mesh above, with their margin).
        self._collar_tube = CollarTube.from_mesh(scene.port_mesh.mesh, port.center_m, port.axis, port.radius_m)
        self._collar = CollarCheck(self._collar_tube, L, r)
        self._phantom_lo = tuple(min(st.lo[k] for st in self._phantom) for k in range(3))
        self._phantom_hi = tuple(max(st.hi[k] for st in self._phantom) for k in range(3))
        self._nogo = [StaticObstacle(name, prepared_mesh(m.mesh, name)) for name, m in scene.nogo.items()]
        if self._nogo:
            # a list of meshes concatenates into one mesh
            allm = cast(
                trimesh.Trimesh, trimesh.util.concatenate([prepared_mesh(m.mesh, n) for n, m in scene.nogo.items()])
            )
            self._nogo_all = fcl.CollisionObject(fcl_bvh(allm), fcl.Transform())
            lo = np.min([n.lo for n in self._nogo], axis=0)
            hi = np.max([n.hi for n in self._nogo], axis=0)
            self._nogo_lo, self._nogo_hi = tuple(lo.tolist()), tuple(hi.tolist())
        else:
            self._nogo_all = None
        self._surfaces = SurfaceSet([tissue, kidney, cs], list(_SURFACE_NAMES))
        self._surf_lo = tuple(float(v) for v in tissue.bounds[0])
        self._surf_hi = tuple(float(v) for v in tissue.bounds[1])

        # Sub-sampling step (see "Swept motion" in the package docstring).
        if cfg.min_structure_thickness_m is not None:
            t_min = float(cfg.min_structure_thickness_m)
        else:
            cands = [estimate_thickness_m(prepared_mesh(m.mesh, n)) for n, m in scene.nogo.items()]
            cands.append(float(np.min(np.asarray(scene.table.mesh.extents))))
            cands.append(self._collar_tube.thickness_m)
            t_min = min(cands)
        self.min_structure_thickness_m = t_min
        self.substep_m = (t_min / 2.0 + r) / 2.0
        self.reach_m = self._joint_reach()
        self._kin = KinCache(256)
        #: (q*, m*) of :meth:`_robot_contacts`: every robot pair proved more than m* apart at q*
        self._robot_cert: tuple[tuple[float, ...], float] | None = None
        self._req = fcl.CollisionRequest()
        self._req_contact = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)
        self._dreq = fcl.DistanceRequest()

    # ------------------------------------------------------------------ geometry setup

    def _joint_reach(self) -> tuple[float, ...]:
        """R_i: an upper bound on the distance of any robot point from joint i's axis."""
        ext = [0.0] * 7  # farthest shape point from each frame origin, per link
        for p in self._parts_all:
            ext[p.link] = max(ext[p.link], math.sqrt(sum(c * c for c in p.local_p)) + max(p.r_env, p.r_self))
        ext[6] = max(ext[6], self.tool_length_m + self.tool_radius_m + self.config.nogo_margin_m)
        reach = []
        for i in range(1, 7):  # joint i moves frames i..6; o_i is frame i's origin
            best = 0.0
            span = 0.0
            for j in range(i, 7):
                if j > i:
                    span += LINK_SPANS_M[j - 1]
                best = max(best, span + ext[j])
            reach.append(best)
        return tuple(reach)

    def substeps_for(self, q_from: Sequence[float], q_to: Sequence[float]) -> int:
        """Sub-samples the gate uses for this step (>= 1)."""
        D = sum(R * abs(b - a) for R, a, b in zip(self.reach_m, q_from, q_to, strict=True))
        return max(1, math.ceil(D / self.substep_m - 1e-12))

    # ------------------------------------------------------------------ public API

    def check(
        self,
        q_from: npt.ArrayLike,
        q_to: npt.ArrayLike,
        rcm_point: npt.ArrayLike | None = None,
        period_s: float | None = None,
    ) -> Verdict:
        """Judge the step q_from -> q_to (rad, 6 each); never raises."""
        t0 = time.perf_counter()
        try:
            a, b, rcm, period = self._parse(q_from, q_to, rcm_point, period_s)
        except BadInput as e:
            return Verdict(False, (Reason("BAD_INPUT", str(e)),), math.nan, None, time.perf_counter() - t0, 0)
        return self._check_closed(a, b, rcm, period, t0)

    def _check_closed(self, a, b, rcm, period, t0) -> Verdict:
        """:meth:`_check` of parsed input, failing closed."""
        try:
            return self._check(a, b, rcm, period, t0)
        except Exception as e:  # fail closed: any internal error rejects the command
            text = f"the gate failed internally and rejects the command: {type(e).__name__}: {e}"
            return Verdict(False, (Reason("INTERNAL_ERROR", text),), math.nan, None, time.perf_counter() - t0, 0)

    def check_pose(self, q: npt.ArrayLike, rcm_point: npt.ArrayLike | None = None) -> Verdict:
        """Judge a configuration on its own (a zero-length step): limits, collisions, port, rcm,
        angle, region. Used by the workspace evaluation."""
        return self.check(q, q, rcm_point)

    def limit(
        self,
        q_from: npt.ArrayLike,
        q_to: npt.ArrayLike,
        rcm_point: npt.ArrayLike | None = None,
        period_s: float | None = None,
        refine_iterations: int = 12,
    ) -> LimitResult:
        """The farthest point along q_from -> q_to up to which the whole motion is safe, and the
        full step's verdict. The returned point's own step verdict is re-checked (ok), else the
        loop holds at q_from. Never raises."""
        t0 = time.perf_counter()
        try:
            a, b, rcm, period = self._parse(q_from, q_to, rcm_point, period_s)
        except BadInput as e:  # what check() says, then the fallback
            full = Verdict(False, (Reason("BAD_INPUT", str(e)),), math.nan, None, time.perf_counter() - t0, 0)
            try:
                a = self._vec(q_from, N_JOINTS, "q_from")
            except BadInput:
                return LimitResult(None, 0.0, full, None)
            return LimitResult(np.array(a), 0.0, full, None)
        full = self._check_closed(a, b, rcm, period, t0)  # = check(q_from, q_to, rcm_point, period_s), parsed once
        if full.ok:
            return LimitResult(np.array(b), 1.0, full, full)
        try:
            s = self._farthest(a, b, rcm, period, refine_iterations)
            for _ in range(8):
                if s <= 0.0:
                    break
                qs = tuple(x + s * (y - x) for x, y in zip(a, b, strict=True))
                v = self.check(a, qs, rcm, period)
                if v.ok:
                    return LimitResult(np.array(qs), s, full, v)
                s *= 0.5
        except Exception:  # fail closed: hold
            pass
        return LimitResult(np.array(a), 0.0, full, None)

    # ------------------------------------------------------------------ parsing

    @staticmethod
    def _vec(v: object, n: int, name: str) -> tuple[float, ...]:
        if type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (n,):
            lst = v.tolist()
        else:
            try:
                raw = np.asarray(v)
                if raw.dtype.kind not in "iuf":
                    raise BadInput(f"{name} must be {n} real numbers, got {raw.dtype} values {v!r}")
                arr = raw.astype(float)
            except (TypeError, ValueError) as e:
                raise BadInput(f"{name} must be {n} numbers, got {v!r} ({e})") from None
            if arr.shape != (n,):
                raise BadInput(f"{name} must have shape ({n},), got shape {arr.shape}")
            lst = arr.tolist()
        isfinite = math.isfinite
        for x in lst:
            if not isfinite(x):
                raise BadInput(f"{name} must be finite, got {lst}")
        return tuple(lst)

    def _parse(
        self, q_from: object, q_to: object, rcm_point: object, period_s: float | None
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...] | None, float]:
        a = self._vec(q_from, N_JOINTS, "q_from")
        b = self._vec(q_to, N_JOINTS, "q_to")
        rcm = None if rcm_point is None else self._vec(rcm_point, 3, "rcm_point")
        if period_s is None:
            period = self.config.period_s
        else:
            try:
                period = float(period_s)
            except (TypeError, ValueError):
                raise BadInput(f"period_s must be a positive number of seconds, got {period_s!r}") from None
            if not (math.isfinite(period) and period > 0):
                raise BadInput(f"period_s must be a positive finite number of seconds, got {period_s!r}")
        return a, b, rcm, period

    # ------------------------------------------------------------------ the step

    def _speed_reasons(self, a, b, period) -> list[Reason]:
        out = []
        for i in range(N_JOINTS):
            step = abs(b[i] - a[i])
            allowed = self._vmax[i] * period
            if step > allowed * (1.0 + 1e-9) + 1e-15:
                out.append(
                    Reason(
                        "JOINT_SPEED",
                        f"joint {i + 1} would move {step:.6g} rad in {period:.6g} s "
                        f"({step / period:.4g} rad/s), over its limit of {self._vmax[i]:.4g} rad/s",
                    )
                )
        return out

    def _check(self, a, b, rcm, period, t0) -> Verdict:
        reasons = self._speed_reasons(a, b, period)
        n = self.substeps_for(a, b)
        if n > self.config.max_substeps:
            reasons.append(
                Reason(
                    "JOINT_SPEED",
                    f"the step needs {n} collision sub-samples, more than the gate checks in one call "
                    f"({self.config.max_substeps}); send shorter steps",
                )
            )
            return Verdict(False, tuple(reasons), math.nan, None, time.perf_counter() - t0, 0)
        clearance = self.config.clearance_horizon_m
        angle = None
        checked = 0
        seen = {x.code for x in reasons}
        for k in range(1, n + 1):
            s = k / n
            q = b if k == n else tuple(x + s * (y - x) for x, y in zip(a, b, strict=True))
            found = self._check_configuration(q, rcm)
            checked += 1
            clearance = min(clearance, found.clearance_m)
            if found.kidney_angle_deg is not None:
                angle = found.kidney_angle_deg if angle is None else min(angle, found.kidney_angle_deg)
            # Every distinct problem of the step is reported (first occurrence of each code).
            for x in found.reasons:
                if x.code not in seen:
                    seen.add(x.code)
                    reasons.append(Reason(x.code, f"{x.text} (at {s:.3f} of the step)") if n > 1 else x)
        return Verdict(not reasons, tuple(reasons), clearance, angle, time.perf_counter() - t0, checked)

    def _farthest(self, a, b, rcm, period, iterations) -> float:
        """Largest s in [0, 1] such that the motion a -> a + s (b - a) passes every state check."""
        s_max = 1.0
        for i in range(N_JOINTS):
            step = abs(b[i] - a[i])
            if step > 0:
                s_max = min(s_max, self._vmax[i] * period / step)
        if s_max <= 0:
            return 0.0
        end = tuple(x + s_max * (y - x) for x, y in zip(a, b, strict=True))
        n = min(self.substeps_for(a, end), self.config.max_substeps)
        lo = 0.0
        for k in range(1, n + 1):
            s = s_max * k / n
            q = tuple(x + s * (y - x) for x, y in zip(a, b, strict=True))
            if self._check_configuration(q, rcm).reasons:
                hi = s
                for _ in range(iterations):
                    mid = 0.5 * (lo + hi)
                    qm = tuple(x + mid * (y - x) for x, y in zip(a, b, strict=True))
                    if self._check_configuration(qm, rcm).reasons:
                        hi = mid
                    else:
                        lo = mid
                return lo
            lo = s
        return s_max

    # ------------------------------------------------------------------ one configuration

    def _check_configuration(self, q, rcm) -> ConfigurationCheck:
        """Checks 1-7 of the package docstring on one configuration, a sub-sample of a step (JOINT_SPEED,
        a property of the whole step, is judged in ``_check``)."""
        reasons: list[Reason] = []
        self._joint_limits(q, reasons)
        pose = Placement(self._kin.get(q), self._shaft, self.tool_length_m, self._link_c)
        self._robot_contacts(q, pose, reasons)
        self._port_collar_cut(pose, reasons)
        clearance = self._nogo_contacts(pose, reasons)
        angle = None
        crossings = self._surface_crossings(pose)
        if crossings is not None:
            self._port_entry(pose, crossings, reasons)
            angle = self._kidney_entry_angle(crossings, reasons)
            self._far_walls(crossings, reasons)
        if rcm is not None:
            self._rcm_drift(pose, rcm, reasons)
        return ConfigurationCheck(reasons, clearance, angle)

    def _robot_contacts(self, q, pose: Placement, reasons: list[Reason]) -> None:
        """Check 2 but the port collar: the robot's parts against the table, the phantom and each other.

        These depend on q alone, and each pair the broad phase dismisses is proved apart by a
        separation (a lower bound of the distance between the two inflated solids). When every pair
        at a configuration q* was dismissed so, the smallest such separation m* is kept with q*: at
        another q every robot point is within ``D = sum_i R_i |q_i - q*_i|`` of where it was (the bound
        of "Swept motion" in the package docstring), so two parts (or a part and a static obstacle)
        come at most 2 D closer, and when 2 D + 1 um < m* no pair can touch: the reference would find
        nothing (its fcl calls, if any, would all say apart), so nothing is checked. The reference
        gate (``reference=True``) never uses this certificate."""
        cert = self._robot_cert
        if cert is not None:
            qc, m = cert
            R = self.reach_m
            D = (
                R[0] * abs(q[0] - qc[0])
                + R[1] * abs(q[1] - qc[1])
                + R[2] * abs(q[2] - qc[2])
                + R[3] * abs(q[3] - qc[3])
                + R[4] * abs(q[4] - qc[4])
                + R[5] * abs(q[5] - qc[5])
            )
            if 2.0 * D + _SKIP_SLACK_M < m:
                return
        n = len(reasons)
        proved = self._table_contacts(pose, reasons)
        proved = min(proved, self._phantom_contacts(pose, reasons))
        proved = min(proved, self._self_contacts(pose, reasons))
        if not self.reference and len(reasons) == n and proved > _SKIP_SLACK_M:
            self._robot_cert = (q, proved)

    def _joint_limits(self, q, reasons: list[Reason]) -> None:
        """Check 1: JOINT_LIMIT."""
        lo, hi = self._lo, self._hi
        for i in range(N_JOINTS):
            if not lo[i] <= q[i] <= hi[i]:
                reasons.append(
                    Reason(
                        "JOINT_LIMIT",
                        f"joint {i + 1} at {q[i]:.6g} rad is outside its limits [{lo[i]:.4g}, {hi[i]:.4g}] rad",
                    )
                )

    def _table_contacts(self, pose: Placement, reasons: list[Reason]) -> float:
        """Check 2: COLLISION_TABLE, for links 2-6, the holder and the shaft. Returns the smallest
        separation the bounds proved (0.0 when a pair needed fcl; see :meth:`_robot_contacts`)."""
        tb = self._table
        link_c, link_r = pose.link_centres, self._link_r
        req, collide, Result = self._req, fcl.collide, fcl.CollisionResult
        margin_mm = self.config.link_margin_m * 1e3
        proved = math.inf
        for j in range(2, 7):
            gap = sphere_aabb_gap(link_c[j], link_r[j], tb.lo, tb.hi)
            if gap > 0.0:
                proved = gap if gap < proved else proved
                continue
            for p in self._link_parts[j]:
                gap = sphere_aabb_gap(pose.centre(p), p.r_env, tb.lo, tb.hi)
                if gap > 0.0:
                    proved = gap if gap < proved else proved
                    continue
                proved = 0.0
                p.env.setTransform(pose.transform(p))
                if collide(p.env, tb.obj, req, Result()):
                    text = f"{p.name} would come within {margin_mm:.3g} mm of the table"
                    reasons.append(Reason("COLLISION_TABLE", text))
        shaft = self._shaft
        gap = segment_aabb_gap(pose.root, pose.tip, shaft.seg_r_env, tb.lo, tb.hi)
        if gap > 0.0:
            proved = gap if gap < proved else proved
        else:
            proved = 0.0
            shaft.env.setTransform(pose.transform(shaft))
            if collide(shaft.env, tb.obj, req, Result()):
                text = f"tool_shaft would come within {margin_mm:.3g} mm of the table"
                reasons.append(Reason("COLLISION_TABLE", text))
        return proved

    def _phantom_contacts(self, pose: Placement, reasons: list[Reason]) -> float:
        """Check 2: COLLISION_PHANTOM, the links and the holder against the tissue block and the collar mesh.
        Returns the smallest separation the bounds proved (0.0 when a pair needed fcl)."""
        plo, phi = self._phantom_lo, self._phantom_hi
        link_c, link_r = pose.link_centres, self._link_r
        req, collide, Result = self._req, fcl.collide, fcl.CollisionResult
        proved = math.inf
        for j in range(1, 7):
            gap = sphere_aabb_gap(link_c[j], link_r[j], plo, phi)
            if gap > 0.0:
                proved = gap if gap < proved else proved
                continue
            for p in self._link_parts[j]:
                c = pose.centre(p)
                for st in self._phantom:
                    gap = sphere_aabb_gap(c, p.r_env, st.lo, st.hi)
                    if gap > 0.0:
                        proved = gap if gap < proved else proved
                        continue
                    proved = 0.0
                    p.env.setTransform(pose.transform(p))
                    if collide(p.env, st.obj, req, Result()):
                        margin_mm = self.config.link_margin_m * 1e3
                        text = f"{p.name} would come within {margin_mm:.3g} mm of the {st.name}"
                        reasons.append(Reason("COLLISION_PHANTOM", text))
        return proved

    def _self_contacts(self, pose: Placement, reasons: list[Reason]) -> float:
        """Check 2: COLLISION_SELF, non-adjacent links against each other, then the shaft against the links.

        Broad phase: link and part bounding spheres, then the parts' axis capsules; then (unless the
        gate is the reference) the exact solid bound of ``parts.solid_segment_gap`` between a part's
        axis capsule and a box or cylinder: a pair it proves apart is never handed to fcl. Returns the
        smallest separation the bounds proved (0.0 when a pair needed fcl)."""
        link_c, link_r = pose.link_centres, self._link_r
        req, collide, Result = self._req, fcl.collide, fcl.CollisionResult
        margin_mm = self.config.self_margin_m * 1e3
        fast = not self.reference
        slack = _SKIP_SLACK_M
        proved = math.inf
        for ja, jb in self._link_pairs:
            ca, cb = link_c[ja], link_c[jb]
            dx, dy, dz = ca[0] - cb[0], ca[1] - cb[1], ca[2] - cb[2]
            rr = link_r[ja] + link_r[jb]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > rr * rr:
                gap = math.sqrt(d2) - rr
                proved = gap if gap < proved else proved
                continue
            for pa in self._link_parts[ja]:
                for pb in self._link_parts[jb]:
                    ca, cb = pose.centre(pa), pose.centre(pb)
                    dx, dy, dz = ca[0] - cb[0], ca[1] - cb[1], ca[2] - cb[2]
                    rr = pa.r_self + pb.r_self
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 > rr * rr:
                        gap = math.sqrt(d2) - rr
                        proved = gap if gap < proved else proved
                        continue
                    if pa.seg is not None and pb.seg is not None:
                        (a0, a1), (b0, b1) = pose.segment(pa), pose.segment(pb)
                        gap = segment_segment_distance(a0, a1, b0, b1) - (pa.seg_r_self + pb.seg_r_self)
                        if gap > 0.0:
                            proved = gap if gap < proved else proved
                            continue
                    if fast:
                        if pa.seg is not None and pb.dims_self is not None:
                            a0, a1 = pose.segment(pa)
                            gap = pose.solid_gap(pb, a0, a1, pb.dims_self) - pa.seg_r_self - slack
                            if gap > 0.0:
                                proved = gap if gap < proved else proved
                                continue
                        if pb.seg is not None and pa.dims_self is not None:
                            b0, b1 = pose.segment(pb)
                            gap = pose.solid_gap(pa, b0, b1, pa.dims_self) - pb.seg_r_self - slack
                            if gap > 0.0:
                                proved = gap if gap < proved else proved
                                continue
                    proved = 0.0
                    pa.self_obj.setTransform(pose.transform(pa))
                    pb.self_obj.setTransform(pose.transform(pb))
                    if collide(pa.self_obj, pb.self_obj, req, Result()):
                        text = f"{pa.name} and {pb.name} would come within {margin_mm:.3g} mm of each other"
                        reasons.append(Reason("COLLISION_SELF", text))
        shaft = self._shaft
        root, tip = pose.root, pose.tip
        reach = shaft.seg_r_self
        for j in self._shaft_links:
            gap = point_to_segment_distance(link_c[j], root, tip) - (link_r[j] + reach)
            if gap > 0.0:
                proved = gap if gap < proved else proved
                continue
            for p in self._link_parts[j]:
                # Conservative bounds (bounding sphere, axis capsule, solid); any one proving "apart" decides.
                gap = point_to_segment_distance(pose.centre(p), root, tip) - (p.r_self + reach)
                if gap <= 0.0 and p.seg is not None:
                    a0, a1 = pose.segment(p)
                    gap = segment_segment_distance(a0, a1, root, tip) - (p.seg_r_self + reach)
                if gap <= 0.0 and fast and p.dims_self is not None:
                    gap = pose.solid_gap(p, root, tip, p.dims_self) - reach - slack
                if gap > 0.0:
                    proved = gap if gap < proved else proved
                    continue
                proved = 0.0
                p.self_obj.setTransform(pose.transform(p))
                shaft.self_obj.setTransform(pose.transform(shaft))
                if collide(p.self_obj, shaft.self_obj, req, Result()):
                    text = f"{p.name} and tool_shaft would come within {margin_mm:.3g} mm of each other"
                    reasons.append(Reason("COLLISION_SELF", text))
        return proved

    def _port_collar_cut(self, pose: Placement, reasons: list[Reason]) -> None:
        """Check 2: COLLISION_PORT, the shaft against the port collar's material (exact; the bore is free)."""
        rho = self._collar.penetration(pose.root, pose.axis)
        if rho is not None:
            reasons.append(Reason("COLLISION_PORT", self._collar_text(rho)))

    def _nogo_contacts(self, pose: Placement, reasons: list[Reason]) -> float:
        """Check 3: COLLISION_NOGO:<name>; returns the shaft's clearance to the no-go structures
        (capped at the horizon)."""
        cfg = self.config
        clearance = cfg.clearance_horizon_m
        root, tip = pose.root, pose.tip
        req = self._req
        reach = self._horizon_reach_m
        if self._nogo_all is not None and segment_aabb_gap(root, tip, reach, self._nogo_lo, self._nogo_hi) <= 0.0:
            if not self.reference:
                # The horizon capsule beyond every structure's own box: the union collide below can only
                # say "apart", and the clearance stays at the horizon.
                for st in self._nogo:
                    if segment_aabb_gap(root, tip, reach, st.lo, st.hi) <= _SKIP_SLACK_M:
                        break
                else:
                    return clearance
            ts = pose.transform(self._shaft)
            self._shaft_horizon.setTransform(ts)
            if fcl.collide(self._shaft_horizon, self._nogo_all, req, fcl.CollisionResult()):
                self._shaft_nogo.setTransform(ts)
                self._shaft_exact.setTransform(ts)
                for st in self._nogo:
                    if segment_aabb_gap(root, tip, reach, st.lo, st.hi) > 0.0:
                        continue
                    if fcl.collide(self._shaft_nogo, st.obj, req, fcl.CollisionResult()):
                        margin_mm = cfg.nogo_margin_m * 1e3
                        text = f"the tool shaft would come within {margin_mm:.3g} mm of the no-go structure {st.name}"
                        reasons.append(Reason(f"COLLISION_NOGO:{st.name}", text))
                        if fcl.collide(self._shaft_exact, st.obj, req, fcl.CollisionResult()):
                            clearance = 0.0
                        else:
                            d = fcl.distance(self._shaft_exact, st.obj, self._dreq, fcl.DistanceResult())
                            clearance = min(clearance, max(0.0, d))
                    else:
                        d = fcl.distance(self._shaft_exact, st.obj, self._dreq, fcl.DistanceResult())
                        clearance = min(clearance, max(0.0, d))
        return clearance

    def _surface_crossings(self, pose: Placement) -> list[SurfaceCrossing] | None:
        """The centre line's crossings with the tissue, kidney and collecting-system surfaces,
        for checks 4-6; None when the shaft is nowhere near the tissue block."""
        if segment_aabb_gap(pose.root, pose.tip, self.tool_radius_m, self._surf_lo, self._surf_hi) <= 0.0:
            return self._surfaces.crossings(pose.root, pose.tip, rotation_rows(pose.shaft_rotation))
        return None

    def _port_entry(self, pose: Placement, crossings: list[SurfaceCrossing], reasons: list[Reason]) -> None:
        """Check 4: TOOL_OUTSIDE_PORT, the shaft enters or touches the phantom only through the port's free bore."""
        tissue_x = [c for c in crossings if c.surface == _TISSUE]
        if not tissue_x:
            # No crossing, but the shaft's surface may still touch the block (grazing).
            self._shaft_exact_tissue.setTransform(pose.transform(self._shaft))
            res = fcl.CollisionResult()
            if fcl.collide(self._shaft_exact_tissue, self._tissue.obj, self._req_contact, res):
                pos = res.contacts[0].pos if res.contacts else None
                if pos is None or not self._in_port(pos, slack=self.tool_radius_m):
                    text = "the tool shaft would touch the phantom outside the port"
                    reasons.append(Reason("TOOL_OUTSIDE_PORT", text))
        for c in tissue_x:
            if c.entering and not self._in_port(c.point):
                radial, axial = self._port_coords(c.point)
                reasons.append(
                    Reason(
                        "TOOL_OUTSIDE_PORT",
                        f"the tool would enter the phantom {radial * 1e3:.2f} mm from the port axis "
                        f"(the sheath leaves {self._port_free_r * 1e3:.2f} mm for the shaft)",
                    )
                )

    def _kidney_entry_angle(self, crossings: list[SurfaceCrossing], reasons: list[Reason]) -> float | None:
        """Check 5: SURFACE_ANGLE; returns the smallest angle (deg) at which the centre line enters
        the kidney, None if it does not."""
        angle = None
        for c in crossings:
            if c.surface == _KIDNEY and c.entering:
                deg = math.degrees(math.asin(min(1.0, c.sin_angle)))
                angle = deg if angle is None else min(angle, deg)
        limit = self.config.surface_angle_min_deg
        if angle is not None and angle < limit:
            text = f"the tool would meet the kidney surface at {angle:.2f} deg, under the {limit:g} deg limit"
            reasons.append(Reason("SURFACE_ANGLE", text))
        return angle

    def _far_walls(self, crossings: list[SurfaceCrossing], reasons: list[Reason]) -> None:
        """Check 6: TIP_OUTSIDE_ALLOWED, walking the centre line to the tip, each surface may only be entered."""
        depth = [0, 0, 0]
        bad = set()
        for c in crossings:
            if c.entering:
                depth[c.surface] += 1
                if depth[c.surface] > 1:
                    bad.add(c.surface)
            else:
                bad.add(c.surface)
                depth[c.surface] -= 1
        for sidx in sorted(bad):
            wall = _SURFACE_NAMES[sidx]
            text = f"the tool would pass through the far wall of the {wall} (the tip must stay inside it)"
            reasons.append(Reason("TIP_OUTSIDE_ALLOWED", text))

    def _rcm_drift(self, pose: Placement, rcm, reasons: list[Reason]) -> None:
        """Check 7: RCM_DRIFT, the rcm within ``rcm_tolerance_m`` of the shaft's centre-line segment."""
        drift = point_to_segment_distance(rcm, pose.root, pose.tip)
        tol = self.config.rcm_tolerance_m
        if drift > tol:
            text = f"the tool shaft would pass {drift * 1e3:.3f} mm from the rcm, over the {tol * 1e3:.3g} mm tolerance"
            reasons.append(Reason("RCM_DRIFT", text))

    def _collar_text(self, rho: float) -> str:
        tube = self._collar_tube
        bore = tube.inner_radius_m
        if rho < tube.outer_radius_m:
            return (
                f"the tool would cut into the port collar: within the collar it reaches {rho * 1e3:.2f} mm from the "
                f"port axis, {(rho - bore) * 1e3:.2f} mm past the wall of the bore ({bore * 1e3:.2f} mm radius, "
                "the only free part)"
            )
        return (
            f"the tool would cut into the port collar from outside its {tube.outer_radius_m * 1e3:.2f} mm radius rim "
            f"(only the bore, {bore * 1e3:.2f} mm in radius, is free)"
        )

    def _port_coords(self, p):
        c, ax = self._port_c, self._port_ax
        vx, vy, vz = p[0] - c[0], p[1] - c[1], p[2] - c[2]
        a = vx * ax[0] + vy * ax[1] + vz * ax[2]
        rx, ry, rz = vx - a * ax[0], vy - a * ax[1], vz - a * ax[2]
        return math.sqrt(rx * rx + ry * ry + rz * rz), a

    def _in_port(self, p, slack: float = 0.0) -> bool:
        radial, axial = self._port_coords(p)
        return radial <= self._port_free_r + slack + 1e-12 and abs(axial) <= self._port_len + 1e-3

    # ------------------------------------------------------------------ helpers for callers

    def tool_points(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(frame-6 end of the shaft, tip) in the base frame, from the gate's own kinematics."""
        qt = self._vec(q, N_JOINTS, "q")
        R6, o6 = self._kin.get(qt)[6]
        Rs, _ = compose(R6, o6, self._shaft.local_R, self._shaft.local_p)
        u = np.array((Rs[2], Rs[5], Rs[8]))
        return np.array(o6), np.array(o6) + self.tool_length_m * u
