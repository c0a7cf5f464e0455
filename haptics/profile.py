"""The stiffness profile of the paper's field (section 3.1, last paragraph of section 3).

"Low outside and rising linearly up to the entry point (feels like a funnel), highest and
constant at the entry point and through the phantom's flesh, somewhat lower and constant
inside the kidney (feels like a tube with firm walls). A slight pull along the optimal
path makes the force close to, but not exactly, proportional to the user's error."

Per demonstration point n (eq. 20's S_n and phi0_n), with ``s_n`` the signed arc length
from where the demonstration crosses the port plane (negative before it):

- ``s_n < 0`` (outside the body): ``S_n = S_far + (S_port - S_far) max(0, 1 + s_n / L_f)``,
  the funnel of length ``L_f``;
- ``s_n >= 0`` and outside the kidney (the port and the tissue): ``S_n = S_port``;
- inside the kidney: ``S_n = S_kidney``;
- ``phi0_n = -pull_n * s_n``: the potential falls along the path, so near the path the
  force has a component of about ``pull_n`` toward the target.

The geometry reaches this module as a :class:`FieldGeometry` (plain numbers and one
membership callable) so that ``haptics`` stays free of the scene's I/O; build it from a
``twin.scene.Scene`` with :func:`geometry_from_scene` (duck-typed, no import of twin).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class _PortLike(Protocol):
    @property
    def center_m(self) -> npt.ArrayLike: ...
    @property
    def axis(self) -> npt.ArrayLike: ...


class _MeshLike(Protocol):
    @property
    def vertices(self) -> npt.ArrayLike: ...
    @property
    def faces(self) -> npt.ArrayLike: ...


class _SceneMeshLike(Protocol):
    @property
    def mesh(self) -> _MeshLike: ...


class SceneLike(Protocol):
    """What :func:`geometry_from_scene` reads of a ``twin.scene.Scene``: its port and its kidney mesh."""

    @property
    def port(self) -> _PortLike: ...
    @property
    def kidney(self) -> _SceneMeshLike: ...


@dataclass(frozen=True)
class StiffnessProfile:
    """The profile's parameters (SI): stiffness N/m, lengths m, pull N, damping N s/m."""

    far_n_per_m: float = 100.0
    port_n_per_m: float = 600.0
    kidney_n_per_m: float = 350.0
    funnel_length_m: float = 0.040
    pull_n: float = 0.15
    damping_n_s_per_m: float = 2.0

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"StiffnessProfile.{name} must be a finite number >= 0, got {v!r}")
        if self.funnel_length_m <= 0:
            raise ValueError("StiffnessProfile.funnel_length_m must be > 0")
        if self.port_n_per_m <= 0:
            raise ValueError("StiffnessProfile.port_n_per_m must be > 0")


@dataclass(frozen=True)
class FieldGeometry:
    """What the profile needs from the scene: the port (centre, unit axis into the body) and
    an inside-the-kidney test ``(M, 3) -> (M,) bool``. ``key`` identifies the geometry in
    cache keys (e.g. a hash of the kidney mesh)."""

    port_center_m: tuple[float, float, float]
    port_axis: tuple[float, float, float]
    inside_kidney: Callable[[FloatArray], npt.NDArray[np.bool_]]
    key: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.port_center_m, dtype=float)
        a = np.asarray(self.port_axis, dtype=float)
        if c.shape != (3,) or a.shape != (3,) or not (np.all(np.isfinite(c)) and np.all(np.isfinite(a))):
            raise ValueError("FieldGeometry needs a finite (3,) port centre and axis")
        norm = float(np.linalg.norm(a))
        if abs(norm - 1.0) > 1e-6:
            raise ValueError(f"FieldGeometry.port_axis must be a unit vector, its norm is {norm}")
        if not callable(self.inside_kidney):
            raise ValueError("FieldGeometry.inside_kidney must be callable")
        object.__setattr__(self, "port_center_m", tuple(float(v) for v in c))
        object.__setattr__(self, "port_axis", tuple(float(v) for v in a))


def winding_number(vertices: npt.ArrayLike, faces: npt.ArrayLike, points: npt.ArrayLike) -> FloatArray:
    """Generalised winding number (M,) of a closed triangle mesh at ``points`` (M, 3): the
    solid angle of every triangle (Van Oosterom and Strackee) summed over 4 pi. About 1
    inside a closed, outward-oriented mesh, 0 outside."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.intp)
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    out = np.empty(pts.shape[0])
    tri = v[f]  # (F, 3, 3)
    step = max(1, (1 << 17) // max(1, f.shape[0]))  # ~10 MB of work arrays per chunk
    for lo in range(0, pts.shape[0], step):
        p = pts[lo : lo + step, None, None, :]
        r = tri[None, :, :, :] - p  # (m, F, 3, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("mfi,mfi->mf", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("mfi,mfi->mf", a, b) * lc
            + np.einsum("mfi,mfi->mf", b, c) * la
            + np.einsum("mfi,mfi->mf", c, a) * lb
        )
        out[lo : lo + step] = np.sum(np.arctan2(det, den), axis=1) / (2.0 * np.pi)
    return out


def geometry_from_scene(scene: SceneLike) -> FieldGeometry:
    """Adapter: a :class:`FieldGeometry` from a ``twin.scene.Scene`` (its ``port`` and the
    kidney mesh's vertices and faces, tested by :func:`winding_number`). The key hashes the
    port and the kidney mesh."""
    port = scene.port
    mesh = scene.kidney.mesh
    vertices = np.asarray(mesh.vertices, dtype=float).copy()
    faces = np.asarray(mesh.faces, dtype=np.intp).copy()
    h = hashlib.sha256()
    for arr in (port.center_m, port.axis, vertices, faces):
        h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())

    def inside_kidney(points: FloatArray) -> npt.NDArray[np.bool_]:
        inside: npt.NDArray[np.bool_] = winding_number(vertices, faces, points) > 0.5
        return inside

    return FieldGeometry(_vec3(port.center_m), _vec3(port.axis), inside_kidney, key=h.hexdigest())


def _vec3(value: npt.ArrayLike) -> tuple[float, float, float]:
    x, y, z = np.asarray(value, dtype=float).tolist()
    return float(x), float(y), float(z)


def signed_arc_from_port(path: np.ndarray, geometry: FieldGeometry, name: str = "demonstration") -> np.ndarray:
    """Signed arc length (M,) of each path point from the first crossing of the port plane
    (``(p - c) . axis = 0``), negative before it. The path must start outside the body
    and cross the plane."""
    p = np.asarray(path, dtype=float)
    c = np.asarray(geometry.port_center_m)
    a = np.asarray(geometry.port_axis)
    h = (p - c) @ a
    if h[0] >= 0.0:
        raise ValueError(
            f"{name} starts at or inside the port plane ({h[0] * 1e3:.2f} mm deep): "
            "demonstrations must start outside the body"
        )
    inside = np.nonzero(h >= 0.0)[0]
    if inside.size == 0:
        raise ValueError(
            f"{name} never crosses the port plane (deepest point {h.max() * 1e3:.2f} mm): it does not enter the body"
        )
    i = int(inside[0])
    seg = np.sqrt(np.sum(np.diff(p, axis=0) ** 2, axis=1))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    frac = -h[i - 1] / (h[i] - h[i - 1])
    s_port = s[i - 1] + frac * (s[i] - s[i - 1])
    arc: FloatArray = s - s_port
    return arc


def point_parameters(
    path: np.ndarray, geometry: FieldGeometry, profile: StiffnessProfile, name: str = "demonstration"
) -> tuple[np.ndarray, np.ndarray]:
    """(S_n, phi0_n) for the re-sampled points of one demonstration (module docstring)."""
    s = signed_arc_from_port(path, geometry, name)
    pr = profile
    stiff = np.empty(s.shape)
    outside = s < 0.0
    ramp = np.clip(1.0 + s[outside] / pr.funnel_length_m, 0.0, 1.0)
    stiff[outside] = pr.far_n_per_m + (pr.port_n_per_m - pr.far_n_per_m) * ramp
    if np.any(~outside):
        in_kidney = np.asarray(geometry.inside_kidney(np.asarray(path)[~outside]), dtype=bool)
        stiff[~outside] = np.where(in_kidney, pr.kidney_n_per_m, pr.port_n_per_m)
    phi0 = -pr.pull_n * s
    return stiff, phi0
