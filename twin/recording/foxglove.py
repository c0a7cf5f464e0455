"""Foxglove's well-known schemas, JSON-encoded: so that a session opens in Foxglove or Lichtblick.

``foxglove.FrameTransforms`` on ``/tf``: one transform per URDF joint (parent link -> child link at
the recorded joint angles) plus ``tool_tip`` (the recorded tip, in the URDF's root frame), so the 3D
panel poses the robot from the URDF attachment; ``foxglove.PoseInFrame`` on ``/tip``
and ``/tip_target`` (the tip trail and where the trainee asked it to be). The JSON schemas below
are the subsets of Foxglove's schemas these records use (https://docs.foxglove.dev/docs/visualization/message-schemas).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

Quat = tuple[float, float, float, float]  # x, y, z, w
Vec3 = tuple[float, float, float]

_NUM = {"type": "number"}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
    "required": ["sec", "nsec"],
}
_VECTOR3 = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}, "required": ["x", "y", "z"]}
_QUATERNION = {
    "type": "object",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
    "required": ["x", "y", "z", "w"],
}
FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
}
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransforms",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": FRAME_TRANSFORM_SCHEMA}},
}
POSE_IN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VECTOR3, "orientation": _QUATERNION}},
    },
}


class UrdfError(ValueError):
    """A URDF the recorder cannot pose (the message names what is wrong)."""


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def quat_mul(a: Quat, b: Quat) -> Quat:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def quat_from_rpy(r: float, p: float, y: float) -> Quat:
    """URDF's fixed-axis roll-pitch-yaw (R = Rz(y) Ry(p) Rx(r)) as a quaternion."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(r / 2),
        math.sin(r / 2),
        math.cos(p / 2),
        math.sin(p / 2),
        math.cos(y / 2),
        math.sin(y / 2),
    )
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def quat_axis_angle(axis: Vec3, angle: float) -> Quat:
    s = math.sin(angle / 2)
    return (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2))


@dataclass(frozen=True)
class _Joint:
    name: str
    parent: str
    child: str
    xyz: Vec3
    rpy_quat: Quat
    axis: Vec3
    revolute: bool


def _floats(text: str | None, n: int, what: str) -> tuple[float, ...]:
    try:
        v = tuple(float(s) for s in (text or " ".join(["0"] * n)).split())
    except ValueError:
        raise UrdfError(f"{what} is not {n} numbers: {text!r}") from None
    if len(v) != n:
        raise UrdfError(f"{what} is not {n} numbers: {text!r}")
    return v


@dataclass(frozen=True)
class UrdfChain:
    """The revolute joints of a URDF, in file order, posed by a joint vector (the first six
    movable joints take q[0..5])."""

    joints: tuple[_Joint, ...]
    root: str
    last_link: str

    @classmethod
    def from_urdf(cls, data: bytes) -> UrdfChain:
        try:
            root = ET.fromstring(data)
        except ET.ParseError as exc:
            raise UrdfError(f"the URDF is not XML: {exc}") from None
        joints = []
        for j in root.iter("joint"):
            kind = j.get("type", "")
            parent, child = j.find("parent"), j.find("child")
            if parent is None or child is None:
                raise UrdfError(f"joint {j.get('name')!r} has no parent or child")
            origin = j.find("origin")
            xyz = _floats(origin.get("xyz") if origin is not None else None, 3, f"joint {j.get('name')!r} origin xyz")
            rpy = _floats(origin.get("rpy") if origin is not None else None, 3, f"joint {j.get('name')!r} origin rpy")
            ax = j.find("axis")
            axis = _floats(ax.get("xyz") if ax is not None else "1 0 0", 3, f"joint {j.get('name')!r} axis")
            n = math.sqrt(sum(a * a for a in axis)) or 1.0
            joints.append(
                _Joint(
                    j.get("name", ""),
                    parent.get("link", ""),
                    child.get("link", ""),
                    (xyz[0], xyz[1], xyz[2]),
                    quat_from_rpy(*rpy),
                    (axis[0] / n, axis[1] / n, axis[2] / n),
                    kind in ("revolute", "continuous"),
                )
            )
        if sum(j.revolute for j in joints) < 6:
            raise UrdfError(f"the URDF has {sum(j.revolute for j in joints)} revolute joints, the arm needs 6")
        children = {j.child for j in joints}
        roots = [j.parent for j in joints if j.parent not in children]
        last = [j for j in joints if j.revolute][5].child
        return cls(tuple(joints), roots[0] if roots else joints[0].parent, last)

    def frame_transforms(self, q: Sequence[float], t_ns: int, tip_m: Sequence[float] | None = None) -> dict[str, Any]:
        """``foxglove.FrameTransforms`` of every joint at ``q`` (and ``tool_tip`` in the base frame)."""
        stamp = _stamp(t_ns)
        out = []
        i = 0
        for j in self.joints:
            rot = j.rpy_quat
            if j.revolute and i < 6:
                rot = quat_mul(rot, quat_axis_angle(j.axis, float(q[i])))
                i += 1
            out.append(
                {
                    "timestamp": stamp,
                    "parent_frame_id": j.parent,
                    "child_frame_id": j.child,
                    "translation": {"x": j.xyz[0], "y": j.xyz[1], "z": j.xyz[2]},
                    "rotation": {"x": rot[0], "y": rot[1], "z": rot[2], "w": rot[3]},
                }
            )
        if tip_m is not None:
            out.append(
                {
                    "timestamp": stamp,
                    "parent_frame_id": self.root,
                    "child_frame_id": "tool_tip",
                    "translation": {"x": float(tip_m[0]), "y": float(tip_m[1]), "z": float(tip_m[2])},
                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                }
            )
        return {"transforms": out}


def pose_in_frame(p: Sequence[float], t_ns: int, frame_id: str) -> dict[str, Any]:
    """``foxglove.PoseInFrame`` of a point (identity orientation)."""
    return {
        "timestamp": _stamp(t_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
    }
