"""The constrained tool-tip workspace inside the kidney (paper Fig. 6).

With the rcm at the scene's port (section 4.2), the kidney volume is sampled on a regular
grid (default 2 mm); each grid point is a tip target for the RCM-constrained IK
(``ik.RcmSolver.solve``), warm-started from an already-solved neighbouring point (the grid
is visited breadth-first from the point nearest the port); the configuration found is then
judged by the safety gate (``SafetyGate.check_pose(q, rcm_point=port)``).

Two sets are reported:

- **reachable** (Fig. 6's criterion): the IK converged and the gate found no joint-limit,
  collision (table, self, phantom, no-go), port, rcm or surface-angle (< 20 deg) problem;
- **gate-accepted**: reachable *and* every other gate check passed, i.e. also the
  allowed-region rule (the shaft may not pass through the collecting system's far wall on
  its way to a kidney point behind it).

``pcnl-twin workspace`` (:mod:`twin.cli.workspace`) runs :func:`evaluate` and writes the
set, its summary and the two figures.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from twin.meshtools import segment_crossings

#: Gate codes that make a point unreachable in the sense of Fig. 6.
FIG6_CODES = (
    "JOINT_LIMIT",
    "COLLISION_TABLE",
    "COLLISION_SELF",
    "COLLISION_NOGO",
    "COLLISION_PHANTOM",
    "COLLISION_PORT",
    "TOOL_OUTSIDE_PORT",
    "RCM_DRIFT",
    "SURFACE_ANGLE",
    "BAD_INPUT",
    "INTERNAL_ERROR",
)


class WorkspaceError(ValueError):
    """The workspace evaluation cannot run with these options."""


# ------------------------------------------------------------------ grid


def grid_axes(bounds: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid coordinates covering ``bounds`` at ``step_m``, centred in the box, nudged off
    mesh vertices by a nanometre so that no column ray runs exactly through one."""
    axes = []
    for k in range(3):
        lo, hi = float(bounds[0][k]), float(bounds[1][k])
        n = int(math.floor((hi - lo) / step_m)) + 1
        start = lo + 0.5 * ((hi - lo) - (n - 1) * step_m)
        axes.append(start + step_m * np.arange(n) + 1e-9 * (k + 1))
    return axes[0], axes[1], axes[2]


def grid_inside(mesh, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """Boolean (nx, ny, nz): is each grid point inside the closed ``mesh``.

    One vertical segment through the mesh per (x, y) column: its surface crossings
    (:func:`twin.meshtools.segment_crossings`) split the column into inside/outside
    intervals by parity. Same answer as :func:`twin.meshtools.inside` on every point,
    at a small fraction of its cost on a grid."""
    out = np.zeros((len(xs), len(ys), len(zs)), dtype=bool)
    z_below = float(mesh.bounds[0][2]) - 1.0
    z_above = float(mesh.bounds[1][2]) + 1.0
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            crossings_z = [c.point[2] for c in segment_crossings(mesh, (x, y, z_below), (x, y, z_above))]
            if len(crossings_z) >= 2:
                out[i, j, :] = (np.searchsorted(crossings_z, zs) % 2) == 1
    return out


# ------------------------------------------------------------------ evaluation


@dataclass(frozen=True)
class WorkspaceResult:
    points_m: np.ndarray  # (N, 3) grid points inside the kidney
    index: np.ndarray  # (N, 3) grid indices
    in_collecting_system: np.ndarray  # (N,) bool
    converged: np.ndarray  # (N,) bool
    reachable: np.ndarray  # (N,) bool: Fig. 6 criterion
    gate_ok: np.ndarray  # (N,) bool: every gate check
    q: np.ndarray  # (N, 6) IK solutions (NaN if never converged)
    surface_angle_deg: np.ndarray  # (N,) NaN if no kidney crossing or no solution
    codes: tuple[str, ...]  # per point, "|"-joined gate codes ("" if ok, "IK" if no solution)
    axes: tuple[np.ndarray, np.ndarray, np.ndarray]
    step_m: float
    seconds: float

    def fractions(self) -> dict:
        n = len(self.points_m)
        ncs = int(self.in_collecting_system.sum())
        return {
            "kidney_points": n,
            "collecting_system_points": ncs,
            "kidney_reachable_fraction": float(self.reachable.sum() / n) if n else 0.0,
            "kidney_gate_accepted_fraction": float(self.gate_ok.sum() / n) if n else 0.0,
            "collecting_system_reachable_fraction": float(self.reachable[self.in_collecting_system].sum() / ncs)
            if ncs
            else 0.0,
            "collecting_system_gate_accepted_fraction": float(self.gate_ok[self.in_collecting_system].sum() / ncs)
            if ncs
            else 0.0,
            "ik_converged_fraction": float(self.converged.sum() / n) if n else 0.0,
            "points_with_code": self.code_counts(),
        }

    def code_counts(self) -> dict:
        """How many points carry each gate code (a point may carry several; "IK": no solution)."""
        counts: dict[str, int] = {}
        for c in self.codes:
            for code in filter(None, c.split("|")):
                counts[code] = counts.get(code, 0) + 1
        return dict(sorted(counts.items()))


def evaluate(
    scene, step_m: float = 0.002, gate=None, solver=None, on_progress: Callable[[int, int], None] | None = None
) -> WorkspaceResult:
    """Run the workspace evaluation on ``scene`` (see the module docstring).

    ``on_progress(done, total)`` is called after each grid point is judged."""
    from ik import RcmSolver
    from twin.gate import SafetyGate

    if not (math.isfinite(step_m) and 0.0005 <= step_m <= 0.05):
        raise WorkspaceError(f"--step-m must be between 0.0005 and 0.05 m, got {step_m}")
    t_start = time.perf_counter()
    gate = gate or SafetyGate(scene)
    solver = solver or RcmSolver(scene.robot(), scene.limits)
    kidney = scene.kidney.mesh
    xs, ys, zs = grid_axes(kidney.bounds, step_m)
    in_k = grid_inside(kidney, xs, ys, zs)
    in_cs = grid_inside(scene.collecting_system.mesh, xs, ys, zs) & in_k
    idx = np.argwhere(in_k)
    n = len(idx)
    if n == 0:
        raise WorkspaceError(f"no grid point at {step_m} m spacing falls inside the kidney")
    pts = np.stack([xs[idx[:, 0]], ys[idx[:, 1]], zs[idx[:, 2]]], axis=1)
    lookup = {tuple(ijk): k for k, ijk in enumerate(idx.tolist())}
    port = np.asarray(scene.port.center_m, float)

    # Seed: the point nearest the port; its solve starts from the scene's home pose.
    seed = int(np.argmin(np.linalg.norm(pts - port, axis=1)))
    q_seed = solver.solve(pts[seed], port, scene.home_q)
    q_fallback = q_seed.q if q_seed.converged else np.asarray(scene.home_q, float)

    q_out = np.full((n, 6), np.nan)
    converged = np.zeros(n, bool)
    reachable = np.zeros(n, bool)
    gate_ok = np.zeros(n, bool)
    angle = np.full(n, np.nan)
    codes = [""] * n
    visited = np.zeros(n, bool)
    done = 0
    neighbours = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
    order = deque([seed])
    visited[seed] = True
    remaining = iter(np.argsort(np.linalg.norm(pts - port, axis=1)).tolist())
    while done < n:
        if not order:  # a part of the grid not connected to what was visited: restart there
            k = next(i for i in remaining if not visited[i])
            visited[k] = True
            order.append(k)
        k = order.popleft()
        ix, iy, iz = idx[k]
        warm = [
            q_out[lookup[m]]
            for m in ((ix + a, iy + b, iz + c) for a, b, c in neighbours)
            if m in lookup and converged[lookup[m]]
        ]
        starts = warm[:1] + [q_fallback]
        for q0 in starts:
            r = solver.solve(pts[k], port, q0)
            if r.converged:
                break
        if r.converged:
            converged[k] = True
            q_out[k] = r.q
            v = gate.check_pose(r.q, rcm_point=port)
            gate_ok[k] = v.ok
            cs = v.codes
            reachable[k] = not any(c.split(":")[0] in FIG6_CODES for c in cs)
            codes[k] = "|".join(cs)
            angle[k] = np.nan if v.surface_angle_deg is None else v.surface_angle_deg
        else:
            codes[k] = "IK"
        done += 1
        for a, b, c in neighbours:
            m = lookup.get((ix + a, iy + b, iz + c))
            if m is not None and not visited[m]:
                visited[m] = True
                order.append(m)
        if on_progress is not None:
            on_progress(done, n)
    return WorkspaceResult(
        pts,
        idx,
        in_cs[idx[:, 0], idx[:, 1], idx[:, 2]],
        converged,
        reachable,
        gate_ok,
        q_out,
        angle,
        tuple(codes),
        (xs, ys, zs),
        float(step_m),
        time.perf_counter() - t_start,
    )


# ------------------------------------------------------------------ shape of the set


def top_surface(res: WorkspaceResult, which: np.ndarray | None = None) -> np.ndarray:
    """(nx, ny) height of the highest point of the set in each x-y column (NaN where empty)."""
    xs, ys, zs = res.axes
    which = res.reachable if which is None else which
    top = np.full((len(xs), len(ys)), np.nan)
    for (i, j, k), ok in zip(res.index, which, strict=True):
        if ok and not (zs[k] <= top[i, j]):
            top[i, j] = zs[k]
    return top


def outline_mask(res: WorkspaceResult) -> np.ndarray:
    """Reachable points with at least one 6-neighbour that is not reachable (the set's boundary)."""
    xs, ys, zs = res.axes
    grid = np.zeros((len(xs), len(ys), len(zs)), bool)
    grid[tuple(res.index.T)] = res.reachable
    padded = np.pad(grid, 1)
    inner = np.ones_like(grid)
    for ax in range(3):
        for sh in (-1, 1):
            inner &= np.roll(padded, sh, axis=ax)[1:-1, 1:-1, 1:-1]
    edge = grid & ~inner
    return edge[tuple(res.index.T)]
