"""The map from the Falcon's device frame to the robot's workspace (base) frame.

Pure math, no I/O. A point maps as::

    p_ws = offset_m + scale * P (p_dev - device_center_m)

where ``P`` is a signed axis permutation: workspace axis ``i`` is
``signs[i] * device axis axes[i]``. Velocities map with ``scale * P``.
Forces go the other way, from the workspace frame (where the twin computes
guidance) back to the device frame: ``F_dev = force_scale * P^T F_ws``
(``P`` is orthogonal, so ``P^T`` is its inverse). ``force_scale`` is kept
separate from ``scale`` on purpose: the operator should feel the newtons the
twin asks for, not newtons multiplied by the motion scale.

The default (:data:`DEFAULT_MAPPING`) is for an operator facing the Falcon
with the robot in front of them:

* push the grip in (device -z)  -> robot +x (away from the robot base, over the phantom);
* move the grip right (device +x) -> robot -y;
* lift the grip (device +y)       -> robot +z (up).

``P`` is then a proper rotation (det +1). The Falcon's workspace box
(x, y in +-60 mm, z 75..175 mm, centre (0, 0, 0.125) m) scaled by 1.5 becomes a
box of +-90 mm (y, z) by +-75 mm (x) centred on :data:`DEFAULT_WORKSPACE_CENTER_M`
= (0.18, 0.0, 0.16) m: just above the default phantom entry (the phantom spans
about x 0.16..0.20, y -0.05..0.05, z 0.04..0.14 m with its entry on top), and it
reaches down to z = 0.07 m inside the phantom. The twin may override it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics import WORKSPACE_CENTER_M

#: robot-base-frame point the centre of the Falcon's workspace maps to, m
DEFAULT_WORKSPACE_CENTER_M = (0.18, 0.0, 0.16)
#: default motion scale, workspace metres per device metre
DEFAULT_SCALE = 1.5


class MappingError(ValueError):
    """A workspace mapping that is not a valid signed permutation, scale or offset."""


def _vec3(v, what: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise MappingError(f"{what} must be 3 finite numbers, got {v!r}")
    return float(a[0]), float(a[1]), float(a[2])


@dataclass(frozen=True)
class WorkspaceMapping:
    """Device frame -> robot workspace frame (see the module docstring)."""

    scale: float = DEFAULT_SCALE
    offset_m: tuple[float, float, float] = DEFAULT_WORKSPACE_CENTER_M
    device_center_m: tuple[float, float, float] = WORKSPACE_CENTER_M
    axes: tuple[int, int, int] = (2, 0, 1)
    signs: tuple[int, int, int] = (-1, -1, 1)
    force_scale: float = 1.0

    def __post_init__(self) -> None:
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0):
            raise MappingError(f"scale must be a positive finite number, got {self.scale!r}")
        if not (
            isinstance(self.force_scale, (int, float)) and math.isfinite(self.force_scale) and self.force_scale >= 0
        ):
            raise MappingError(f"force_scale must be a non-negative finite number, got {self.force_scale!r}")
        object.__setattr__(self, "offset_m", _vec3(self.offset_m, "offset_m"))
        object.__setattr__(self, "device_center_m", _vec3(self.device_center_m, "device_center_m"))
        axes = tuple(self.axes)
        if sorted(axes) != [0, 1, 2] or not all(isinstance(a, int) for a in axes):
            raise MappingError(f"axes must be a permutation of (0, 1, 2), got {self.axes!r}")
        signs = tuple(self.signs)
        if len(signs) != 3 or any(s not in (1, -1) for s in signs):
            raise MappingError(f"signs must be three values of +1 or -1, got {self.signs!r}")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "signs", tuple(int(s) for s in signs))

    @property
    def rotation(self) -> np.ndarray:
        """The signed permutation P (3x3): v_ws = scale * P v_dev."""
        p = np.zeros((3, 3))
        for i, (a, s) in enumerate(zip(self.axes, self.signs, strict=True)):
            p[i, a] = s
        return p

    def to_workspace(self, position_device_m) -> np.ndarray:
        d = np.asarray(_vec3(position_device_m, "device position")) - self.device_center_m
        return np.asarray(self.offset_m) + self.scale * (self.rotation @ d)

    def to_device(self, position_workspace_m) -> np.ndarray:
        w = np.asarray(_vec3(position_workspace_m, "workspace position")) - self.offset_m
        return np.asarray(self.device_center_m) + self.rotation.T @ w / self.scale

    def velocity_to_workspace(self, velocity_device_m_s) -> np.ndarray:
        return self.scale * (self.rotation @ np.asarray(_vec3(velocity_device_m_s, "device velocity")))

    def force_to_device(self, force_workspace_n) -> np.ndarray:
        return self.force_scale * (self.rotation.T @ np.asarray(_vec3(force_workspace_n, "workspace force")))

    def force_to_workspace(self, force_device_n) -> np.ndarray:
        if self.force_scale == 0:
            return np.zeros(3)
        return self.rotation @ np.asarray(_vec3(force_device_n, "device force")) / self.force_scale


#: the documented default; the twin can pass its own WorkspaceMapping instead.
DEFAULT_MAPPING = WorkspaceMapping()


def parse_axes(spec: str) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """Parse an axis spec such as ``"-z,-x,+y"`` (workspace x, y, z in terms of
    device axes) into ``(axes, signs)``. Raises :class:`MappingError`."""
    parts = [p.strip().lower() for p in spec.split(",")]
    if len(parts) != 3:
        raise MappingError(f"axis spec {spec!r} must name three device axes, e.g. '-z,-x,+y'")
    axes, signs = [], []
    for p in parts:
        sign = -1 if p.startswith("-") else 1
        name = p.lstrip("+-")
        if name not in ("x", "y", "z") or len(p) - len(name) > 1:
            raise MappingError(f"axis {p!r} in {spec!r} is not one of +x, -x, +y, -y, +z, -z")
        axes.append("xyz".index(name))
        signs.append(sign)
    # the mapping validates the permutation
    m = WorkspaceMapping(axes=(axes[0], axes[1], axes[2]), signs=(signs[0], signs[1], signs[2]))
    return m.axes, m.signs
