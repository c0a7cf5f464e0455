"""Helpers for the safety-gate tests: configurations built with the RCM IK on the real scene."""

from __future__ import annotations

import numpy as np

from ik import RcmSolver


def scene_solver(scene) -> RcmSolver:
    return RcmSolver(scene.robot(), scene.limits)


def approach(solver: RcmSolver, tip, direction, q0, back_m: float = 0.06) -> np.ndarray:
    """q with the tool along unit ``direction`` (toward the tip) and its tip at ``tip``.

    The rcm of the solve is placed ``back_m`` behind the tip on the tool line, which fixes the
    tool's direction. Raises AssertionError if the IK does not converge (the test is then wrong,
    not the gate)."""
    tip = np.asarray(tip, float)
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    r = solver.solve(tip, tip - back_m * d, q0)
    assert r.converged, f"IK did not reach tip {tip} along {d}: tip error {r.tip_error}, rcm error {r.rcm_error}"
    return r.q


def through_port(solver: RcmSolver, scene, tip, q0) -> np.ndarray:
    """q with the shaft through the port centre (the rcm) and the tip at ``tip``."""
    r = solver.solve(np.asarray(tip, float), scene.port.center_m, q0)
    assert r.converged, f"RCM IK did not reach {tip}: tip error {r.tip_error}, rcm error {r.rcm_error}"
    return r.q


def port_to_stone_path(solver: RcmSolver, scene, stone: str, n: int = 120) -> np.ndarray:
    """(n, 6) configurations along the straight tip line from 2 mm inside the port to a stone's centre
    (the shaft through the port centre all the way)."""
    port = scene.port.center_m
    goal = scene.stone_centers[stone]
    start = port + 0.002 * (goal - port) / np.linalg.norm(goal - port)
    q = through_port(solver, scene, start, scene.home_q)
    out = []
    for k in range(n):
        q = through_port(solver, scene, start + (goal - start) * k / (n - 1), q)
        out.append(q)
    return np.array(out)


def upward_faces(mesh, nz_min: float = 0.5):
    """(centres, normals) of the faces whose outward normal points up by at least nz_min."""
    n = np.asarray(mesh.face_normals)
    keep = n[:, 2] >= nz_min
    return np.asarray(mesh.triangles_center)[keep], n[keep]


# ------------------------------------------------------------------ the port collar


def collar_geometry(scene):
    """(centre, axis into the body, bore radius, outer radius, axial top, axial bottom) of the port
    collar, read from its mesh (axial: signed distance along the axis; the top is out of the skin,
    negative) and the port's nominal bore radius."""
    c, n = np.asarray(scene.port.center_m, float), np.asarray(scene.port.axis, float)
    v = np.asarray(scene.port_mesh.mesh.vertices, float) - c
    a = v @ n
    rho = np.linalg.norm(v - a[:, None] * n[None, :], axis=1)
    return c, n, float(scene.port.radius_m), float(rho.max()), float(a.min()), float(a.max())


def across_port(scene) -> np.ndarray:
    """A unit vector across the port axis: the base x axis (toward the phantom's lateral side)
    made perpendicular to it."""
    n = np.asarray(scene.port.axis, float)
    d = np.array([1.0, 0.0, 0.0]) - n[0] * n
    return d / np.linalg.norm(d)


def tilted_line_at_collar_wall(scene, tilt_deg: float, past_wall_m: float, tip_depth_m: float = 0.02):
    """(tip, direction) of a shaft (the scene's tool radius) tilted by ``tilt_deg`` from the port
    axis toward ``across_port``, shifted across the axis so that its side reaches ``past_wall_m``
    beyond the bore wall at the collar's top face (negative: that much clear of it); the tip is
    ``tip_depth_m`` under the skin. For a tilted cylinder the cut by the top face is an ellipse of
    semi-axis r / cos(tilt) along the tilt, so the side's farthest point from the axis there is at
    |centre line offset| + r / cos(tilt) (the offset is along the tilt, beyond r sin^2 / cos)."""
    c, n, bore, _, top, _ = collar_geometry(scene)
    d = across_port(scene)
    th = np.radians(tilt_deg)
    r = scene.tool_diameter_m / 2.0
    u = np.cos(th) * n + np.sin(th) * d
    # Centre line: c + (x0 + alpha tan th) d + alpha n; at alpha = top its offset is x0 + top tan th (< 0).
    x_top = -(bore + past_wall_m - r / np.cos(th))
    x0 = x_top - top * np.tan(th)
    tip = c + (x0 + tip_depth_m * np.tan(th)) * d + tip_depth_m * n
    return tip, u


def shaft_reach_in_collar(scene, root, tip, radius_m: float, n_len: int = 1500, n_ang: int = 720):
    """Brute force: the largest distance from the port axis among densely sampled points of the
    shaft's surface (side and end discs) within the collar's axial extent; None if none is."""
    c, n, _, _, top, bottom = collar_geometry(scene)
    root, tip = np.asarray(root, float), np.asarray(tip, float)
    L = float(np.linalg.norm(tip - root))
    u = (tip - root) / L
    a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    ph = np.linspace(0.0, 2.0 * np.pi, n_ang, endpoint=False)
    W = radius_m * (np.cos(ph)[:, None] * a + np.sin(ph)[:, None] * b)
    ts = np.linspace(0.0, L, 20001)
    al = (root - c) @ n + ts * (u @ n)
    near = (al > top - 2 * radius_m) & (al < bottom + 2 * radius_m)
    if not near.any():
        return None
    ts = np.linspace(ts[near].min(), ts[near].max(), n_len)
    pts = [(root[None, None, :] + ts[:, None, None] * u[None, None, :] + W[None, :, :]).reshape(-1, 3)]
    for t_end in (0.0, L):
        for f in np.linspace(0.0, 1.0, 25):
            pts.append(root + t_end * u + f * W)
    P = np.vstack(pts) - c
    al = P @ n
    rho = np.linalg.norm(P - al[:, None] * n[None, :], axis=1)
    keep = (al >= top) & (al <= bottom)
    return float(rho[keep].max()) if keep.any() else None
