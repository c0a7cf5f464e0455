"""``pcnl-twin workspace``: the constrained tool-tip workspace inside the kidney (paper Fig. 6).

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

Outputs in ``--out`` (default ``out/workspace``): ``workspace.npz`` (grid points, flags,
joint solutions, angles, reason codes), ``summary.json`` (fractions of the kidney and
collecting-system volume reached, counts, timings), ``workspace_3d.png`` (outline of the
reachable set inside the kidney, top surface coloured by height) and
``workspace_top_contour.png`` (contour of the reachable set's top surface in x-y).
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Gate codes that make a point unreachable in the sense of Fig. 6.
FIG6_CODES = ("JOINT_LIMIT", "COLLISION_TABLE", "COLLISION_SELF", "COLLISION_NOGO", "COLLISION_PHANTOM", "COLLISION_PORT",
              "TOOL_OUTSIDE_PORT", "RCM_DRIFT", "SURFACE_ANGLE", "BAD_INPUT", "INTERNAL_ERROR")


class WorkspaceError(ValueError):
    """The workspace evaluation cannot run with these options."""


def add_arguments(p) -> None:
    p.add_argument("--scene", default=None, help="scene TOML (default: assets/scene.toml)")
    p.add_argument("--step-m", type=float, default=0.002, help="grid spacing in metres (default 0.002)")
    p.add_argument("--out", default="out/workspace", help="output directory (default out/workspace)")
    p.add_argument("--no-progress", action="store_true", help="do not draw the progress bar")


# ------------------------------------------------------------------ grid


def column_inside(mesh, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """Boolean (nx, ny, nz): is each grid point inside the closed ``mesh``.

    One vertical ray per (x, y) column: its crossings with the surface (Moeller-Trumbore on
    every triangle) split the column into inside/outside intervals by parity."""
    tri = np.asarray(mesh.triangles)
    v0 = tri[:, 0, :]
    e1 = tri[:, 1, :] - v0
    e2 = tri[:, 2, :] - v0
    out = np.zeros((len(xs), len(ys), len(zs)), dtype=bool)
    z0 = float(mesh.bounds[0][2]) - 1.0
    d = np.array([0.0, 0.0, float(mesh.bounds[1][2]) - z0 + 2.0])
    p = np.cross(d[None, :], e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    q_e1 = e1  # for the cross product below
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            o = np.array([x, y, z0])
            tv = o[None, :] - v0
            u = np.einsum("ij,ij->i", tv, p) * inv
            cand = ok & (u >= 0.0) & (u <= 1.0)
            if not np.any(cand):
                continue
            qv = np.cross(tv[cand], q_e1[cand])
            v = (qv @ d) * inv[cand]
            t = np.einsum("ij,ij->i", e2[cand], qv) * inv[cand]
            hit = (v >= 0.0) & (u[cand] + v <= 1.0) & (t >= 0.0) & (t <= 1.0)
            zc = np.sort(z0 + t[hit] * d[2])
            if len(zc) < 2:
                continue
            n_below = np.searchsorted(zc, zs)
            out[i, j, :] = (n_below % 2) == 1
    return out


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
            "collecting_system_reachable_fraction": float(self.reachable[self.in_collecting_system].sum() / ncs) if ncs else 0.0,
            "collecting_system_gate_accepted_fraction": float(self.gate_ok[self.in_collecting_system].sum() / ncs) if ncs else 0.0,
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


class Progress:
    """A one-line text progress bar on a stream (stderr), redrawn at most 5 times a second."""

    def __init__(self, total: int, stream=None, enabled: bool = True, width: int = 30):
        self.total = max(1, int(total))
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.width = width
        self.t0 = time.monotonic()
        self._last = 0.0

    def update(self, done: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        f = min(1.0, done / self.total)
        bar = "#" * int(round(f * self.width))
        el = now - self.t0
        eta = el / f - el if f > 0 else float("nan")
        self.stream.write(f"\r[{bar:<{self.width}}] {100 * f:5.1f}% {done}/{self.total} points, {el:5.1f} s, eta {eta:5.1f} s ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.update(self.total, force=True)
            self.stream.write("\n")
            self.stream.flush()


def evaluate(scene, step_m: float = 0.002, gate=None, solver=None, progress: bool = True) -> WorkspaceResult:
    """Run the workspace evaluation on ``scene`` (see the module docstring)."""
    from ik import RcmSolver

    from .gate import SafetyGate

    if not (math.isfinite(step_m) and 0.0005 <= step_m <= 0.05):
        raise WorkspaceError(f"--step-m must be between 0.0005 and 0.05 m, got {step_m}")
    t_start = time.perf_counter()
    gate = gate or SafetyGate(scene)
    solver = solver or RcmSolver(scene.robot(), scene.limits)
    kidney = scene.kidney.mesh
    xs, ys, zs = grid_axes(kidney.bounds, step_m)
    in_k = column_inside(kidney, xs, ys, zs)
    in_cs = column_inside(scene.collecting_system.mesh, xs, ys, zs) & in_k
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
    bar = Progress(n, enabled=progress)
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
        i, j, l = idx[k]
        warm = [q_out[lookup[m]] for m in ((i + a, j + b, l + c) for a, b, c in neighbours) if m in lookup and converged[lookup[m]]]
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
            m = lookup.get((i + a, j + b, l + c))
            if m is not None and not visited[m]:
                visited[m] = True
                order.append(m)
        bar.update(done)
    bar.close()
    return WorkspaceResult(
        pts, idx, in_cs[idx[:, 0], idx[:, 1], idx[:, 2]], converged, reachable, gate_ok, q_out, angle, tuple(codes),
        (xs, ys, zs), float(step_m), time.perf_counter() - t_start,
    )


# ------------------------------------------------------------------ figures


def top_surface(res: WorkspaceResult, which: np.ndarray | None = None) -> np.ndarray:
    """(nx, ny) height of the highest point of the set in each x-y column (NaN where empty)."""
    xs, ys, zs = res.axes
    which = res.reachable if which is None else which
    top = np.full((len(xs), len(ys)), np.nan)
    for (i, j, l), ok in zip(res.index, which):
        if ok and not (zs[l] <= top[i, j]):
            top[i, j] = zs[l]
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


def write_figures(res: WorkspaceResult, scene, out: Path) -> tuple[Path, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs, ys, _ = res.axes
    top = top_surface(res)
    mm = 1e3
    port = np.asarray(scene.port.center_m) * mm

    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(111, projection="3d")
    k = scene.kidney.mesh
    ax.plot_trisurf(k.vertices[:, 0] * mm, k.vertices[:, 1] * mm, k.vertices[:, 2] * mm, triangles=k.faces, color=(0.6, 0.6, 0.65, 0.08), linewidth=0)
    edge = outline_mask(res)
    p = res.points_m[edge] * mm
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=2, c="red", depthshade=False, label="outline of the reachable workspace")
    X, Y = np.meshgrid(xs * mm, ys * mm, indexing="ij")
    if np.any(np.isfinite(top)):
        ax.plot_surface(X, Y, np.where(np.isfinite(top), top * mm, np.nan), cmap="jet", alpha=0.7, linewidth=0, vmin=np.nanmin(top) * mm, vmax=np.nanmax(top) * mm)
    ax.scatter([port[0]], [port[1]], [port[2]], c="k", s=30, marker="v", label="entry point (rcm)")
    ax.set_xlabel("x-axis (mm)")
    ax.set_ylabel("y-axis (mm)")
    ax.set_zlabel("z-axis (mm)")
    f = res.fractions()
    ax.set_title(f"constrained tip workspace in the kidney: {100 * f['kidney_reachable_fraction']:.1f} % of its volume")
    ax.legend(loc="upper left", fontsize=8)
    p3 = out / "workspace_3d.png"
    fig.savefig(p3, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    if np.any(np.isfinite(top)):
        cs = ax.contourf(X, Y, np.where(np.isfinite(top), top * mm, np.nan), levels=12, cmap="jet")
        fig.colorbar(cs, ax=ax, label="top surface z (mm)")
    kb = scene.kidney.mesh.bounds * mm
    ax.plot([kb[0][0], kb[1][0], kb[1][0], kb[0][0], kb[0][0]], [kb[0][1], kb[0][1], kb[1][1], kb[1][1], kb[0][1]], "k:", lw=0.8, label="kidney bounds")
    ax.plot(port[0], port[1], "kv", label="entry point (rcm)")
    ax.set_xlabel("x-axis (mm)")
    ax.set_ylabel("y-axis (mm)")
    ax.set_aspect("equal")
    ax.set_title("contour of the workspace's top surface (x-y)")
    ax.legend(loc="lower left", fontsize=8)
    p2 = out / "workspace_top_contour.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return p3, p2


def write_outputs(res: WorkspaceResult, scene, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out / "workspace.npz",
        points_m=res.points_m, index=res.index, in_collecting_system=res.in_collecting_system,
        converged=res.converged, reachable=res.reachable, gate_ok=res.gate_ok, q=res.q,
        surface_angle_deg=res.surface_angle_deg, codes=np.array(res.codes), step_m=res.step_m,
        port_m=np.asarray(scene.port.center_m),
    )
    p3, p2 = write_figures(res, scene, out)
    summary = {
        "scene": scene.name,
        "step_m": res.step_m,
        "rcm_m": [float(v) for v in scene.port.center_m],
        **res.fractions(),
        "seconds": res.seconds,
        "files": ["workspace.npz", p3.name, p2.name],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def run(args) -> int:
    from .scene import SceneError, load_scene

    try:
        scene = load_scene(args.scene)
        res = evaluate(scene, float(args.step_m), progress=not args.no_progress)
    except (SceneError, WorkspaceError) as e:
        print(f"pcnl-twin workspace: {e}", file=sys.stderr)
        return 2
    s = write_outputs(res, scene, Path(args.out))
    print(
        f"workspace at {s['step_m'] * 1e3:g} mm: {s['kidney_points']} kidney points, "
        f"reachable {100 * s['kidney_reachable_fraction']:.1f} % of the kidney volume and "
        f"{100 * s['collecting_system_reachable_fraction']:.1f} % of the collecting system "
        f"(every gate check: {100 * s['kidney_gate_accepted_fraction']:.1f} % / "
        f"{100 * s['collecting_system_gate_accepted_fraction']:.1f} %); {s['seconds']:.1f} s; wrote {args.out}"
    )
    return 0
