"""Geometry of the safety gate: fcl objects from trimesh meshes, shaft-vs-surface crossings,
the exact shaft-vs-port-collar test, bounding-volume gaps, segment distances, structure thickness.

Everything here is built once when the gate is constructed, except the small scalar
functions at the bottom, which are the gate's hot path (plain ``math`` on Python floats:
for 3-vectors numpy's per-call overhead costs more than the arithmetic). Every fcl object
here owns its geometry (see the python-fcl pitfall in :func:`twin.meshtools.fcl_bvh`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import fcl
import numpy as np
import trimesh

from ik import point_to_segment_distance

from ..meshtools import fcl_bvh, segment_triangle_intersections


class GeometryError(ValueError):
    """A mesh or shape handed to the gate cannot be used (not watertight, empty, not finite)."""


# --------------------------------------------------------------------------- fcl objects


def is_box(mesh: trimesh.Trimesh):
    """(True, extents, 4x4 pose) when the mesh is exactly an (oriented) box, else (False, None, None)."""
    if len(mesh.vertices) != 8 or len(mesh.faces) != 12:
        return False, None, None
    obb = mesh.bounding_box_oriented
    ext = np.asarray(obb.primitive.extents, float)
    if abs(float(np.prod(ext)) - float(mesh.volume)) > 1e-9 * max(1.0, float(np.prod(ext))) + 1e-15:
        return False, None, None
    return True, ext, np.asarray(obb.primitive.transform, float)


def world_object(mesh: trimesh.Trimesh) -> fcl.CollisionObject:
    """A static fcl object for a world-frame mesh: an exact ``fcl.Box`` when the mesh is a box
    (the table, the tissue block, the pleura), otherwise a BVH of its triangles (concave)."""
    ok, ext, T = is_box(mesh)
    if ok:
        return fcl.CollisionObject(fcl.Box(*ext), fcl.Transform(T[:3, :3], T[:3, 3]))
    return fcl.CollisionObject(fcl_bvh(mesh), fcl.Transform())


def prepared_mesh(mesh: trimesh.Trimesh, name: str) -> trimesh.Trimesh:
    """A copy of ``mesh`` checked to be a closed, outward-oriented volume (the parity tests
    and the surface normals need this)."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise GeometryError(f"mesh {name!r} is empty or not a trimesh.Trimesh")
    m = mesh.copy()
    if not np.all(np.isfinite(m.vertices)):
        raise GeometryError(f"mesh {name!r} has non-finite vertices")
    if not m.is_watertight:
        raise GeometryError(f"mesh {name!r} is not watertight; the gate needs closed surfaces")
    if m.volume < 0:
        m.invert()
    return m


# --------------------------------------------------------------------------- surfaces


@dataclass(frozen=True)
class SurfaceCrossing:
    """The shaft's centre line crossing a closed surface.

    ``s_m`` is the distance from the segment start (the frame-6 end of the shaft), ``entering``
    is True when the line goes from outside to inside, ``sin_angle`` is |u . n| (the sine of the
    angle between the shaft and the surface plane; 1 = perpendicular)."""

    surface: int
    s_m: float
    entering: bool
    sin_angle: float
    triangle: int
    point: tuple[float, float, float]


class SurfaceSet:
    """Several closed surfaces in one fcl BVH, for the shaft-centre-line crossing query.

    A thin probe capsule (radius ``probe_radius_m``) along the centre line is collided with
    the combined BVH to get candidate triangles (fcl reports one contact per intersecting
    triangle); each candidate is then tested exactly (Moeller-Trumbore on the segment, inclusive
    at the edges). Crossings of one surface at the same distance (a line through an edge or
    vertex hits several triangles) are merged; the normals of the crossing triangle give the
    direction (in/out) and the angle. If fcl returns as many contacts as it was allowed, the
    candidate list may be incomplete, and the query falls back to an exact scan of every
    triangle.
    """

    MAX_CONTACTS = 64

    def __init__(self, meshes: list[trimesh.Trimesh], names: list[str], probe_radius_m: float = 1e-5):
        if not meshes:
            raise GeometryError("SurfaceSet needs at least one mesh")
        self.names = list(names)
        verts, faces, owner = [], [], []
        offset = 0
        for i, m in enumerate(meshes):
            verts.append(np.asarray(m.vertices, dtype=float))
            faces.append(np.asarray(m.faces, dtype=np.int64) + offset)
            owner.append(np.full(len(m.faces), i, dtype=np.int64))
            offset += len(m.vertices)
        V = np.vstack(verts)
        F = np.vstack(faces)
        self._owner = np.concatenate(owner).tolist()
        tri = V[F]
        self._v0 = tri[:, 0, :].copy()
        self._e1 = tri[:, 1, :] - tri[:, 0, :]
        self._e2 = tri[:, 2, :] - tri[:, 0, :]
        n = np.cross(self._e1, self._e2)
        norm = np.linalg.norm(n, axis=1)
        norm[norm == 0.0] = 1.0
        self._n = n / norm[:, None]
        # One tuple of 12 floats per triangle for the scalar exact test.
        self._rows = np.hstack([self._v0, self._e1, self._e2, self._n]).tolist()
        self._bvh = fcl.CollisionObject(fcl_bvh(trimesh.Trimesh(V, F, process=False)), fcl.Transform())
        self.probe_radius_m = float(probe_radius_m)
        self._probe_len = -1.0
        self._probe = None
        self._req = fcl.CollisionRequest(num_max_contacts=self.MAX_CONTACTS, enable_contact=True)

    def _probe_for(self, length: float) -> fcl.CollisionObject:
        if self._probe is None or abs(length - self._probe_len) > 1e-12:
            self._probe = fcl.CollisionObject(fcl.Capsule(self.probe_radius_m, length), fcl.Transform())
            self._probe_len = length
        return self._probe

    def crossings(
        self, p0, p1, rotation: np.ndarray | Sequence[Sequence[float]] | None = None
    ) -> list[SurfaceCrossing]:
        """Crossings of the segment p0 -> p1 (3-tuples) with every surface, sorted by distance.

        ``rotation`` is any 3x3 rotation (array or row tuples) whose z axis is along p1 - p0
        (saves building one)."""
        dx, dy, dz = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        if length <= 0.0:
            return []
        if rotation is None:
            rotation = rotation_with_z((dx / length, dy / length, dz / length))
        probe = self._probe_for(length)
        middle = ((p0[0] + p1[0]) * 0.5, (p0[1] + p1[1]) * 0.5, (p0[2] + p1[2]) * 0.5)
        probe.setTransform(fcl.Transform(rotation, middle))
        res = fcl.CollisionResult()
        fcl.collide(self._bvh, probe, self._req, res)
        contacts = res.contacts
        if not contacts:
            return []
        if len(contacts) >= self.MAX_CONTACTS:
            cand = self._all_hits(p0, p1)
        else:
            cand = sorted({c.b1 if c.b1 >= 0 else c.b2 for c in contacts})
        return self._exact(p0, (dx, dy, dz), length, cand)

    def _all_hits(self, p0, p1) -> list[int]:
        o = np.asarray(p0, float)
        d = np.asarray(p1, float) - o
        t, u, v, ok = segment_triangle_intersections(o, d, self._v0, self._e1, self._e2)
        hit = ok & (t >= 0.0) & (t <= 1.0) & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1.0 + 1e-9)
        return np.nonzero(hit)[0].tolist()

    def _exact(self, p0, d, length, candidates) -> list[SurfaceCrossing]:
        """The candidates' exact test, one triangle at a time (the arithmetic of
        :func:`twin.meshtools.segment_triangle_intersections` on plain floats, which beat numpy
        for a few triangles), edges inclusive by 1e-9; then the merging of the class docstring."""
        ox, oy, oz = p0
        dx, dy, dz = d
        hits = []
        for k in candidates:
            v0x, v0y, v0z, ax, ay, az, bx, by, bz, nx, ny, nz = self._rows[k]
            px, py, pz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx
            det = ax * px + ay * py + az * pz
            if det == 0.0:
                continue  # segment in the triangle's plane: no transversal crossing
            inv = 1.0 / det
            tx, ty, tz = ox - v0x, oy - v0y, oz - v0z
            u = (tx * px + ty * py + tz * pz) * inv
            if u < -1e-9 or u > 1.0 + 1e-9:
                continue
            qx, qy, qz = ty * az - tz * ay, tz * ax - tx * az, tx * ay - ty * ax
            v = (dx * qx + dy * qy + dz * qz) * inv
            if v < -1e-9 or u + v > 1.0 + 1e-9:
                continue
            t = (bx * qx + by * qy + bz * qz) * inv
            if t < 0.0 or t > 1.0:
                continue
            dn = (dx * nx + dy * ny + dz * nz) / length
            hits.append((self._owner[k], t * length, dn, k, (ox + t * dx, oy + t * dy, oz + t * dz)))
        hits.sort(key=lambda h: (h[0], h[1]))
        out: list[SurfaceCrossing] = []
        i = 0
        while i < len(hits):
            j = i
            while j + 1 < len(hits) and hits[j + 1][0] == hits[i][0] and hits[j + 1][1] - hits[i][1] <= 1e-9:
                j += 1
            group = hits[i : j + 1]
            n_in = sum(1 for h in group if h[2] < 0.0)
            n_out = sum(1 for h in group if h[2] > 0.0)
            sin_a = min(abs(h[2]) for h in group)
            if n_in and n_out:
                # The line touches the surface tangentially at an edge or vertex: in and out at once.
                h = group[0]
                out.append(SurfaceCrossing(h[0], h[1], True, sin_a, h[3], h[4]))
                out.append(SurfaceCrossing(h[0], h[1], False, sin_a, h[3], h[4]))
            elif n_in or n_out:
                h = min(group, key=lambda g: abs(g[2]))
                out.append(SurfaceCrossing(h[0], h[1], n_in > 0, sin_a, h[3], h[4]))
            i = j + 1
        out.sort(key=lambda c: (c.s_m, not c.entering))
        return out


def estimate_thickness_m(mesh: trimesh.Trimesh, max_faces: int = 600, seed: int = 0) -> float:
    """The thinnest local wall of a closed mesh, estimated by casting rays inward from face
    centres along the inward normal to the next surface hit (the 'ray' thickness).

    The smallest value over up to ``max_faces`` faces (all faces if the mesh has fewer, else an
    even random subset plus the faces of the smallest-extent direction) is returned. The gate
    uses it to bound its sub-sampling step; it divides by two on top, so a modest under-sampling
    of the mesh's thinnest spot is covered."""
    m = mesh
    F = len(m.faces)
    tri = np.asarray(m.triangles)
    v0 = tri[:, 0, :]
    e1 = tri[:, 1, :] - v0
    e2 = tri[:, 2, :] - v0
    normals = np.asarray(m.face_normals)
    centres = tri.mean(axis=1)
    idx = np.arange(F)
    if F > max_faces:
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(F, size=max_faces, replace=False))
    extent = float(np.max(m.bounds[1] - m.bounds[0])) * 2.0 + 1.0
    best = math.inf
    for i in idx:
        o = centres[i] - normals[i] * 1e-9
        d = -normals[i] * extent
        t, u, v, ok = segment_triangle_intersections(o, d, v0, e1, e2)
        hit = ok & (t > 1e-12) & (t <= 1.0) & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0)
        hit[i] = False
        if np.any(hit):
            best = min(best, float(np.min(t[hit])) * extent)
    if not math.isfinite(best):
        raise GeometryError("could not estimate the thickness of a mesh (no inward ray hit a wall)")
    return best


# --------------------------------------------------------------------------- port collar


@dataclass(frozen=True)
class CollarTube:
    """The port's sheath collar as the solid round tube the gate judges it by.

    In port coordinates (``alpha`` = signed distance along ``axis`` from ``center_m``, positive
    into the body; ``rho`` = distance from the axis) the material is
    ``inner_radius_m <= rho <= outer_radius_m`` and ``axial_lo_m <= alpha <= axial_hi_m``; the bore
    ``rho < inner_radius_m`` is free. Built by :meth:`from_mesh`: the inner radius is the port's
    nominal sheath radius, the outer radius and the axial extent are those of the mesh's vertices
    (so the tube contains the mesh's outside; the mesh's faceted bore stands at most the sagitta of
    its chords, 29 um for the 32-gon of the default phantom, inside the nominal bore)."""

    center_m: tuple[float, float, float]
    axis: tuple[float, float, float]
    inner_radius_m: float
    outer_radius_m: float
    axial_lo_m: float
    axial_hi_m: float

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, center_m, axis, bore_radius_m: float, tol_m: float = 1e-6) -> CollarTube:
        """The tube of a collar mesh (base frame) around the port axis. GeometryError if the mesh
        reaches into the nominal bore (closer than ``bore_radius_m - tol_m`` to the axis)."""
        c = np.asarray(center_m, float)
        n = np.asarray(axis, float)
        n = n / np.linalg.norm(n)
        v = np.asarray(mesh.vertices, float) - c
        if len(v) == 0 or not np.all(np.isfinite(v)):
            raise GeometryError("the port collar mesh is empty or not finite")
        a = v @ n
        rho = np.linalg.norm(v - a[:, None] * n[None, :], axis=1)
        r_in = float(bore_radius_m)
        if float(rho.min()) < r_in - tol_m:
            raise GeometryError(
                f"the port collar mesh comes {float(rho.min()) * 1e3:.3f} mm from the port axis, inside the "
                f"{r_in * 1e3:.3f} mm sheath bore: it must be a ring around the port axis"
            )
        r_out = float(rho.max())
        if not (r_out > r_in and float(a.max()) > float(a.min())):
            raise GeometryError("the port collar mesh has no wall outside its bore")
        return cls(tuple(c.tolist()), tuple(n.tolist()), r_in, r_out, float(a.min()), float(a.max()))

    @property
    def thickness_m(self) -> float:
        """The collar's thinnest dimension: its height or its wall (outer minus inner radius)."""
        return min(self.axial_hi_m - self.axial_lo_m, self.outer_radius_m - self.inner_radius_m)

    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Axis-aligned bounding box (lo, hi) of the tube, exact for a round tube."""
        c, n, R = self.center_m, self.axis, self.outer_radius_m
        lo, hi = [], []
        for i in range(3):
            e = R * math.sqrt(max(0.0, 1.0 - n[i] * n[i]))
            p0, p1 = c[i] + self.axial_lo_m * n[i], c[i] + self.axial_hi_m * n[i]
            lo.append(min(p0, p1) - e)
            hi.append(max(p0, p1) + e)
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


class CollarCheck:
    """Does a shaft cylinder (flat ends) enter the material of a :class:`CollarTube`? Exact.

    Let S be the collar's slab (its axial extent) and C the shaft; C and S are convex, so C n S
    is convex and the distance to the port axis takes on it every value between its minimum and
    its maximum. The shaft penetrates the collar iff that range meets [inner, outer] radius: iff
    ``rho_max(C n S) > inner`` and ``rho_min(C n S) < outer``.

    ``rho_max``: rho is convex, so its maximum over C n S is at an extreme point, and every
    extreme point lies on the shaft's side surface, on one of four curves: the two end rims
    (circles, where they lie in S) and the two cuts of the side by the slab's faces (ellipses,
    where they lie within the shaft's length). On each curve, in the plane across the port axis,
    the point is ``(mu + A cos phi, mv + B sin phi)``; the critical points of its squared distance
    (the evolute condition; squared, a quartic in cos phi) lie at most one on each of at most three
    monotone pieces of the condition, each found by safeguarded Newton (:func:`_ellipse_arc_max`). The
    maximum over them and the arc ends in the allowed range of cos phi is exact (to rounding).

    The hot path does not need the roots. First, the centre line's distance from the axis at
    the two ends of the stretch that can reach the slab, plus the shaft radius, bounds
    ``rho_max`` (a shaft well inside the bore ends there, in about a microsecond). Then the
    distance of each curve's centre plus its largest semi-axis bounds ``rho_max`` (exact for a
    shaft pivoting about a point on the port axis), and the centre line's closest approach minus
    the shaft radius bounds ``rho_min`` from below. Only when those bounds do not decide are the
    critical points found; and only when the shaft also reaches beyond the outer radius (so that
    ``rho_min`` decides) is fcl asked whether the shaft cylinder meets the collar's outer solid
    cylinder (GJK, boolean).

    Touching is not penetrating: the material is taken shrunk by ``EPS_M`` (1 nm) on every side.
    """

    EPS_M = 1e-9

    def __init__(self, tube: CollarTube, shaft_length_m: float, shaft_radius_m: float):
        self.tube = tube
        self.length_m = L = float(shaft_length_m)
        self.radius_m = float(shaft_radius_m)
        self._c = tube.center_m
        self._n = n = tube.axis
        eps = self.EPS_M
        self._a0 = tube.axial_lo_m + eps
        self._a1 = tube.axial_hi_m - eps
        self._rin = tube.inner_radius_m + eps
        self._rout = tube.outer_radius_m - eps
        # A unit vector across the axis, for a shaft parallel to it.
        helper = (1.0, 0.0, 0.0) if abs(n[0]) < 0.9 else (0.0, 1.0, 0.0)
        h = sum(x * y for x, y in zip(helper, n, strict=True))
        d0 = tuple(x - h * y for x, y in zip(helper, n, strict=True))
        nd = math.sqrt(sum(x * x for x in d0))
        self._d0 = tuple(x / nd for x in d0)
        self.lo, self.hi = tube.bounds()
        mid = 0.5 * (tube.axial_lo_m + tube.axial_hi_m)
        self._outer = fcl.CollisionObject(
            fcl.Cylinder(tube.outer_radius_m, tube.axial_hi_m - tube.axial_lo_m),
            fcl.Transform(rotation_with_z(n), np.array([self._c[i] + mid * n[i] for i in range(3)])),
        )
        self._shaft = fcl.CollisionObject(fcl.Cylinder(self.radius_m, L), fcl.Transform())
        self._req = fcl.CollisionRequest()

    # The four curves, each as (mu, mv, A, B, x_lo, x_hi): the point (mu + A x, mv + B y) with
    # x = cos phi in [x_lo, x_hi], y = +-sin phi, in the port-axis plane basis (d, e2).
    def _curves(self, root, u):
        c, n, r, L = self._c, self._n, self.radius_m, self.length_m
        a0, a1 = self._a0, self._a1
        vx, vy, vz = root[0] - c[0], root[1] - c[1], root[2] - c[2]
        alpha_o = vx * n[0] + vy * n[1] + vz * n[2]
        px, py, pz = vx - alpha_o * n[0], vy - alpha_o * n[1], vz - alpha_o * n[2]
        k = u[0] * n[0] + u[1] * n[1] + u[2] * n[2]
        qx, qy, qz = u[0] - k * n[0], u[1] - k * n[1], u[2] - k * n[2]
        s = math.sqrt(qx * qx + qy * qy + qz * qz)
        if s > 1e-12:
            dx, dy, dz = qx / s, qy / s, qz / s
        else:
            dx, dy, dz = self._d0
        # e2 = n x d
        ex, ey, ez = n[1] * dz - n[2] * dy, n[2] * dx - n[0] * dz, n[0] * dy - n[1] * dx
        pd = px * dx + py * dy + pz * dz
        pe = px * ex + py * ey + pz * ez
        rs = r * s
        out = []
        # End rims at t = 0 and t = L: alpha = alpha_e - rs x must be within [a0, a1].
        for t_e in (0.0, L):
            alpha_e = alpha_o + t_e * k
            if rs > 1e-15:
                lo, hi = (alpha_e - a1) / rs, (alpha_e - a0) / rs
            elif a0 <= alpha_e <= a1:
                lo, hi = -1.0, 1.0
            else:
                continue
            lo, hi = max(lo, -1.0), min(hi, 1.0)
            if lo <= hi:
                out.append((pd + t_e * s, pe, r * k, r, lo, hi))
        # Cuts of the side by the slab faces alpha = a: t = (a - alpha_o + rs x) / k within [0, L].
        # (For a shaft across the axis, |k| tiny, the cuts are the side's straight lines, whose
        # extreme points are on the rims: skipped.)
        if abs(k) >= 1e-9:
            for a in (a0, a1):
                if rs > 1e-15:
                    x0, xl = (alpha_o - a) / rs, (k * L + alpha_o - a) / rs
                    lo, hi = (x0, xl) if x0 <= xl else (xl, x0)
                else:
                    t = (a - alpha_o) / k
                    if not 0.0 <= t <= L:
                        continue
                    lo, hi = -1.0, 1.0
                lo, hi = max(lo, -1.0), min(hi, 1.0)
                if lo <= hi:
                    out.append((pd + (a - alpha_o) * s / k, pe, r / k, r, lo, hi))
        # Centre line's closest approach to the axis over the t where the shaft can reach the slab.
        if abs(k) > 1e-15:
            t_lo, t_hi = (a0 - rs - alpha_o) / k, (a1 + rs - alpha_o) / k
            if t_lo > t_hi:
                t_lo, t_hi = t_hi, t_lo
            t_lo, t_hi = max(t_lo, 0.0), min(t_hi, L)
        elif a0 - rs <= alpha_o <= a1 + rs:
            t_lo, t_hi = 0.0, L
        else:
            t_lo, t_hi = 1.0, 0.0
        if t_lo <= t_hi:
            t = -pd / s if s > 1e-12 else t_lo
            t = t_lo if t < t_lo else (t_hi if t > t_hi else t)
            centre_min = math.hypot(pd + t * s, pe)
        else:
            centre_min = math.inf
        return out, centre_min

    def max_radius(self, root, u) -> float | None:
        """Exact largest distance from the port axis of the shaft's points within the collar's
        axial extent (shrunk by ``EPS_M``); None when the shaft does not reach that extent."""
        curves, _ = self._curves(root, u)
        if not curves:
            return None
        return max(_ellipse_arc_max(*cv) for cv in curves)

    def penetration(self, root, u) -> float | None:
        """None when the shaft (root, unit direction u) stays out of the collar's material; else
        the largest distance from the port axis it reaches within the collar's height (m)."""
        # Fast path (the shaft through the bore, or nowhere near the collar): the centre line over
        # the t where the shaft can reach the slab, within the bore by the shaft radius (rho is
        # convex along the line: its ends decide), or beyond the outer wall.
        c, n, r, L = self._c, self._n, self.radius_m, self.length_m
        vx, vy, vz = root[0] - c[0], root[1] - c[1], root[2] - c[2]
        alpha_o = vx * n[0] + vy * n[1] + vz * n[2]
        k = u[0] * n[0] + u[1] * n[1] + u[2] * n[2]
        rs = r * math.sqrt(max(0.0, 1.0 - k * k))
        if k > 1e-15 or k < -1e-15:
            t_lo, t_hi = (self._a0 - rs - alpha_o) / k, (self._a1 + rs - alpha_o) / k
            if t_lo > t_hi:
                t_lo, t_hi = t_hi, t_lo
            if t_lo < 0.0:
                t_lo = 0.0
            if t_hi > L:
                t_hi = L
            if t_lo > t_hi:
                return None  # the shaft does not reach the collar's height
            px, py, pz = vx - alpha_o * n[0], vy - alpha_o * n[1], vz - alpha_o * n[2]
            qx, qy, qz = u[0] - k * n[0], u[1] - k * n[1], u[2] - k * n[2]
            ax, ay, az = px + t_lo * qx, py + t_lo * qy, pz + t_lo * qz
            bx, by, bz = px + t_hi * qx, py + t_hi * qy, pz + t_hi * qz
            reach = r + math.sqrt(max(ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz))
            if reach <= self._rin:
                return None
        curves, centre_min = self._curves(root, u)
        if not curves:
            return None
        rin = self._rin
        ub = 0.0
        for mu, mv, A, B, _, _ in curves:
            b = math.hypot(mu, mv) + (abs(A) if abs(A) > B else B)
            if b > ub:
                ub = b
        if ub <= rin:
            return None  # all within the bore
        if centre_min - self.radius_m >= self._rout:
            return None  # all beyond the outer wall
        X = max(_ellipse_arc_max(*cv) for cv in curves)
        if X <= rin:
            return None
        if X < self._rout:
            return X
        # The shaft spans beyond the outer wall: it is in the material iff it meets the collar's
        # outer solid cylinder.
        L = self.length_m
        self._shaft.setTransform(
            fcl.Transform(rotation_with_z(tuple(u)), np.array([root[i] + 0.5 * L * u[i] for i in range(3)]))
        )
        if fcl.collide(self._shaft, self._outer, self._req, fcl.CollisionResult()):
            return X
        return None


def _ellipse_arc_max(mu, mv, A, B, x_lo, x_hi) -> float:
    """Largest |(mu + A x, mv + B y)| over x in [x_lo, x_hi] (subset of [-1, 1]), y = +-sqrt(1 - x^2).

    With y^2 = 1 - x^2 the squared distance is ``C + 2 P x + D x^2 + 2 mv B y`` (P = mu A,
    D = A^2 - B^2), largest with y of the sign of mv B: ``g(x) = 2 P x + D x^2 + 2 Q sqrt(1 - x^2)``,
    Q = |mv B|. Its critical points are the roots of ``h = g'/2 = P + D x - Q x / sqrt(1 - x^2)``,
    whose derivative ``D - Q / (1 - x^2)^1.5`` vanishes at most at +-x* (x*^2 = 1 - (Q/D)^(2/3),
    only when D > Q): h is monotone between the arc's ends and +-x*, so each piece holds at most
    one root, found by safeguarded Newton (in the angle) to the last bits. The roots and both ends are the
    candidates, so the maximum is exact (the squared quartic of the same condition, solved by
    ``numpy.roots``, cost 20 us a call)."""
    P = mu * A
    Q = abs(mv * B)
    D = A * A - B * B
    sqrt = math.sqrt
    xs = [x_lo, x_hi]
    if Q == 0.0:
        if D != 0.0:
            x = -P / D
            if x_lo < x < x_hi:
                xs.append(x)
    else:
        cuts = [x_lo]
        if D > Q:
            xstar = sqrt(max(0.0, 1.0 - (Q / D) ** (2.0 / 3.0)))
            for c in (-xstar, xstar):
                if x_lo < c < x_hi:
                    cuts.append(c)
        cuts.append(x_hi)

        def h(x: float) -> float:
            w = 1.0 - x * x
            if w <= 0.0:
                return -math.copysign(math.inf, x)
            return P + D * x - Q * x / sqrt(w)

        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            ha, hb = h(a), h(b)
            if ha == 0.0:
                xs.append(a)
                continue
            if hb == 0.0 or (ha > 0.0) == (hb > 0.0):
                continue  # no sign change: no root inside (h is monotone on [a, b])
            # The root, in phi (x = cos phi): k(phi) = Q cos phi - sin phi (P + D cos phi) = -sin phi h(x)
            # is smooth up to the arc's ends (h is not), so Newton converges in a few steps; each
            # step stays in the bracket [p_lo, p_hi] (k of opposite signs at its ends) or bisects.
            p_lo, p_hi = math.acos(b), math.acos(a)  # x = b at p_lo, x = a at p_hi
            k_lo_positive = hb < 0.0  # sign(k) = -sign(h)
            phi = math.atan2(Q, P)  # the root for a circle (D = 0): a near-circle starts next to its root
            if not p_lo < phi < p_hi:
                phi = 0.5 * (p_lo + p_hi)
            for _ in range(64):
                c, sn = math.cos(phi), math.sin(phi)
                k = Q * c - sn * (P + D * c)
                if k == 0.0:
                    break
                if (k > 0.0) == k_lo_positive:
                    p_lo = phi
                else:
                    p_hi = phi
                dk = -Q * sn - P * c - D * (c * c - sn * sn)
                step = k / dk if dk != 0.0 else math.inf
                if abs(step) <= 1e-15:  # converged (the step is below the angle's last bits)
                    break
                nphi = phi - step
                if not p_lo < nphi < p_hi:
                    nphi = 0.5 * (p_lo + p_hi)  # Newton left the bracket: bisect
                    if p_hi - p_lo <= 1e-15:
                        break
                phi = nphi
            xs.append(math.cos(phi))
    best = 0.0
    for x in xs:
        y = sqrt(max(0.0, 1.0 - x * x))
        ax = mu + A * x
        for yy in (y, -y):
            by = mv + B * yy
            f = ax * ax + by * by
            if f > best:
                best = f
    return sqrt(best)


# --------------------------------------------------------------------------- scalar helpers


def rotation_with_z(z) -> np.ndarray:
    """A 3x3 rotation (numpy) whose third column is the unit vector ``z``."""
    zx, zy, zz = z
    if abs(zx) < 0.9:
        # x = normalise(e_x - (e_x . z) z)
        ax, ay, az = 1.0 - zx * zx, -zx * zy, -zx * zz
    else:
        ax, ay, az = -zy * zx, 1.0 - zy * zy, -zy * zz
    n = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / n, ay / n, az / n
    bx, by, bz = zy * az - zz * ay, zz * ax - zx * az, zx * ay - zy * ax
    return np.array(((ax, bx, zx), (ay, by, zy), (az, bz, zz)))


def sphere_aabb_gap(c, r, lo, hi) -> float:
    """Lower bound of the distance between a sphere (centre c, radius r) and an AABB (<= 0 if they may overlap).

    Unrolled over the three axes (the broad phase calls it about ten times per configuration)."""
    s = 0.0
    x, y, z = c
    if x < lo[0]:
        s += (lo[0] - x) ** 2
    elif x > hi[0]:
        s += (x - hi[0]) ** 2
    if y < lo[1]:
        s += (lo[1] - y) ** 2
    elif y > hi[1]:
        s += (y - hi[1]) ** 2
    if z < lo[2]:
        s += (lo[2] - z) ** 2
    elif z > hi[2]:
        s += (z - hi[2]) ** 2
    return math.sqrt(s) - r


def segment_aabb_gap(a, b, r, lo, hi) -> float:
    """Lower bound of the distance from a capsule (segment a-b, radius r) to an AABB, from the
    segment's own AABB (<= 0 if they may overlap). Unrolled over the three axes, like
    :func:`sphere_aabb_gap`."""
    s = 0.0
    u, v = a[0], b[0]
    if (v if u < v else u) < lo[0]:
        s += (lo[0] - (v if u < v else u)) ** 2
    elif (u if u < v else v) > hi[0]:
        s += ((u if u < v else v) - hi[0]) ** 2
    u, v = a[1], b[1]
    if (v if u < v else u) < lo[1]:
        s += (lo[1] - (v if u < v else u)) ** 2
    elif (u if u < v else v) > hi[1]:
        s += ((u if u < v else v) - hi[1]) ** 2
    u, v = a[2], b[2]
    if (v if u < v else u) < lo[2]:
        s += (lo[2] - (v if u < v else u)) ** 2
    elif (u if u < v else v) > hi[2]:
        s += ((u if u < v else v) - hi[2]) ** 2
    return math.sqrt(s) - r


#: below this sin^2 of their angle two segments are treated as parallel (relative, so that a very
#: short segment is not mistaken for a parallel one)
_PARALLEL_SIN2 = 1e-12


def _near_parallel_distance(p1, q1, p2, q2, a: float, e: float, den: float) -> float:
    """Distance of two (nearly) parallel segments, never more than the true distance.

    The smallest endpoint-to-segment distance is exact for parallel segments; for segments at a
    small angle it can exceed the true distance by at most the shorter length times the sine of
    the angle, which is subtracted, so a caller that skips work when the distance is large never
    skips it wrongly.
    """
    d = min(
        point_to_segment_distance(p1, p2, q2),
        point_to_segment_distance(q1, p2, q2),
        point_to_segment_distance(p2, p1, q1),
        point_to_segment_distance(q2, p1, q1),
    )
    sin_angle = math.sqrt(max(den, 0.0) / (a * e))
    return max(0.0, d - math.sqrt(min(a, e)) * sin_angle)


def segment_segment_distance(p1, q1, p2, q2) -> float:
    """Distance between segments p1-q1 and p2-q2 (3-tuples); closest points as in Ericson,
    'Real-Time Collision Detection', section 5.1.9, clamped to both segments."""
    d1x, d1y, d1z = q1[0] - p1[0], q1[1] - p1[1], q1[2] - p1[2]
    d2x, d2y, d2z = q2[0] - p2[0], q2[1] - p2[1], q2[2] - p2[2]
    rx, ry, rz = p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    # Only a zero-length segment is a point (an absolute threshold on a or e would treat a
    # nanometre-long segment as its start point, off by up to its length).
    if a == 0.0 and e == 0.0:
        s = t = 0.0
    elif a == 0.0:
        s = 0.0
        t = min(1.0, max(0.0, f / e))
    else:
        c = d1x * rx + d1y * ry + d1z * rz
        if e == 0.0:
            t = 0.0
            s = min(1.0, max(0.0, -c / a))
        else:
            b = d1x * d2x + d1y * d2y + d1z * d2z
            den = a * e - b * b  # = a e sin^2(angle between the segments)
            if den <= _PARALLEL_SIN2 * a * e:
                return _near_parallel_distance(p1, q1, p2, q2, a, e, den)
            s = min(1.0, max(0.0, (b * f - c * e) / den))
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(1.0, max(0.0, -c / a))
            elif t > 1.0:
                t = 1.0
                s = min(1.0, max(0.0, (b - c) / a))
    dx = rx + s * d1x - t * d2x
    dy = ry + s * d1y - t * d2y
    dz = rz + s * d1z - t * d2z
    return math.sqrt(dx * dx + dy * dy + dz * dz)
