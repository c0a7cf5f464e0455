"""The safety gate: no command reaches the arm unless the twin has checked it.

``SafetyGate(scene).check(q_from, q_to, rcm_point=None)`` judges one joint-space step and
returns a :class:`Verdict`. In shadow mode every command for the live Meca500 passes
through it, so it is **fail-closed**: bad input gives a ``BAD_INPUT`` verdict, any internal
error gives an ``INTERNAL_ERROR`` verdict with the error's text, and nothing ever raises
into the caller's loop or says ``ok`` by default.

Checks (issue 4), on every sub-sample of the step (see "Swept motion" below):

1. ``JOINT_LIMIT``: every joint inside the scene's active limits (``ik.params``, Table 2);
   ``JOINT_SPEED``: every joint step within ``ik.params.JOINT_SPEED_LIMITS_RAD_S`` times
   the command period (default 1 ms).
2. ``COLLISION_TABLE``, ``COLLISION_PHANTOM``, ``COLLISION_SELF``: the link shapes of
   ``twin.robot_geometry`` and the tool holder clear of the table, the phantom (tissue block
   and the port collar's mesh) and each other (pairs not in ``robot_geometry.ADJACENT_PAIRS``; the
   shaft is also checked against the forearm and wrist) by ``link_margin_m`` /
   ``self_margin_m``. The tool shaft is checked against the table too. Links 0 and 1 are not
   checked against the table: link 0 is bolted to it and link 1 only turns about the
   vertical axis above it, so their distance to it never changes.
   ``COLLISION_PORT``: the tool shaft (a cylinder of the tool's radius with a flat tip) never
   enters the material of the port collar (``scene.port_mesh``): only the sheath bore of
   radius ``port.radius_m`` is free. This holds whether or not the rcm is engaged. The collar
   is judged as the round tube around ``port.axis`` it models (inner radius ``port.radius_m``,
   outer radius and height from its mesh; ``gate_geometry.CollarTube``), exactly
   (``gate_geometry.CollarCheck``: the shaft's largest distance from the port axis within the
   collar's height against the bore radius, from the two end rims and the two slab cuts of its
   side; and, where the shaft reaches beyond the outer radius, a boolean test against the
   collar's outer cylinder). No margin: touching the wall is not entering it.
3. ``COLLISION_NOGO:<name>``: the shaft (a cylinder, inflated by ``nogo_margin_m``) never
   touches a no-go structure.
4. ``TOOL_OUTSIDE_PORT``: the shaft may enter the phantom (cross the tissue surface, or
   touch it) only through the port's free bore (sheath inner radius minus the shaft
   radius). This holds whether or not the rcm is engaged. ``RCM_DRIFT``: with
   ``rcm_point`` given, the rcm lies within ``rcm_tolerance_m`` (1 mm) of the shaft's
   centre-line segment.
5. ``SURFACE_ANGLE``: where the centre line enters the kidney surface, the angle between
   the tool axis and the surface plane (90 deg = perpendicular; from the normal of the
   crossed triangle) is at least ``surface_angle_min_deg`` (20 deg, paper section 4.2).
6. ``TIP_OUTSIDE_ALLOWED``: the tip stays in the allowed region: in air above the phantom,
   in the tissue block, in the kidney on the way in, or in the collecting system; never
   beyond a far wall. Walking the centre line from the frame-6 end (outside) to the tip,
   the crossings of the tissue, kidney and collecting-system surfaces may only *enter*;
   an exit means the tip has passed through that structure's far wall. (This is the
   inside/outside "contains" test by parity, made exact and cheap by reusing the crossings.)

Swept motion (no tunnelling). Between sub-samples every point of the robot moves at most
``D = sum_i R_i |dq_i| / N``, where ``R_i`` bounds the distance of any robot point from
joint ``i``'s axis (the sum of the MDH link spans after joint ``i`` plus the farthest shape
on the chain, the tool tip included): a point's velocity is ``sum_i dq_i z_i x (p - o_i)``.
The gate picks ``N = ceil(D_step / delta)`` with ``delta = (t_min / 2 + r_shaft) / 2``,
``t_min`` the thinnest structure the shaft is checked against (the no-go structures and the
table estimated from their meshes, e.g. the 4 mm pleura, and the port collar's height or wall,
3 mm in the default scene) and ``r_shaft`` the shaft radius. A shaft passing *through* a
structure must carry a centre-line point across its mid-surface, where it is ``t/2`` deep;
the next sub-sample is at most ``delta`` away, so that point is still ``t/2 - delta >= -r``
from inside, i.e. the shaft overlaps the structure by at least
``t/2 + r - delta = delta > 0`` there and the collision is caught. More generally, any
intermediate shaft penetration deeper than ``delta - nogo_margin_m`` (``delta`` for the port
collar, judged without a margin) is seen at the next sub-sample. The samples are at
s = k/N, k = 1..N: the start ``q_from`` is the state the robot is already in (the previous
accepted command), so a retreat out of a bad state is not blocked by that state. The same bound covers the links (thicker than the shaft) against the
table and the phantom (thicker than ``t_min``).

``min_clearance_m``: the smallest distance between the shaft and any no-go structure over
the checked sub-samples, computed exactly (fcl distance on the shaft cylinder) only for
structures within ``clearance_horizon_m`` (found by one boolean collide with a shaft
inflated by the horizon, then per-structure AABB bounds); when nothing is that near the
value is ``clearance_horizon_m`` itself, meaning "at least this". 0.0 on contact.

Known limits (by design, say so to users): the gate is stateless, so ``q_from`` must be the
robot's real state or the last approved command; the region rule judges each sub-sample's
shaft line, so a *lateral* sweep of the tip through kidney tissue (e.g. from one calyx into
another through the septum) is not rejected as long as no wall is crossed behind the tip;
a gate instance is not thread-safe (it moves its fcl objects): use one per thread.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import fcl
import numpy as np
import trimesh

from ik.params import JOINT_SPEED_LIMITS_RAD_S, N_JOINTS

from . import robot_geometry as rg
from .gate_geometry import (
    CollarCheck,
    CollarTube,
    SurfaceSet,
    bvh_from_mesh,
    estimate_thickness_m,
    point_segment_distance,
    prepared_mesh,
    segment_aabb_gap,
    segment_segment_distance,
    sphere_aabb_gap,
    world_object,
)
from .gate_kin import LINK_SPANS_M, KinCache, compose

# ------------------------------------------------------------------------- results

CODES = (
    "JOINT_LIMIT",
    "JOINT_SPEED",
    "COLLISION_TABLE",
    "COLLISION_SELF",
    "COLLISION_NOGO",  # reported as COLLISION_NOGO:<name>
    "COLLISION_PHANTOM",
    "COLLISION_PORT",
    "TOOL_OUTSIDE_PORT",
    "RCM_DRIFT",
    "SURFACE_ANGLE",
    "TIP_OUTSIDE_ALLOWED",
    "BAD_INPUT",
    "INTERNAL_ERROR",
)


@dataclass(frozen=True)
class Reason:
    """Why a command was rejected: a stable ``code`` for programs and a sentence for people."""

    code: str
    text: str


@dataclass(frozen=True)
class Verdict:
    """The gate's decision on one step. ``ok`` is True only if every check passed.

    ``min_clearance_m``: shaft-to-no-go clearance (see the module docstring; capped at the
    gate's ``clearance_horizon_m``, NaN if the check did not get that far);
    ``surface_angle_deg``: the smallest tool-to-kidney-surface angle where the shaft enters
    the kidney (None if it does not cross the kidney surface); ``check_time_s``: the
    check's own duration; ``samples_checked``: sub-samples of the step examined."""

    ok: bool
    reasons: tuple[Reason, ...]
    min_clearance_m: float
    surface_angle_deg: float | None
    check_time_s: float
    samples_checked: int

    @property
    def codes(self) -> tuple[str, ...]:
        return tuple(r.code for r in self.reasons)


@dataclass(frozen=True)
class LimitResult:
    """``SafetyGate.limit``: the farthest safe point along a step and the full step's verdict.

    ``q_safe`` is where the live loop may go (``q_from`` itself, fraction 0, when no part of
    the step is safe; None only when ``q_from`` is not a valid configuration). ``fraction``
    is the part of the step it covers; ``verdict`` judges the full step, ``safe_verdict``
    the step ``q_from -> q_safe`` (always ok when fraction > 0)."""

    q_safe: np.ndarray | None
    fraction: float
    verdict: Verdict
    safe_verdict: Verdict | None


@dataclass(frozen=True)
class GateConfig:
    """Tunable limits of the gate (SI units)."""

    period_s: float = 1e-3
    surface_angle_min_deg: float = 20.0
    rcm_tolerance_m: float = 1e-3
    link_margin_m: float = 2e-3
    self_margin_m: float = 2e-3
    nogo_margin_m: float = 1e-3
    clearance_horizon_m: float = 10e-3
    #: Thinnest structure the shaft is checked against; None = estimate from the meshes.
    min_structure_thickness_m: float | None = None
    #: A step needing more sub-samples than this is rejected (JOINT_SPEED): send shorter steps.
    max_substeps: int = 4096

    def __post_init__(self) -> None:
        for name in ("period_s", "rcm_tolerance_m", "clearance_horizon_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise GateConfigError(f"GateConfig.{name} must be a positive finite number, got {v!r}")
        for name in ("link_margin_m", "self_margin_m", "nogo_margin_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise GateConfigError(f"GateConfig.{name} must be a finite number >= 0, got {v!r}")
        a = self.surface_angle_min_deg
        if not (isinstance(a, (int, float)) and 0.0 <= a <= 90.0):
            raise GateConfigError(f"GateConfig.surface_angle_min_deg must be within [0, 90] degrees, got {a!r}")
        t = self.min_structure_thickness_m
        if t is not None and not (math.isfinite(t) and t > 0):
            raise GateConfigError(f"GateConfig.min_structure_thickness_m must be positive or None, got {t!r}")
        if not (isinstance(self.max_substeps, int) and self.max_substeps >= 1):
            raise GateConfigError(f"GateConfig.max_substeps must be a positive int, got {self.max_substeps!r}")


class GateConfigError(ValueError):
    """The gate cannot be built with this configuration or scene."""


class BadInput(ValueError):
    """Internal: the command is malformed (becomes a BAD_INPUT verdict)."""


# ------------------------------------------------------------------------- shapes


def _inflated(shape: rg.Shape, m: float):
    """An fcl primitive that contains the shape grown by ``m`` in every direction."""
    s = shape.size
    if shape.kind == "box":
        return fcl.Box(s[0] + 2 * m, s[1] + 2 * m, s[2] + 2 * m)
    if shape.kind == "cylinder":
        return fcl.Cylinder(s[0] + m, s[1] + 2 * m)
    if shape.kind == "capsule":
        return fcl.Capsule(s[0] + m, s[1])
    return fcl.Sphere(s[0] + m)


def _inflated_size(shape: rg.Shape, m: float) -> tuple[float, ...]:
    s = shape.size
    if shape.kind == "box":
        return (s[0] + 2 * m, s[1] + 2 * m, s[2] + 2 * m)
    if shape.kind == "cylinder":
        return (s[0] + m, s[1] + 2 * m)
    if shape.kind == "capsule":
        return (s[0] + m, s[1])
    return (s[0] + m,)


def _bounding_radius(shape: rg.Shape, m: float = 0.0) -> float:
    """Radius of the smallest sphere about the shape centre containing the shape inflated by m."""
    s = _inflated_size(shape, m)
    if shape.kind == "box":
        return 0.5 * math.sqrt(s[0] ** 2 + s[1] ** 2 + s[2] ** 2)
    if shape.kind == "cylinder":
        return math.sqrt(s[0] ** 2 + (0.5 * s[1]) ** 2)
    if shape.kind == "capsule":
        return 0.5 * s[1] + s[0]
    return s[0]


def _axis_capsule_radius(shape: rg.Shape, m: float) -> float:
    """Radius of the capsule around the shape's own axis segment that contains the inflated
    shape (a cylinder's inflated rim sticks out m past the segment's ends)."""
    r = shape.size[0] + m
    return math.hypot(r, m) if shape.kind == "cylinder" else r


class _Part:
    """One robot shape with its fcl objects (one per margin: fcl objects never share geometry)."""

    __slots__ = ("name", "link", "is_shaft", "local_R", "local_p", "r_env", "r_self", "env", "self_obj", "env_m", "self_m",
                 "seg", "seg_r_env", "seg_r_self")

    def __init__(self, shape: rg.Shape, env_margin: float, self_margin_half: float, is_shaft: bool):
        T = np.asarray(shape.transform, dtype=float)
        self.name = shape.name
        self.link = shape.link
        self.is_shaft = is_shaft
        self.local_R = tuple(T[:3, :3].reshape(-1).tolist())
        self.local_p = tuple(T[:3, 3].tolist())
        self.env = fcl.CollisionObject(_inflated(shape, env_margin), fcl.Transform())
        self.self_obj = fcl.CollisionObject(_inflated(shape, self_margin_half), fcl.Transform())
        self.env_m = env_margin
        self.self_m = self_margin_half
        # Bounding-sphere radii of the two inflated objects (what the fcl objects really are).
        self.r_env = _bounding_radius(shape, env_margin)
        self.r_self = _bounding_radius(shape, self_margin_half)
        # Inflated cylinders, capsules and spheres lie within a capsule around the shape's own
        # axis segment (link frame); its radius is seg_r_*. None for boxes (sphere test only).
        if shape.kind in ("cylinder", "capsule", "sphere"):
            half = 0.0 if shape.kind == "sphere" else 0.5 * shape.size[1]
            z = T[:3, 2]
            self.seg = (tuple((T[:3, 3] - half * z).tolist()), tuple((T[:3, 3] + half * z).tolist()))
            self.seg_r_env = _axis_capsule_radius(shape, env_margin)
            self.seg_r_self = _axis_capsule_radius(shape, self_margin_half)
        else:
            self.seg = None
            self.seg_r_env = self.seg_r_self = 0.0


class _Static:
    __slots__ = ("name", "obj", "lo", "hi")

    def __init__(self, name: str, mesh: trimesh.Trimesh):
        self.name = name
        self.obj = world_object(mesh)
        self.lo = tuple(float(v) for v in mesh.bounds[0])
        self.hi = tuple(float(v) for v in mesh.bounds[1])


def _np33(R) -> np.ndarray:
    return np.array(((R[0], R[1], R[2]), (R[3], R[4], R[5]), (R[6], R[7], R[8])))


# ------------------------------------------------------------------------- the gate


_TISSUE, _KIDNEY, _CS = 0, 1, 2
_SURFACE_NAMES = ("tissue block", "kidney", "collecting system")


class SafetyGate:
    """Checks joint-space steps of the Meca500 against the scene; see the module docstring."""

    def __init__(self, scene, config: GateConfig | None = None):
        self.config = cfg = config or GateConfig()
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
        self._parts: list[_Part] = []
        for s in rg.LINK_SHAPES + (holder,):
            self._parts.append(_Part(s, cfg.link_margin_m, cfg.self_margin_m / 2.0, False))
        self._shaft = _Part(shaft, cfg.link_margin_m, cfg.self_margin_m / 2.0, True)
        self._parts_all = self._parts + [self._shaft]
        # Two-level broad phase: one bounding sphere per link (all its shapes, with margins),
        # then per shape. The shaft is handled as a segment (its sphere would be 75 mm wide).
        self._link_parts = [[p for p in self._parts if p.link == j] for j in range(7)]
        self._link_c, self._link_r = [], []
        for j in range(7):
            ps = self._link_parts[j]
            c = np.mean([p.local_p for p in ps], axis=0) if ps else np.zeros(3)
            rad = max((float(np.linalg.norm(np.array(p.local_p) - c)) + max(p.r_env, p.r_self) for p in ps), default=0.0)
            self._link_c.append(tuple(c.tolist()))
            self._link_r.append(rad)
        self._link_pairs = [
            (a, b) for a in range(7) for b in range(a + 1, 7) if (a, b) not in rg.ADJACENT_PAIRS and self._link_parts[a] and self._link_parts[b]
        ]
        # The shaft against every link but its own (the forearm and wrist included: a 150 mm
        # shaft can swing into them, unlike the flange-mounted holder).
        self._shaft_links = [j for j in range(6) if self._link_parts[j]]
        # Shaft objects for the no-go and clearance queries (cylinder, own geometry each).
        self._shaft_nogo = fcl.CollisionObject(_inflated(shaft, cfg.nogo_margin_m), fcl.Transform())
        # The early-out shaft must contain the no-go shaft, whatever the two settings are.
        self._horizon_m = max(cfg.clearance_horizon_m, cfg.nogo_margin_m)
        self._shaft_horizon = fcl.CollisionObject(_inflated(shaft, self._horizon_m), fcl.Transform())
        self._horizon_reach_m = _axis_capsule_radius(shaft, self._horizon_m)
        self._shaft_exact = fcl.CollisionObject(_inflated(shaft, 0.0), fcl.Transform())
        self._shaft_exact_tissue = fcl.CollisionObject(_inflated(shaft, 0.0), fcl.Transform())

        # Static world.
        tissue = prepared_mesh(scene.tissue.mesh, "tissue")
        kidney = prepared_mesh(scene.kidney.mesh, "kidney")
        cs = prepared_mesh(scene.collecting_system.mesh, "collecting_system")
        self._table = _Static("table", prepared_mesh(scene.table.mesh, "table"))
        self._phantom = [_Static("tissue block", tissue), _Static("port collar", prepared_mesh(scene.port_mesh.mesh, "port"))]
        self._tissue = self._phantom[0]
        # The collar as an exact tube around the port axis, for the shaft (the links meet its
        # mesh above, with their margin).
        self._collar_tube = CollarTube.from_mesh(scene.port_mesh.mesh, port.center_m, port.axis, port.radius_m)
        self._collar = CollarCheck(self._collar_tube, L, r)
        self._phantom_lo = tuple(min(st.lo[k] for st in self._phantom) for k in range(3))
        self._phantom_hi = tuple(max(st.hi[k] for st in self._phantom) for k in range(3))
        self._nogo = [_Static(name, prepared_mesh(m.mesh, name)) for name, m in scene.nogo.items()]
        if self._nogo:
            allm = trimesh.util.concatenate([prepared_mesh(m.mesh, n) for n, m in scene.nogo.items()])
            self._nogo_all = fcl.CollisionObject(bvh_from_mesh(allm), fcl.Transform())
            lo = np.min([n.lo for n in self._nogo], axis=0)
            hi = np.max([n.hi for n in self._nogo], axis=0)
            self._nogo_lo, self._nogo_hi = tuple(lo.tolist()), tuple(hi.tolist())
        else:
            self._nogo_all = None
        self._surfaces = SurfaceSet([tissue, kidney, cs], list(_SURFACE_NAMES))
        self._surf_lo = tuple(float(v) for v in tissue.bounds[0])
        self._surf_hi = tuple(float(v) for v in tissue.bounds[1])

        # Sub-sampling step (see the module docstring).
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
        self._req = fcl.CollisionRequest()
        self._req_contact = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)
        self._dreq = fcl.DistanceRequest()
        self._sin_min = math.sin(math.radians(cfg.surface_angle_min_deg))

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

    def substeps_for(self, q_from, q_to) -> int:
        """Sub-samples the gate uses for this step (>= 1)."""
        D = sum(R * abs(b - a) for R, a, b in zip(self.reach_m, q_from, q_to))
        return max(1, math.ceil(D / self.substep_m - 1e-12))

    # ------------------------------------------------------------------ public API

    def check(self, q_from, q_to, rcm_point=None, period_s: float | None = None) -> Verdict:
        """Judge the step q_from -> q_to (rad, 6 each); never raises."""
        t0 = time.perf_counter()
        try:
            a, b, rcm, period = self._parse(q_from, q_to, rcm_point, period_s)
        except BadInput as e:
            return Verdict(False, (Reason("BAD_INPUT", str(e)),), math.nan, None, time.perf_counter() - t0, 0)
        try:
            return self._check(a, b, rcm, period, t0)
        except Exception as e:  # fail closed: any internal error rejects the command
            text = f"the gate failed internally and rejects the command: {type(e).__name__}: {e}"
            return Verdict(False, (Reason("INTERNAL_ERROR", text),), math.nan, None, time.perf_counter() - t0, 0)

    def check_pose(self, q, rcm_point=None) -> Verdict:
        """Judge a configuration on its own (a zero-length step): limits, collisions, port, rcm,
        angle, region. Used by the workspace evaluation."""
        return self.check(q, q, rcm_point)

    def limit(self, q_from, q_to, rcm_point=None, period_s: float | None = None, refine_iterations: int = 12) -> LimitResult:
        """The farthest point along q_from -> q_to up to which the whole motion is safe, and the
        full step's verdict. The returned point's own step verdict is re-checked (ok), else the
        loop holds at q_from. Never raises."""
        full = self.check(q_from, q_to, rcm_point, period_s)
        try:
            a, b, rcm, period = self._parse(q_from, q_to, rcm_point, period_s)
        except BadInput:
            try:
                a = self._vec(q_from, N_JOINTS, "q_from")
            except BadInput:
                return LimitResult(None, 0.0, full, None)
            return LimitResult(np.array(a), 0.0, full, None)
        if full.ok:
            return LimitResult(np.array(b), 1.0, full, full)
        try:
            s = self._farthest(a, b, rcm, period, refine_iterations)
            for _ in range(8):
                if s <= 0.0:
                    break
                qs = tuple(x + s * (y - x) for x, y in zip(a, b))
                v = self.check(a, qs, rcm, period)
                if v.ok:
                    return LimitResult(np.array(qs), s, full, v)
                s *= 0.5
        except Exception:  # fail closed: hold
            pass
        return LimitResult(np.array(a), 0.0, full, None)

    # ------------------------------------------------------------------ parsing

    @staticmethod
    def _vec(v, n: int, name: str) -> tuple[float, ...]:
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

    def _parse(self, q_from, q_to, rcm_point, period_s):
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
            q = b if k == n else tuple(x + s * (y - x) for x, y in zip(a, b))
            r_k, c_k, ang_k = self._state(q, rcm)
            checked += 1
            clearance = min(clearance, c_k)
            if ang_k is not None:
                angle = ang_k if angle is None else min(angle, ang_k)
            # Every distinct problem of the step is reported (first occurrence of each code).
            for x in r_k:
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
        end = tuple(x + s_max * (y - x) for x, y in zip(a, b))
        n = min(self.substeps_for(a, end), self.config.max_substeps)
        lo = 0.0
        for k in range(1, n + 1):
            s = s_max * k / n
            q = tuple(x + s * (y - x) for x, y in zip(a, b))
            if self._state(q, rcm)[0]:
                hi = s
                for _ in range(iterations):
                    mid = 0.5 * (lo + hi)
                    qm = tuple(x + mid * (y - x) for x, y in zip(a, b))
                    if self._state(qm, rcm)[0]:
                        hi = mid
                    else:
                        lo = mid
                return lo
            lo = s
        return s_max

    # ------------------------------------------------------------------ one configuration

    def _state(self, q, rcm):
        """(reasons, clearance, min entering angle or None) for one configuration."""
        cfg = self.config
        reasons: list[Reason] = []
        lo, hi = self._lo, self._hi
        for i in range(N_JOINTS):
            if not lo[i] <= q[i] <= hi[i]:
                reasons.append(
                    Reason("JOINT_LIMIT", f"joint {i + 1} at {q[i]:.6g} rad is outside its limits [{lo[i]:.4g}, {hi[i]:.4g}] rad")
                )
        frames = self._kin.get(q)
        R6, o6 = frames[6]

        # Shape centres (scalar) and fcl transforms, both made only when needed.
        centres = {}
        tf_cache = {}

        def centre(p):
            c = centres.get(p)
            if c is None:
                R, o = frames[p.link]
                x, y, z = p.local_p
                c = (o[0] + R[0] * x + R[1] * y + R[2] * z, o[1] + R[3] * x + R[4] * y + R[5] * z, o[2] + R[6] * x + R[7] * y + R[8] * z)
                centres[p] = c
            return c

        segs = {}

        def seg(p):
            w = segs.get(p)
            if w is None:
                R, o = frames[p.link]
                (ax, ay, az), (bx, by, bz) = p.seg
                w = (
                    (o[0] + R[0] * ax + R[1] * ay + R[2] * az, o[1] + R[3] * ax + R[4] * ay + R[5] * az, o[2] + R[6] * ax + R[7] * ay + R[8] * az),
                    (o[0] + R[0] * bx + R[1] * by + R[2] * bz, o[1] + R[3] * bx + R[4] * by + R[5] * bz, o[2] + R[6] * bx + R[7] * by + R[8] * bz),
                )
                segs[p] = w
            return w

        def tf(p):
            t = tf_cache.get(p)
            if t is None:
                R, o = compose(frames[p.link][0], frames[p.link][1], p.local_R, p.local_p)
                t = fcl.Transform(_np33(R), np.array(o))
                tf_cache[p] = t
            return t

        shaft = self._shaft
        Rs, _ = compose(R6, o6, shaft.local_R, shaft.local_p)
        u = (Rs[2], Rs[5], Rs[8])  # shaft axis (z of its shape frame) = tool direction
        L = self.tool_length_m
        r_tool = self.tool_radius_m
        root = o6
        tip = (o6[0] + L * u[0], o6[1] + L * u[1], o6[2] + L * u[2])
        link_c = []
        for j in range(7):
            R, o = frames[j]
            x, y, z = self._link_c[j]
            link_c.append((o[0] + R[0] * x + R[1] * y + R[2] * z, o[1] + R[3] * x + R[4] * y + R[5] * z, o[2] + R[6] * x + R[7] * y + R[8] * z))
        link_r = self._link_r
        req = self._req
        collide = fcl.collide
        Result = fcl.CollisionResult

        # 2. table / phantom / self.
        tb = self._table
        for j in range(2, 7):
            if sphere_aabb_gap(link_c[j], link_r[j], tb.lo, tb.hi) <= 0.0:
                for p in self._link_parts[j]:
                    if sphere_aabb_gap(centre(p), p.r_env, tb.lo, tb.hi) <= 0.0:
                        p.env.setTransform(tf(p))
                        if collide(p.env, tb.obj, req, Result()):
                            reasons.append(Reason("COLLISION_TABLE", f"{p.name} would come within {cfg.link_margin_m * 1e3:.3g} mm of the table"))
        if segment_aabb_gap(root, tip, shaft.seg_r_env, tb.lo, tb.hi) <= 0.0:
            shaft.env.setTransform(tf(shaft))
            if collide(shaft.env, tb.obj, req, Result()):
                reasons.append(Reason("COLLISION_TABLE", f"tool_shaft would come within {cfg.link_margin_m * 1e3:.3g} mm of the table"))
        plo, phi = self._phantom_lo, self._phantom_hi
        for j in range(1, 7):
            if sphere_aabb_gap(link_c[j], link_r[j], plo, phi) <= 0.0:
                for p in self._link_parts[j]:
                    c = centre(p)
                    for st in self._phantom:
                        if sphere_aabb_gap(c, p.r_env, st.lo, st.hi) <= 0.0:
                            p.env.setTransform(tf(p))
                            if collide(p.env, st.obj, req, Result()):
                                reasons.append(
                                    Reason("COLLISION_PHANTOM", f"{p.name} would come within {cfg.link_margin_m * 1e3:.3g} mm of the {st.name}")
                                )
        for ja, jb in self._link_pairs:
            ca, cb = link_c[ja], link_c[jb]
            dx, dy, dz = ca[0] - cb[0], ca[1] - cb[1], ca[2] - cb[2]
            rr = link_r[ja] + link_r[jb]
            if dx * dx + dy * dy + dz * dz > rr * rr:
                continue
            for pa in self._link_parts[ja]:
                for pb in self._link_parts[jb]:
                    ca, cb = centre(pa), centre(pb)
                    dx, dy, dz = ca[0] - cb[0], ca[1] - cb[1], ca[2] - cb[2]
                    rr = pa.r_self + pb.r_self
                    if dx * dx + dy * dy + dz * dz > rr * rr:
                        continue
                    if pa.seg is not None and pb.seg is not None:
                        (a0, a1), (b0, b1) = seg(pa), seg(pb)
                        if segment_segment_distance(a0, a1, b0, b1) > pa.seg_r_self + pb.seg_r_self:
                            continue
                    pa.self_obj.setTransform(tf(pa))
                    pb.self_obj.setTransform(tf(pb))
                    if collide(pa.self_obj, pb.self_obj, req, Result()):
                        reasons.append(
                            Reason("COLLISION_SELF", f"{pa.name} and {pb.name} would come within {cfg.self_margin_m * 1e3:.3g} mm of each other")
                        )
        reach = shaft.seg_r_self
        for j in self._shaft_links:
            if point_segment_distance(link_c[j], root, tip) > link_r[j] + reach:
                continue
            for p in self._link_parts[j]:
                # Two conservative bounds (bounding sphere, axis capsule); both must say "near".
                near = point_segment_distance(centre(p), root, tip) <= p.r_self + reach
                if near and p.seg is not None:
                    a0, a1 = seg(p)
                    near = segment_segment_distance(a0, a1, root, tip) <= p.seg_r_self + reach
                if near:
                    p.self_obj.setTransform(tf(p))
                    shaft.self_obj.setTransform(tf(shaft))
                    if collide(p.self_obj, shaft.self_obj, req, Result()):
                        reasons.append(
                            Reason("COLLISION_SELF", f"{p.name} and tool_shaft would come within {cfg.self_margin_m * 1e3:.3g} mm of each other")
                        )

        # 2b. shaft vs the port collar's material (exact; the bore is free).
        rho = self._collar.penetration(root, u)
        if rho is not None:
            reasons.append(Reason("COLLISION_PORT", self._collar_text(rho)))

        # 3. shaft vs no-go structures, and the clearance.
        clearance = cfg.clearance_horizon_m
        if self._nogo_all is not None and segment_aabb_gap(
            root, tip, self._horizon_reach_m, self._nogo_lo, self._nogo_hi
        ) <= 0.0:
            ts = tf(self._shaft)
            self._shaft_horizon.setTransform(ts)
            if fcl.collide(self._shaft_horizon, self._nogo_all, req, fcl.CollisionResult()):
                self._shaft_nogo.setTransform(ts)
                self._shaft_exact.setTransform(ts)
                for st in self._nogo:
                    if segment_aabb_gap(root, tip, self._horizon_reach_m, st.lo, st.hi) > 0.0:
                        continue
                    if fcl.collide(self._shaft_nogo, st.obj, req, fcl.CollisionResult()):
                        reasons.append(
                            Reason(
                                f"COLLISION_NOGO:{st.name}",
                                f"the tool shaft would come within {cfg.nogo_margin_m * 1e3:.3g} mm of the no-go structure {st.name}",
                            )
                        )
                        clearance = 0.0 if fcl.collide(self._shaft_exact, st.obj, req, fcl.CollisionResult()) else min(
                            clearance, max(0.0, fcl.distance(self._shaft_exact, st.obj, self._dreq, fcl.DistanceResult()))
                        )
                    else:
                        d = fcl.distance(self._shaft_exact, st.obj, self._dreq, fcl.DistanceResult())
                        clearance = min(clearance, max(0.0, d))

        # 4-6. crossings with the tissue, kidney and collecting-system surfaces.
        angle = None
        if segment_aabb_gap(root, tip, self.tool_radius_m, self._surf_lo, self._surf_hi) <= 0.0:
            crossings = self._surfaces.crossings(root, tip, _np33(Rs))
            tissue_x = [c for c in crossings if c.surface == _TISSUE]
            if not tissue_x:
                # No crossing, but the shaft's surface may still touch the block (grazing).
                self._shaft_exact_tissue.setTransform(tf(self._shaft))
                res = fcl.CollisionResult()
                if fcl.collide(self._shaft_exact_tissue, self._tissue.obj, self._req_contact, res):
                    pos = res.contacts[0].pos if res.contacts else None
                    if pos is None or not self._in_port(pos, slack=self.tool_radius_m):
                        reasons.append(Reason("TOOL_OUTSIDE_PORT", "the tool shaft would touch the phantom outside the port"))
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
            for c in crossings:
                if c.surface == _KIDNEY and c.entering:
                    deg = math.degrees(math.asin(min(1.0, c.sin_angle)))
                    angle = deg if angle is None else min(angle, deg)
            if angle is not None and angle < cfg.surface_angle_min_deg:
                reasons.append(
                    Reason(
                        "SURFACE_ANGLE",
                        f"the tool would meet the kidney surface at {angle:.2f} deg, under the {cfg.surface_angle_min_deg:g} deg limit",
                    )
                )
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
                reasons.append(
                    Reason(
                        "TIP_OUTSIDE_ALLOWED",
                        f"the tool would pass through the far wall of the {_SURFACE_NAMES[sidx]} (the tip must stay inside it)",
                    )
                )

        # RCM.
        if rcm is not None:
            drift = point_segment_distance(rcm, root, tip)
            if drift > cfg.rcm_tolerance_m:
                reasons.append(
                    Reason(
                        "RCM_DRIFT",
                        f"the tool shaft would pass {drift * 1e3:.3f} mm from the rcm, over the {cfg.rcm_tolerance_m * 1e3:.3g} mm tolerance",
                    )
                )
        return reasons, clearance, angle

    def _collar_text(self, rho: float) -> str:
        tube = self._collar_tube
        bore = tube.inner_radius_m
        if rho < tube.outer_radius_m:
            return (
                f"the tool would cut into the port collar: within the collar it reaches {rho * 1e3:.2f} mm from the "
                f"port axis, {(rho - bore) * 1e3:.2f} mm past the wall of the bore ({bore * 1e3:.2f} mm radius, the only free part)"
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


def with_config(gate: SafetyGate, **changes) -> SafetyGate:
    """A new gate on the same scene with some config fields changed."""
    return SafetyGate(gate.scene, replace(gate.config, **changes))
