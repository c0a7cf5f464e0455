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
    frame's rotation ``shaft_rotation``, row-major) and the centre of each link's bounding
    sphere (``link_centres``) are computed at once; a part's centre, axis segment and fcl
    transform only when a check first asks for them (most parts are near nothing)."""

    __slots__ = (
        "frames",
        "shaft_rotation",
        "axis",
        "root",
        "tip",
        "link_centres",
        "_centres",
        "_segments",
        "_transforms",
    )

    def __init__(self, frames, shaft: RobotPart, tool_length_m: float, local_link_centres):
        self.frames = frames
        R6, o6 = frames[6]
        Rs, _ = compose(R6, o6, shaft.local_R, shaft.local_p)
        self.shaft_rotation = Rs
        self.axis = u = (Rs[2], Rs[5], Rs[8])  # shaft axis (z of its shape frame) = tool direction
        L = tool_length_m
        self.root = o6
        self.tip = (o6[0] + L * u[0], o6[1] + L * u[1], o6[2] + L * u[2])
        centres = []
        for j in range(7):
            R, o = frames[j]
            x, y, z = local_link_centres[j]
            centres.append(
                (
                    o[0] + R[0] * x + R[1] * y + R[2] * z,
                    o[1] + R[3] * x + R[4] * y + R[5] * z,
                    o[2] + R[6] * x + R[7] * y + R[8] * z,
                )
            )
        self.link_centres = centres
        self._centres: dict[RobotPart, Vec3] = {}
        self._segments: dict[RobotPart, tuple[Vec3, Vec3]] = {}
        self._transforms: dict[RobotPart, fcl.Transform] = {}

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

    def transform(self, p: RobotPart) -> fcl.Transform:
        """The part's pose in the base frame as an fcl transform."""
        t = self._transforms.get(p)
        if t is None:
            R, o = self.frames[p.link]
            R, o = compose(R, o, p.local_R, p.local_p)
            t = fcl.Transform(rotation_rows(R), o)
            self._transforms[p] = t
        return t
