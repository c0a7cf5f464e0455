"""Small exact mesh queries on trimesh meshes, in numpy (no rtree/embree needed).

- :func:`inside`: generalised winding number point-in-mesh test for watertight meshes.
- :func:`segment_crossings`: where a segment crosses a mesh surface, with the
  surface normal there (for the tool-to-kidney-surface angle, paper section 4.2).
- :func:`segment_triangle_intersections`: the Moller-Trumbore segment-triangle test on many
  triangles at once (under :func:`segment_crossings` and the safety gate's surface queries).
- :func:`surface_angle_rad`: angle between a line and a surface (0 = grazing, pi/2 = normal).
- :func:`fcl_bvh`: a python-fcl BVH of a mesh; :func:`mesh_distance`: minimum distance between
  two meshes (python-fcl), 0 if they touch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


def winding_number(mesh: trimesh.Trimesh, points) -> np.ndarray:
    """Generalised winding number of each point (1 inside a closed outward mesh, 0 outside)."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    tri = mesh.triangles  # (F, 3, 3)
    out = np.empty(len(pts))
    chunk = max(1, 2_000_000 // max(1, len(tri)))
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk]
        a = tri[None, :, 0, :] - p[:, None, :]
        b = tri[None, :, 1, :] - p[:, None, :]
        c = tri[None, :, 2, :] - p[:, None, :]
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        det = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ijk,ijk->ij", a, b) * lc
            + np.einsum("ijk,ijk->ij", b, c) * la
            + np.einsum("ijk,ijk->ij", c, a) * lb
        )
        out[s : s + chunk] = 2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * np.pi)
    return out


def inside(mesh: trimesh.Trimesh, points) -> np.ndarray:
    """Boolean array: is each point inside the closed mesh."""
    return winding_number(mesh, points) > 0.5


@dataclass(frozen=True)
class Crossing:
    """A segment crossing a surface: the point, the distance along the segment, the outward normal."""

    point: np.ndarray
    distance_m: float
    normal: np.ndarray


def segment_triangle_intersections(origin, direction, v0, e1, e2):
    """Moller-Trumbore: the segment ``origin + t direction`` against many triangles at once.

    Each triangle is its first vertex ``v0`` and its edges ``e1 = v1 - v0``, ``e2 = v2 - v0``
    (arrays (F, 3)). Returns ``(t, u, v, ok)``, arrays (F,): the segment parameter ``t`` (in
    units of ``direction``), the barycentric ``u``, ``v`` of the line's meeting point with each
    triangle's plane, and ``ok`` where the line is not parallel to that plane. The segment hits
    a triangle where ``ok`` and ``u >= 0``, ``v >= 0``, ``u + v <= 1`` and t is within the
    segment; callers apply their own range of t and their own edge tolerance."""
    o = np.asarray(origin, dtype=float)
    d = np.asarray(direction, dtype=float)
    p = np.cross(d[None, :], e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o[None, :] - v0
    u = np.einsum("ij,ij->i", tv, p) * inv
    q = np.cross(tv, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    return t, u, v, ok


def segment_crossings(mesh: trimesh.Trimesh, p0, p1) -> list[Crossing]:
    """Every crossing of the segment p0 -> p1 with the mesh surface, ordered from p0."""
    p0 = np.asarray(p0, dtype=float)
    p1 = np.asarray(p1, dtype=float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    if length == 0.0:
        return []
    d = d / length
    tri = mesh.triangles
    t, u, v, ok = segment_triangle_intersections(p0, d, tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= length)
    idx = np.nonzero(hit)[0]
    order = idx[np.argsort(t[idx], kind="stable")]
    normals = mesh.face_normals
    out: list[Crossing] = []
    for i in order:
        if out and t[i] - out[-1].distance_m < 1e-9:
            continue  # the segment passes through an edge or vertex shared by several faces
        out.append(Crossing(p0 + t[i] * d, float(t[i]), normals[i].copy()))
    return out


def surface_angle_rad(direction, normal) -> float:
    """Angle between a line of ``direction`` and the surface of ``normal``: pi/2 - angle(line, normal)."""
    d = np.asarray(direction, dtype=float)
    n = np.asarray(normal, dtype=float)
    c = abs(float(d @ n)) / (np.linalg.norm(d) * np.linalg.norm(n))
    return float(np.pi / 2.0 - np.arccos(np.clip(c, 0.0, 1.0)))


def fcl_bvh(mesh: trimesh.Trimesh):
    """A python-fcl BVH (OBBRSS) model of the mesh's triangles (vertices in metres, already in
    the frame the model is used in).

    python-fcl pitfall: one ``fcl.BVHModel`` shared by two ``fcl.CollisionObject`` with
    different transforms gives wrong *distances* (the second object reports the first one's),
    so build one model per object."""
    import fcl

    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0 or not np.all(np.isfinite(vertices)):
        raise ValueError("an fcl BVH needs a mesh with faces and finite vertices")
    m = fcl.BVHModel()
    m.beginModel(len(vertices), len(faces))
    m.addSubModel(vertices, faces)
    m.endModel()
    return m


def mesh_distance(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Minimum distance between the two meshes' surfaces (0 when they intersect), via python-fcl.

    Surfaces only: a mesh wholly inside another is at a positive distance;
    combine with :func:`inside` to tell nesting from separation.
    """
    import fcl

    oa = fcl.CollisionObject(fcl_bvh(a), fcl.Transform())
    ob = fcl.CollisionObject(fcl_bvh(b), fcl.Transform())
    if fcl.collide(oa, ob, fcl.CollisionRequest(), fcl.CollisionResult()):
        return 0.0
    res = fcl.DistanceResult()
    return float(fcl.distance(oa, ob, fcl.DistanceRequest(), res))
