"""``pcnl-twin field``: build a baked potential field from demonstrations, or draw one.

    pcnl-twin field build --demos assets/demos --out field.npz [--scene assets/scene.toml]
    pcnl-twin field show field.npz --out field.png

A thin shell over :mod:`haptics` (the field is eqs. 19-25 of the paper, section 3.1).
``build`` bakes over the demonstrations' bounding box grown by ``--margin-m`` (or the box
given by ``--lower``/``--upper``) and shows a progress bar on stderr. ``show`` draws two
slices through the port with force arrows (like the paper's Fig. 3) and the
demonstration points.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    b = sub.add_parser("build", help="bake a field file from demonstration files")
    b.add_argument(
        "--demos", nargs="+", type=Path, required=True, help="demonstration files (*.csv) or directories of them"
    )
    b.add_argument("--out", type=Path, required=True, help="the field file to write (.npz)")
    b.add_argument("--scene", type=Path, default=None, help="scene file (default: assets/scene.toml)")
    b.add_argument("--resample-m", type=float, default=None, help="demonstration re-sampling spacing (m)")
    b.add_argument("--sigma-m", type=float, default=None, help="kernel influence radius sigma (m)")
    b.add_argument("--grid-m", type=float, default=None, help="grid spacing (m, default 0.001)")
    b.add_argument("--margin-m", type=float, default=None, help="box margin around the demonstrations (m)")
    b.add_argument(
        "--lower",
        type=float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="box lower corner (m); with --upper replaces the margin box",
    )
    b.add_argument("--upper", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"))
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    s = sub.add_parser("show", help="draw force slices of a field file to an image")
    s.add_argument("field", type=Path, help="field file (.npz)")
    s.add_argument("--out", type=Path, required=True, help="image to write (.png)")
    s.add_argument("--step-m", type=float, default=0.004, help="arrow spacing (m)")


def _build(args) -> int:
    from haptics import GridSpec, bake_field, save_field
    from haptics.defaults import DEFAULT_MARGIN_M, grid_around
    from haptics.demos import load_demonstrations
    from haptics.field import DEFAULT_SIGMA_M, DEFAULT_SPACING_M, PotentialField
    from twin.cli.progress import ProgressBar
    from twin.scene import load_scene

    scene = load_scene(args.scene)
    demos = load_demonstrations(args.demos)
    field = PotentialField.from_demonstrations(
        demos, scene, spacing_m=args.resample_m or DEFAULT_SPACING_M, sigma_m=args.sigma_m or DEFAULT_SIGMA_M
    )
    spacing = args.grid_m or 1e-3
    if (args.lower is None) != (args.upper is None):
        raise ValueError("give both --lower and --upper, or neither")
    if args.lower is not None:
        grid = GridSpec.covering(args.lower, args.upper, spacing)
    else:
        grid = grid_around(field.points, DEFAULT_MARGIN_M if args.margin_m is None else args.margin_m, spacing)
    with ProgressBar("baking field", unit="node") as bar:
        baked = bake_field(field, grid, progress=None if args.quiet else bar)
    save_field(args.out, baked)
    st = baked.stats
    if st is None:
        raise RuntimeError("bake_field returned a field without its statistics")
    print(
        f"wrote {args.out}: {len(demos)} demonstrations, {field.n_points} points, grid {grid.shape} "
        f"at {grid.spacing_m * 1e3:g} mm, {st.values_bytes / 1e6:.1f} MB, baked in {st.seconds:.1f} s"
    )
    return 0


def _show(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from haptics import load_field

    baked = load_field(args.field)
    if baked.field is None:
        raise RuntimeError(f"{args.field}: the field file holds no field parameters")
    pts = baked.field.points
    lo = np.asarray(baked.grid.origin_m)
    hi = np.asarray(baked.grid.upper_m)
    centre = pts[np.argmax(baked.field.stiffness)] if pts.size else (lo + hi) / 2
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, (a, b, fixed, label) in zip(axes, ((0, 2, 1, "y"), (1, 2, 0, "x")), strict=True):
        ua = np.arange(lo[a], hi[a] + 1e-12, args.step_m)
        ub = np.arange(lo[b], hi[b] + 1e-12, args.step_m)
        A, B = np.meshgrid(ua, ub, indexing="ij")
        x = np.zeros((A.size, 3))
        x[:, a], x[:, b], x[:, fixed] = A.ravel(), B.ravel(), centre[fixed]
        f = baked.force(x)
        mag = np.linalg.norm(f, axis=1)
        # Arrows show the in-plane direction (unit length 0.8 step); colour is |F|.
        inplane = np.hypot(f[:, a], f[:, b])
        unit = np.where(inplane > 1e-9, 1.0 / np.maximum(inplane, 1e-9), 0.0)
        q = ax.quiver(
            x[:, a] * 1e3,
            x[:, b] * 1e3,
            f[:, a] * unit,
            f[:, b] * unit,
            mag,
            cmap="viridis",
            angles="xy",
            scale_units="xy",
            scale=1.0 / (0.8 * args.step_m * 1e3),
            width=0.003,
        )
        near = np.abs(pts[:, fixed] - centre[fixed]) < 0.01
        ax.plot(pts[~near, a] * 1e3, pts[~near, b] * 1e3, ".", color="0.7", ms=1, label="demonstrations")
        ax.plot(pts[near, a] * 1e3, pts[near, b] * 1e3, ".", color="k", ms=2, label="within 10 mm of the slice")
        ax.set_xlabel(f"{'xyz'[a]} (mm)")
        ax.set_ylabel(f"{'xyz'[b]} (mm)")
        ax.set_title(f"force in the plane {label} = {centre[fixed] * 1e3:.1f} mm")
        ax.set_aspect("equal")
        fig.colorbar(q, ax=ax, label="|F| (N)")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{args.field.name}: {len(baked.demo_names)} demonstrations ({', '.join(baked.demo_names)})")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


def run(args) -> int:
    from haptics import FieldFileError
    from haptics.demos import DemoFormatError

    try:
        return _build(args) if args.action == "build" else _show(args)
    except (DemoFormatError, FieldFileError, ValueError) as exc:
        print(f"pcnl-twin field: {exc}", file=sys.stderr)
        return 2
