"""The robot as the safety gate sees it: each shape of ``twin.robot_geometry`` as fcl objects
inflated by its margins with conservative bounding volumes for the broad phase
(:class:`RobotPart`), the static world's objects (:class:`StaticObstacle`), and the parts placed
at one configuration (:class:`Placement`).

An fcl object never shares its geometry with another (see the python-fcl pitfall in
:func:`twin.meshtools.fcl_bvh`): each part owns one object per margin.
"""

from __future__ import annotations

import math

import fcl
import numpy as np
import trimesh

from ik.kinematics import Vec3

from .. import robot_geometry as rg
from .geometry import world_object
from .kin import compose


def inflated_geometry(shape: rg.Shape, m: float):
    """An fcl primitive that contains the shape grown by ``m`` in every direction."""
    s = shape.size
    if shape.kind == "box":
        return fcl.Box(s[0] + 2 * m, s[1] + 2 * m, s[2] + 2 * m)
    if shape.kind == "cylinder":
        return fcl.Cylinder(s[0] + m, s[1] + 2 * m)
    if shape.kind == "capsule":
        return fcl.Capsule(s[0] + m, s[1])
    return fcl.Sphere(s[0] + m)


def inflated_size(shape: rg.Shape, m: float) -> tuple[float, ...]:
    """The ``size`` (as in ``robot_geometry.Shape``) of :func:`inflated_geometry`."""
    s = shape.size
    if shape.kind == "box":
        return (s[0] + 2 * m, s[1] + 2 * m, s[2] + 2 * m)
    if shape.kind == "cylinder":
        return (s[0] + m, s[1] + 2 * m)
    if shape.kind == "capsule":
        return (s[0] + m, s[1])
    return (s[0] + m,)


def bounding_radius(shape: rg.Shape, m: float = 0.0) -> float:
    """Radius of the smallest sphere about the shape centre containing the shape inflated by m."""
    s = inflated_size(shape, m)
    if shape.kind == "box":
        return 0.5 * math.sqrt(s[0] ** 2 + s[1] ** 2 + s[2] ** 2)
    if shape.kind == "cylinder":
        return math.sqrt(s[0] ** 2 + (0.5 * s[1]) ** 2)
    if shape.kind == "capsule":
        return 0.5 * s[1] + s[0]
    return s[0]


def axis_capsule_radius(shape: rg.Shape, m: float) -> float:
    """Radius of the capsule around the shape's own axis segment that contains the inflated
    shape (a cylinder's inflated rim sticks out m past the segment's ends)."""
    r = shape.size[0] + m
    return math.hypot(r, m) if shape.kind == "cylinder" else r


def rotation_rows(R) -> tuple[tuple[float, float, float], ...]:
    """A row-major 9-tuple rotation as its three rows, a 3x3 matrix for ``fcl.Transform`` (which
    copies its arguments into numpy arrays itself)."""
    return ((R[0], R[1], R[2]), (R[3], R[4], R[5]), (R[6], R[7], R[8]))


class RobotPart:
    """One robot shape with its fcl objects, one per margin (fcl objects never share geometry):
    ``env`` grown by ``env_margin`` (against the table and the phantom), ``self_obj`` grown by
    ``self_margin_half`` (against the other parts: two halves make the self margin). Its pose in
    its link frame is ``local_R`` (row-major) and ``local_p``."""

    __slots__ = (
        "name",
        "link",
        "local_R",
        "local_p",
        "r_env",
        "r_self",
        "env",
        "self_obj",
        "seg",
        "seg_r_env",
        "seg_r_self",
        "kind",
        "dims_env",
        "dims_self",
    )

    def __init__(self, shape: rg.Shape, env_margin: float, self_margin_half: float):
        T = np.asarray(shape.transform, dtype=float)
        self.name = shape.name
        self.link = shape.link
        self.local_R = tuple(T[:3, :3].reshape(-1).tolist())
        self.local_p = tuple(T[:3, 3].tolist())
        self.env = fcl.CollisionObject(inflated_geometry(shape, env_margin), fcl.Transform())
        self.self_obj = fcl.CollisionObject(inflated_geometry(shape, self_margin_half), fcl.Transform())
        # Bounding-sphere radii of the two inflated objects (what the fcl objects really are).
        self.r_env = bounding_radius(shape, env_margin)
        self.r_self = bounding_radius(shape, self_margin_half)
        # Inflated cylinders, capsules and spheres lie within a capsule around the shape's own
        # axis segment (link frame); its radius is seg_r_*. None for boxes (sphere test only).
        self.seg: tuple[Vec3, Vec3] | None
        if shape.kind in ("cylinder", "capsule", "sphere"):
            half = 0.0 if shape.kind == "sphere" else 0.5 * shape.size[1]
            z = T[:3, 2]
            self.seg = (tuple((T[:3, 3] - half * z).tolist()), tuple((T[:3, 3] + half * z).tolist()))
            self.seg_r_env = axis_capsule_radius(shape, env_margin)
            self.seg_r_self = axis_capsule_radius(shape, self_margin_half)
        else:
            self.seg = None
            self.seg_r_env = self.seg_r_self = 0.0
        # The inflated solids' own dimensions in the shape frame, for the exact separation bound
        # of :func:`solid_segment_gap`: a box's half extents, a cylinder's (radius, half length);
        # None for capsules and spheres (their axis capsule above is already exact).
        self.kind = shape.kind
        self.dims_env = _solid_dims(shape, env_margin)
        self.dims_self = _solid_dims(shape, self_margin_half)


def _solid_dims(shape: rg.Shape, m: float) -> tuple[float, ...] | None:
    s = inflated_size(shape, m)
    if shape.kind == "box":
        return (0.5 * s[0], 0.5 * s[1], 0.5 * s[2])
    if shape.kind == "cylinder":
        return (s[0], 0.5 * s[1])
    return None


def solid_segment_gap(kind: str, dims: tuple[float, ...], R, c, a, b) -> float:
    """A lower bound of the distance from the segment a-b (base frame) to a solid box or
    cylinder of ``dims`` (:class:`RobotPart` ``dims_*``) posed at (R row-major, centre c);
    <= 0 when they may meet. Exact reasoning, no tolerance:

    - box: the segment's ends in the box frame; the distance from the segment's own AABB there
      to the box (the box is that frame's AABB) bounds the segment's distance to the box;
    - cylinder (axis z of R, radius rc, half length h): for any segment point x and solid point
      y, |x - y| >= |axial(x) - axial(y)| and |x - y| >= radial(x) - rc, so the larger of the
      axial interval gap and (the segment's distance to the infinite axis line - rc) bounds it.
    """
    ax, ay, az = a[0] - c[0], a[1] - c[1], a[2] - c[2]
    bx, by, bz = b[0] - c[0], b[1] - c[1], b[2] - c[2]
    if kind == "box":
        hx, hy, hz = dims
        s = 0.0
        for k, h in ((0, hx), (1, hy), (2, hz)):
            u = R[k] * ax + R[k + 3] * ay + R[k + 6] * az
            v = R[k] * bx + R[k + 3] * by + R[k + 6] * bz
            lo, hi = (u, v) if u < v else (v, u)
            if lo > h:
                s += (lo - h) * (lo - h)
            elif hi < -h:
                s += (hi + h) * (hi + h)
        return math.sqrt(s)
    rc, h = dims
    zx, zy, zz = R[2], R[5], R[8]
    ta = ax * zx + ay * zy + az * zz
    tb = bx * zx + by * zy + bz * zz
    lo, hi = (ta, tb) if ta < tb else (tb, ta)
    axial = lo - h if lo > h else (-h - hi if hi < -h else 0.0)
    # the segment's distance to the axis line: its perpendicular parts w(s) = wa + s (wb - wa), s in [0, 1]
    wax, way, waz = ax - ta * zx, ay - ta * zy, az - ta * zz
    dx, dy, dz = bx - tb * zx - wax, by - tb * zy - way, bz - tb * zz - waz
    den = dx * dx + dy * dy + dz * dz
    s = 0.0 if den == 0.0 else -(wax * dx + way * dy + waz * dz) / den
    s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
    px, py, pz = wax + s * dx, way + s * dy, waz + s * dz
    radial = math.sqrt(px * px + py * py + pz * pz) - rc
    return axial if axial > radial else radial


class StaticObstacle:
    """A world-frame mesh as a static fcl object, with its axis-aligned bounds (lo, hi)."""

    __slots__ = ("name", "obj", "lo", "hi")

    def __init__(self, name: str, mesh: trimesh.Trimesh):
        self.name = name
        self.obj = world_object(mesh)
        self.lo = tuple(float(v) for v in mesh.bounds[0])
        self.hi = tuple(float(v) for v in mesh.bounds[1])


class Placement:
    """The robot's parts at one configuration, from its link frames (``ik.kinematics.frame_poses``).

    The shaft's centre line (``root``, the frame-6 end; ``tip``; unit ``axis``; the shaft
    frame's rotation ``shaft_rotation``, row-major) is computed at once; the centre of each
    link's bounding sphere (``link_centres``), a part's centre, pose, axis segment and fcl
    transform only when a check first asks for them (most parts are near nothing)."""

    __slots__ = (
        "frames",
        "shaft_rotation",
        "axis",
        "root",
        "tip",
        "_local_link_centres",
        "_link_centres",
        "_centres",
        "_segments",
        "_transforms",
        "_poses",
    )

    def __init__(self, frames, shaft: RobotPart, tool_length_m: float, local_link_centres):
        self.frames = frames
        R6, o6 = frames[6]
        shaft_pose = compose(R6, o6, shaft.local_R, shaft.local_p)
        Rs = shaft_pose[0]
        self.shaft_rotation = Rs
        self.axis = u = (Rs[2], Rs[5], Rs[8])  # shaft axis (z of its shape frame) = tool direction
        L = tool_length_m
        self.root = o6
        self.tip = (o6[0] + L * u[0], o6[1] + L * u[1], o6[2] + L * u[2])
        self._local_link_centres = local_link_centres
        self._link_centres: list[Vec3] | None = None
        self._centres: dict[RobotPart, Vec3] = {}
        self._segments: dict[RobotPart, tuple[Vec3, Vec3]] = {}
        self._transforms: dict[RobotPart, fcl.Transform] = {}
        self._poses: dict[RobotPart, tuple] = {shaft: shaft_pose}  # what pose(shaft) computes

    @property
    def link_centres(self) -> list[Vec3]:
        """The centre of each link's bounding sphere in the base frame (computed on first use)."""
        centres = self._link_centres
        if centres is None:
            centres = []
            for j in range(7):
                R, o = self.frames[j]
                x, y, z = self._local_link_centres[j]
                centres.append(
                    (
                        o[0] + R[0] * x + R[1] * y + R[2] * z,
                        o[1] + R[3] * x + R[4] * y + R[5] * z,
                        o[2] + R[6] * x + R[7] * y + R[8] * z,
                    )
                )
            self._link_centres = centres
        return centres

    def centre(self, p: RobotPart):
        """The part's centre in the base frame."""
        c = self._centres.get(p)
        if c is None:
            R, o = self.frames[p.link]
            x, y, z = p.local_p
            c = (
                o[0] + R[0] * x + R[1] * y + R[2] * z,
                o[1] + R[3] * x + R[4] * y + R[5] * z,
                o[2] + R[6] * x + R[7] * y + R[8] * z,
            )
            self._centres[p] = c
        return c

    def segment(self, p: RobotPart):
        """The ends of the part's axis segment (``RobotPart.seg``) in the base frame."""
        w = self._segments.get(p)
        if w is None:
            if p.seg is None:
                raise ValueError(f"{p.name} is a box: it has no axis segment")
            R, o = self.frames[p.link]
            (ax, ay, az), (bx, by, bz) = p.seg
            w = (
                (
                    o[0] + R[0] * ax + R[1] * ay + R[2] * az,
                    o[1] + R[3] * ax + R[4] * ay + R[5] * az,
                    o[2] + R[6] * ax + R[7] * ay + R[8] * az,
                ),
                (
                    o[0] + R[0] * bx + R[1] * by + R[2] * bz,
                    o[1] + R[3] * bx + R[4] * by + R[5] * bz,
                    o[2] + R[6] * bx + R[7] * by + R[8] * bz,
                ),
            )
            self._segments[p] = w
        return w

    def pose(self, p: RobotPart):
        """The part's pose in the base frame: (rotation row-major 9-tuple, centre)."""
        w = self._poses.get(p)
        if w is None:
            R, o = self.frames[p.link]
            w = compose(R, o, p.local_R, p.local_p)
            self._poses[p] = w
        return w

    def transform(self, p: RobotPart) -> fcl.Transform:
        """The part's pose in the base frame as an fcl transform."""
        t = self._transforms.get(p)
        if t is None:
            R, o = self.pose(p)
            t = fcl.Transform(rotation_rows(R), o)
            self._transforms[p] = t
        return t

    def solid_gap(self, p: RobotPart, a, b, dims) -> float:
        """:func:`solid_segment_gap` of the segment a-b to the part's solid of ``dims``
        (``p.dims_env`` or ``p.dims_self``, not None)."""
        R, c = self.pose(p)
        return solid_segment_gap(p.kind, dims, R, c, a, b)
