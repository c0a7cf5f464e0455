"""Procedural PCNL training phantom, built with trimesh (numpy only, deterministic).

All meshes are in the *phantom frame*: origin at the centre of the skin (the
tissue block's top face), z up (out of the skin, the patient's posterior),
y cranial, x lateral (away from the spine; -x is medial, toward the hilum).
``assets/scene.toml`` places this frame in the robot base frame.

Contents (mm, approximate):
- ``tissue``: the patient's flank, a 140 x 190 x 140 block, its top face the skin.
- ``kidney``: a bean about 110 (y) x 55 (x) x 40 (z), hilum on the medial (-x) side.
- ``collecting_system``: renal pelvis near the hilum plus four calyces (upper,
  middle posterior, middle anterior, lower) joined by funnel-shaped infundibula,
  one watertight cavity lying inside the kidney.
- ``stone_upper``, ``stone_middle``, ``stone_lower``: stones inside three calyces.
- ``renal_artery``, ``renal_vein`` (at the hilum), ``colon`` (lateral and
  anterior), ``pleura`` (cranial to the upper pole): no-go structures, all
  disjoint from the kidney.
- ``port``: the sheath collar on the skin above the lower-pole calyx, built from the
  scene's ``[port]`` (centre, axis, bore radius, height out of the skin; the one source
  of the port, :func:`twin.scene.load_port_in_phantom_frame`).

Every mesh is watertight with outward normals (positive volume). The
kidney and the collecting system are radial graphs about a centre (star
shaped), so they cannot self-intersect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from twin.scene import Port, load_port_in_phantom_frame

# --------------------------------------------------------------- parameters

#: Tissue block: half-extents in x and y, depth below the skin (m).
TISSUE_HALF_X_M = 0.070
TISSUE_HALF_Y_M = 0.095
TISSUE_DEPTH_M = 0.140

#: Kidney centre in the phantom frame and its semi-axes (long, width, thickness).
KIDNEY_CENTER = np.array([0.0, 0.0, -0.060])
KIDNEY_SEMI_AXES_M = (0.055, 0.0285, 0.020)  # along y, x, z
KIDNEY_BEND = 0.30  # lateral bulge of the middle relative to the poles, fraction of the width
KIDNEY_HILUM_DEPTH = 0.45  # medial indentation at the hilum, fraction of the width

#: Collecting system, in kidney-local (x lateral, y cranial, z posterior) offsets from the kidney centre.
PELVIS_CENTER = np.array([-0.004, 0.0, 0.0])
PELVIS_SEMI_AXES_M = (0.006, 0.013, 0.0055)


@dataclass(frozen=True)
class Calyx:
    name: str
    center: tuple[float, float, float]  # kidney-local offset (m)
    radius_m: float
    stone_radius_m: float | None  # None: no stone in this calyx


CALYCES: tuple[Calyx, ...] = (
    Calyx("upper", (0.004, 0.036, 0.004), 0.0065, 0.0028),
    Calyx("middle", (0.013, 0.004, 0.007), 0.0060, 0.0025),
    Calyx("middle_anterior", (0.011, 0.010, -0.007), 0.0050, None),
    Calyx("lower", (0.006, -0.034, 0.004), 0.0065, 0.0028),
)
INFUNDIBULUM_SPREAD_RAD = 0.20  # angular width of the funnel joining a calyx to the pelvis

#: Outer radius of the sheath collar; its bore, height and place are the scene's ``[port]``.
PORT_OUTER_RADIUS_M = 0.010

KIDNEY_SUBDIVISIONS = 4
COLLECTING_SUBDIVISIONS = 3
COLLECTING_MAX_EDGE_M = 0.0025
STONE_SUBDIVISIONS = 2


# ------------------------------------------------------------------ helpers


def _radial_mesh(center: np.ndarray, dirs: np.ndarray, faces: np.ndarray, radius_fn) -> trimesh.Trimesh:
    r = radius_fn(dirs)
    if np.any(r <= 0):
        raise ValueError("radial mesh needs a positive radius in every direction")
    return trimesh.Trimesh(vertices=center + dirs * r[:, None], faces=faces, process=True)


def _ellipsoid_exit(dirs: np.ndarray, origin: np.ndarray, center: np.ndarray, semi: np.ndarray) -> np.ndarray:
    """Exit distance along each unit ray (origin + t d) of an axis-aligned ellipsoid; 0 where missed."""
    o = (origin - center) / semi
    d = dirs / semi
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * (d @ o)
    c = float(o @ o) - 1.0
    disc = b * b - 4.0 * a * c
    t = np.where(disc >= 0.0, (-b + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), 0.0)
    return np.maximum(t, 0.0)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _capsule(p0, p1, radius: float) -> trimesh.Trimesh:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    m = trimesh.creation.capsule(height=length, radius=radius, count=[24, 12])
    T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length)
    T[:3, 3] = (p0 + p1) / 2.0
    m.apply_transform(T)
    return m


# ------------------------------------------------------------------- shapes


def kidney_mesh() -> trimesh.Trimesh:
    """The bean: an ellipsoid bent laterally with a medial hilum indentation."""
    sphere = trimesh.creation.icosphere(subdivisions=KIDNEY_SUBDIVISIONS)
    a, b, c = KIDNEY_SEMI_AXES_M
    v = sphere.vertices
    # kidney-local: x lateral (width b), y cranial (length a), z posterior (thickness c)
    x, y, z = v[:, 0] * b, v[:, 1] * a, v[:, 2] * c
    yn = y / a
    # Bend: the middle bulges laterally relative to the poles (a shear x += g(y): a diffeomorphism).
    x = x + KIDNEY_BEND * b * (1.0 - yn**2) - KIDNEY_BEND * b * 0.5
    # Hilum: push the medial surface inward near the middle (monotone in x, so no fold-over).
    medial = np.clip(-v[:, 0], 0.0, None)
    x = x + KIDNEY_HILUM_DEPTH * b * medial**2 * np.exp(-((yn / 0.35) ** 2) - (v[:, 2] / 0.7) ** 2)
    mesh = trimesh.Trimesh(vertices=np.column_stack([x, y, z]) + KIDNEY_CENTER, faces=sphere.faces, process=True)
    return mesh


def collecting_system_mesh() -> trimesh.Trimesh:
    """Renal pelvis plus calyces joined by funnels: a radial graph about the pelvis centre."""
    origin = KIDNEY_CENTER + PELVIS_CENTER
    pelvis_semi = np.array(PELVIS_SEMI_AXES_M)

    def radius(dirs: np.ndarray) -> np.ndarray:
        r = _ellipsoid_exit(dirs, origin, origin, pelvis_semi)
        for cal in CALYCES:
            cc = KIDNEY_CENTER + np.array(cal.center)
            off = cc - origin
            dist = float(np.linalg.norm(off))
            axis = off / dist
            half = np.arcsin(cal.radius_m / dist)
            theta = np.arccos(np.clip(dirs @ axis, -1.0, 1.0))
            exit_ = _ellipsoid_exit(dirs, origin, cc, np.full(3, cal.radius_m))
            rim = dist * np.cos(half)  # exit distance at the sphere's silhouette
            funnel = rim * (1.0 - _smoothstep((theta - half) / INFUNDIBULUM_SPREAD_RAD))
            f = np.where(theta <= half, np.maximum(exit_, rim), funnel)
            r = np.maximum(r, f)
        return r

    dirs = _sphere_directions(origin)
    faces = _sphere_triangulation(dirs)
    return _radial_mesh(origin, dirs, faces, radius)


def _cap_directions(axis: np.ndarray, half_angle: float, count: int) -> np.ndarray:
    """``count`` evenly spread unit vectors within ``half_angle`` of ``axis`` (Fibonacci spiral)."""
    i = np.arange(count) + 0.5
    cos_t = 1.0 - (1.0 - np.cos(half_angle)) * i / count
    sin_t = np.sqrt(1.0 - cos_t**2)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    local = np.column_stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])
    R = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis)[:3, :3]
    return local @ R.T


def _sphere_directions(origin: np.ndarray) -> np.ndarray:
    """Icosphere directions, densified inside each calyx cone (where the surface reaches far)."""
    base = trimesh.creation.icosphere(subdivisions=COLLECTING_SUBDIVISIONS).vertices
    keep = np.ones(len(base), dtype=bool)
    caps = []
    for cal in CALYCES:
        off = KIDNEY_CENTER + np.array(cal.center) - origin
        dist = float(np.linalg.norm(off))
        axis = off / dist
        cap = np.arcsin(cal.radius_m / dist) + INFUNDIBULUM_SPREAD_RAD
        spacing = COLLECTING_MAX_EDGE_M / dist  # angular spacing for that edge length at the calyx
        count = int(np.ceil(2.0 * np.pi * (1.0 - np.cos(cap)) / spacing**2))
        caps.append(_cap_directions(axis, cap, count))
        keep &= base @ axis < np.cos(cap + 0.5 * spacing)
    dirs = np.vstack([base[keep]] + caps)
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def _sphere_triangulation(dirs: np.ndarray) -> np.ndarray:
    """Faces of the convex hull of unit vectors (a spherical Delaunay triangulation), wound outward."""
    from scipy.spatial import ConvexHull

    faces = ConvexHull(dirs).simplices.copy()
    tri = dirs[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normal, tri.mean(axis=1)) < 0.0
    faces[flip] = faces[flip][:, ::-1]
    return faces


def stone_meshes() -> dict[str, trimesh.Trimesh]:
    """A slightly irregular stone at the centre of each calyx that holds one."""
    out = {}
    for i, cal in enumerate(CALYCES):
        if cal.stone_radius_m is None:
            continue
        s = trimesh.creation.icosphere(subdivisions=STONE_SUBDIVISIONS, radius=cal.stone_radius_m)
        scale = np.array([1.0, 0.85, 0.9]) if i % 2 == 0 else np.array([0.9, 1.0, 0.8])
        s.vertices = s.vertices * scale + KIDNEY_CENTER + np.array(cal.center)
        out[f"stone_{cal.name}"] = s
    return out


def tissue_mesh() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=(2 * TISSUE_HALF_X_M, 2 * TISSUE_HALF_Y_M, TISSUE_DEPTH_M))
    box.apply_translation([0.0, 0.0, -TISSUE_DEPTH_M / 2.0])
    return box


def nogo_meshes() -> dict[str, trimesh.Trimesh]:
    kc = KIDNEY_CENTER
    a, b, c = KIDNEY_SEMI_AXES_M
    # Hilum: the medial (-x) face of the kidney near its middle.
    hilum_x = kc[0] - b + KIDNEY_HILUM_DEPTH * b - 0.5 * KIDNEY_BEND * b + KIDNEY_BEND * b
    artery = _capsule(kc + [hilum_x - 0.011 - kc[0], 0.008, -0.004], kc + [-0.062 - kc[0], 0.012, -0.010], 0.0030)
    vein = _capsule(kc + [hilum_x - 0.012 - kc[0], -0.006, -0.009], kc + [-0.062 - kc[0], -0.010, -0.016], 0.0045)
    colon = _capsule(kc + [0.054, -0.068, -0.014], kc + [0.054, 0.068, -0.014], 0.0130)
    pleura = trimesh.creation.box(extents=(0.100, 0.004, 0.060))
    tilt = trimesh.transformations.rotation_matrix(np.radians(-25.0), [1.0, 0.0, 0.0])
    pleura.apply_transform(tilt)
    pleura.apply_translation([0.0, 0.074, -0.050])
    return {"renal_artery": artery, "renal_vein": vein, "colon": colon, "pleura": pleura}


def port_mesh(port: Port) -> trimesh.Trimesh:
    """The sheath collar of ``port`` (phantom frame): a ring with the port's bore radius around
    its axis, standing ``port.length_m`` out of the skin from the entry point."""
    if port.radius_m >= PORT_OUTER_RADIUS_M:
        raise ValueError(
            f"the port's bore radius {port.radius_m} m must be below the collar's outer radius {PORT_OUTER_RADIUS_M} m"
        )
    ring = trimesh.creation.annulus(r_min=port.radius_m, r_max=PORT_OUTER_RADIUS_M, height=port.length_m, sections=32)
    outward = -np.asarray(port.axis, dtype=float)  # out of the body
    ring.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], outward))
    ring.apply_translation(np.asarray(port.center_m, dtype=float) + outward * (port.length_m / 2.0))
    return ring


def build_phantom(scene_path=None) -> dict[str, trimesh.Trimesh]:
    """Every phantom mesh by name, in the phantom frame (metres); the collar from the port of
    the scene file ``scene_path`` (default ``assets/scene.toml``)."""
    meshes = {"tissue": tissue_mesh(), "kidney": kidney_mesh(), "collecting_system": collecting_system_mesh()}
    meshes.update(stone_meshes())
    meshes.update(nogo_meshes())
    meshes["port"] = port_mesh(load_port_in_phantom_frame(scene_path))
    for name, m in meshes.items():
        if not m.is_watertight or m.volume <= 0.0:
            raise RuntimeError(f"generated phantom mesh {name!r} is not watertight with outward normals")
    return meshes
