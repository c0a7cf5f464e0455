"""Collision and visual shapes of the Meca500 R3 and its tool, per link, in MDH link frames.

One description serves the URDF generator (``twin/assets_build/urdf.py``), the
pybullet twin and the safety gate (python-fcl). Every shape is a primitive
with its own frame: ``transform`` (4x4) places the shape frame in the link's
modified-DH frame (``ik.params.MDH``, Craig convention; link ``i`` moves with
frame ``i``, link 0 is the fixed base). Cylinders and capsules are centred on
their shape frame with their axis along its z axis, as in python-fcl:

=========  ============================================  ======================
kind       size (metres)                                  fcl object
=========  ============================================  ======================
box        (x, y, z) full extents                          ``fcl.Box(x, y, z)``
cylinder   (radius, length)                                ``fcl.Cylinder(r, l)``
capsule    (radius, length of the cylindrical part)        ``fcl.Capsule(r, l)``
sphere     (radius,)                                       ``fcl.Sphere(r)``
=========  ============================================  ======================

A shape's pose in the robot base frame is ``Meca500.frames(q)[link] @ shape.transform``.

Proportions follow the real arm (135 mm base-to-shoulder, 135 mm upper arm,
38 mm elbow offset, 120 mm forearm, 70 mm wrist-to-flange); radii are
estimates of the housings. Neighbouring links overlap at their joints by
design: a collision checker must skip the pairs in :data:`ADJACENT_PAIRS`.

The tool (:func:`tool_shapes`) is fixed to link 6: a small holder block at the
flange and the straight shaft from the frame-6 origin to the tip along the
tool direction of the MDH tool row (``-y`` of frame 6 for alpha_6 = -90 deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh

from ik.params import MDH, TOOL_A_M, TOOL_ALPHA_RAD

KINDS = ("box", "cylinder", "capsule", "sphere")
#: Link index of the tool's shapes (fixed to the flange).
TOOL_LINK = 6


@dataclass(frozen=True)
class Shape:
    """One primitive on one link. ``transform``: shape frame in the link's MDH frame."""

    name: str
    link: int
    kind: str
    size: tuple[float, ...]
    transform: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"shape {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}")
        n = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}[self.kind]
        if len(self.size) != n or not all(math.isfinite(s) and s > 0 for s in self.size):
            raise ValueError(f"shape {self.name!r}: a {self.kind} needs {n} positive sizes, got {self.size}")
        T = np.array(self.transform, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"shape {self.name!r}: transform must be 4x4")
        T.setflags(write=False)
        object.__setattr__(self, "transform", T)

    def mesh(self, sections: int = 24) -> trimesh.Trimesh:
        """A watertight triangle mesh of the shape, in the link frame."""
        if self.kind == "box":
            m = trimesh.creation.box(extents=self.size)
        elif self.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=self.size[0], height=self.size[1], sections=sections)
        elif self.kind == "capsule":
            m = trimesh.creation.capsule(height=self.size[1], radius=self.size[0], count=[sections, sections // 2])
        else:
            m = trimesh.creation.icosphere(subdivisions=2, radius=self.size[0])
        m.apply_transform(self.transform)
        return m

    def fcl_geometry(self):
        """The python-fcl primitive (in the shape frame; pose it with ``link_T @ transform``)."""
        import fcl

        if self.kind == "box":
            return fcl.Box(*self.size)
        if self.kind == "cylinder":
            return fcl.Cylinder(self.size[0], self.size[1])
        if self.kind == "capsule":
            return fcl.Capsule(self.size[0], self.size[1])
        return fcl.Sphere(self.size[0])


def _T(xyz=(0.0, 0.0, 0.0), axis: str = "z") -> np.ndarray:
    """Translation ``xyz``, with the shape's z axis turned onto the link's ``axis`` (x, y or z)."""
    T = np.eye(4)
    if axis == "x":
        T[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # RotY(+90): z -> x
    elif axis == "y":
        T[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # RotX(-90): z -> y
    elif axis != "z":
        raise ValueError(f"axis must be x, y or z, got {axis!r}")
    T[:3, 3] = xyz
    return T


_D1 = MDH[0].d_m  # base to shoulder (0.135)
_A2 = MDH[2].a_m  # upper arm (0.135)
_A3 = MDH[3].a_m  # elbow offset (0.038)
_D4 = MDH[3].d_m  # forearm (0.120)
_D6 = MDH[5].d_m  # wrist to flange (0.070)

#: Robot link shapes. Frame notes (from the MDH table): frame 1 at the shoulder
#: height with z up; joint 2's axis is y of frame 1; the upper arm runs along x
#: of frame 2; frame 4 sits at the wrist centre with the forearm along its z
#: (back toward the elbow is -z); the flange (frame 6) is 70 mm from the wrist
#: centre along y of frame 5.
LINK_SHAPES: tuple[Shape, ...] = (
    # link 0: base housing on the table (z = 0 is the base's underside)
    Shape("base", 0, "box", (0.130, 0.110, 0.080), _T((-0.015, 0.0, 0.040))),
    Shape("base_collar", 0, "cylinder", (0.045, 0.012), _T((0.0, 0.0, 0.086))),
    # link 1: shoulder column and the joint-2 housing
    Shape("shoulder_column", 1, "cylinder", (0.040, 0.047), _T((0.0, 0.0, -0.0225 - 0.006))),
    Shape("shoulder_housing", 1, "cylinder", (0.036, 0.090), _T((0.0, 0.0, 0.0), "y")),
    # link 2: upper arm from the shoulder to the elbow
    Shape("upper_arm", 2, "capsule", (0.028, _A2), _T((_A2 / 2.0, 0.0, 0.0), "x")),
    # link 3: elbow housing, the 38 mm offset, and the joint-4 bearing
    Shape("elbow_housing", 3, "cylinder", (0.030, 0.080), _T((0.0, 0.0, 0.0), "z")),
    Shape("elbow_offset", 3, "box", (_A3 + 0.030, 0.050, 0.056), _T((_A3 / 2.0, 0.012, 0.0))),
    Shape("forearm_root", 3, "cylinder", (0.027, 0.050), _T((_A3, 0.035, 0.0), "y")),
    # link 4: forearm tube up to the wrist fork
    Shape("forearm", 4, "cylinder", (0.024, 0.060), _T((0.0, 0.0, -_D4 + 0.060 + 0.030))),
    # link 5: wrist housing (joint-5 axis = z of frame 5) and the wrist-to-flange body
    Shape("wrist_housing", 5, "cylinder", (0.024, 0.052), _T((0.0, 0.0, 0.0), "z")),
    Shape(
        "wrist_body",
        5,
        "cylinder",
        (0.021, _D6 - 0.016 - 0.012),
        _T((0.0, 0.012 + (_D6 - 0.016 - 0.012) / 2.0, 0.0), "y"),
    ),
    # link 6: the flange disc, its face 6 mm behind the frame-6 origin (room for the holder)
    Shape("flange", 6, "cylinder", (0.020, 0.010), _T((0.0, 0.0, -0.011))),
)

#: Link pairs whose shapes overlap at a joint by construction (skip in self-collision checks).
ADJACENT_PAIRS: frozenset[tuple[int, int]] = frozenset({(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (3, 5), (4, 6)})

#: Holder block around the shaft's root (frame 6): x, along the tool, z extents.
HOLDER_SIZE_M = (0.016, 0.024, 0.012)


def tool_direction_frame6() -> np.ndarray:
    """Unit direction of the tool in frame 6, from the MDH tool row: (0, sin a6, -cos a6)."""
    d = np.array([0.0, math.sin(TOOL_ALPHA_RAD), -math.cos(TOOL_ALPHA_RAD)])
    d[np.abs(d) < 1e-15] = 0.0
    return d


def _along_tool(center_dist: float) -> np.ndarray:
    """Shape frame at ``center_dist`` along the tool: z along the tool, x along x of frame 6."""
    d = tool_direction_frame6()
    x = np.array([1.0, 0.0, 0.0])  # the tool direction (0, sin a6, -cos a6) is always normal to x6
    T = np.eye(4)
    T[:3, 0] = x
    T[:3, 1] = np.cross(d, x)
    T[:3, 2] = d
    T[:3, 3] = np.array([TOOL_A_M, 0.0, 0.0]) + center_dist * d
    return T


def tool_shapes(tool_length_m: float, tool_diameter_m: float) -> tuple[Shape, Shape]:
    """(holder, shaft) on link 6. The shaft is a cylinder from the frame-6 origin to the tip."""
    if not (math.isfinite(tool_length_m) and tool_length_m > 0):
        raise ValueError(f"tool_length_m must be positive, got {tool_length_m}")
    if not (math.isfinite(tool_diameter_m) and 0 < tool_diameter_m < HOLDER_SIZE_M[0]):
        raise ValueError(f"tool_diameter_m must be positive and thinner than the holder, got {tool_diameter_m}")
    hx, hl, hz = HOLDER_SIZE_M
    holder_T = _along_tool(hl / 2.0 - 0.004)  # 4 mm of holder behind the shaft root, the rest clamps the shaft
    holder = Shape("tool_holder", TOOL_LINK, "box", (hx, hz, hl), holder_T)
    shaft = Shape(
        "tool_shaft", TOOL_LINK, "cylinder", (tool_diameter_m / 2.0, tool_length_m), _along_tool(tool_length_m / 2.0)
    )
    return holder, shaft


def robot_shapes(tool_length_m: float, tool_diameter_m: float) -> tuple[Shape, ...]:
    """All link shapes plus the tool's holder and shaft."""
    return LINK_SHAPES + tool_shapes(tool_length_m, tool_diameter_m)


def link_shapes(link: int) -> tuple[Shape, ...]:
    """The robot shapes on one link (0 = base .. 6 = flange), without the tool."""
    if not 0 <= int(link) <= 6:
        raise ValueError(f"link must be 0..6, got {link}")
    return tuple(s for s in LINK_SHAPES if s.link == int(link))


def posed_meshes(frames, shapes) -> dict[str, trimesh.Trimesh]:
    """Meshes of ``shapes`` placed in the base frame by ``frames`` (e.g. ``Meca500.frames(q)``)."""
    out = {}
    for s in shapes:
        m = s.mesh()
        m.apply_transform(np.asarray(frames[s.link]))
        out[s.name] = m
    return out
