"""``pcnl-twin workspace``: the constrained tool-tip workspace inside the kidney (paper Fig. 6).

Runs :func:`twin.workspace.evaluate` (the grid, the IK and the gate's judgement are
described there) with a progress bar on stderr unless ``--no-progress``.

Outputs in ``--out`` (default ``out/workspace``): ``workspace.npz`` (grid points, flags,
joint solutions, angles, reason codes), ``summary.json`` (fractions of the kidney and
collecting-system volume reached, counts, timings), ``workspace_3d.png`` (outline of the
reachable set inside the kidney, top surface coloured by height) and
``workspace_top_contour.png`` (contour of the reachable set's top surface in x-y).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from twin.workspace import WorkspaceError, WorkspaceResult, evaluate, outline_mask, top_surface


def add_arguments(p) -> None:
    p.add_argument("--scene", default=None, help="scene TOML (default: assets/scene.toml)")
    p.add_argument("--step-m", type=float, default=0.002, help="grid spacing in metres (default 0.002)")
    p.add_argument("--out", default="out/workspace", help="output directory (default out/workspace)")
    p.add_argument("--no-progress", action="store_true", help="do not draw the progress bar")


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
    ax.plot_trisurf(
        k.vertices[:, 0] * mm,
        k.vertices[:, 1] * mm,
        k.vertices[:, 2] * mm,
        triangles=k.faces,
        color=(0.6, 0.6, 0.65, 0.08),
        linewidth=0,
    )
    edge = outline_mask(res)
    p = res.points_m[edge] * mm
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=2, c="red", depthshade=False, label="outline of the reachable workspace")
    X, Y = np.meshgrid(xs * mm, ys * mm, indexing="ij")
    if np.any(np.isfinite(top)):
        ax.plot_surface(
            X,
            Y,
            np.where(np.isfinite(top), top * mm, np.nan),
            cmap="jet",
            alpha=0.7,
            linewidth=0,
            vmin=np.nanmin(top) * mm,
            vmax=np.nanmax(top) * mm,
        )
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
    ax.plot(
        [kb[0][0], kb[1][0], kb[1][0], kb[0][0], kb[0][0]],
        [kb[0][1], kb[0][1], kb[1][1], kb[1][1], kb[0][1]],
        "k:",
        lw=0.8,
        label="kidney bounds",
    )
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
        points_m=res.points_m,
        index=res.index,
        in_collecting_system=res.in_collecting_system,
        converged=res.converged,
        reachable=res.reachable,
        gate_ok=res.gate_ok,
        q=res.q,
        surface_angle_deg=res.surface_angle_deg,
        codes=np.array(res.codes),
        step_m=res.step_m,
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
    from twin.cli.progress import ProgressBar
    from twin.scene import SceneError, load_scene

    try:
        scene = load_scene(args.scene)
        with ProgressBar("workspace", unit="point") as bar:
            res = evaluate(scene, float(args.step_m), on_progress=None if args.no_progress else bar)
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
