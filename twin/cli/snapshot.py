"""``pcnl-twin snapshot``: render the scene headless (pybullet TinyRenderer) to a PNG.

The arm is posed at ``--q`` (six joint angles, rad), or at the constrained-IK
access to ``--stone`` (rcm at the port, tip at that stone), or at the scene's
``home_q`` when neither is given. The camera is fixed (``twin.world``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from twin.scene import SceneError, load_scene


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", type=Path, default=None, help="scene file (default assets/scene.toml)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--q", type=float, nargs=6, metavar="Q", help="joint angles q1..q6, rad (default: the scene's home_q)"
    )
    g.add_argument("--stone", help="pose the arm at the RCM access to this stone (constrained IK through the port)")
    p.add_argument("--out", type=Path, default=Path("out/snapshot.png"), help="PNG to write (default out/snapshot.png)")
    p.add_argument("--width", type=int, default=960, help="image width, pixels")
    p.add_argument("--height", type=int, default=720, help="image height, pixels")


def run(args: argparse.Namespace) -> int:
    from twin.world import JointCommandError, TwinWorld

    try:
        scene = load_scene(args.scene)
    except SceneError as exc:
        print(f"pcnl-twin snapshot: {exc}", file=sys.stderr)
        return 2
    q = scene.home_q if args.q is None else args.q
    if args.stone is not None:
        from twin.scene_check import check_stone_access

        if args.stone not in scene.stones:
            print(
                f"pcnl-twin snapshot: unknown stone {args.stone!r}; the scene has {sorted(scene.stones)}",
                file=sys.stderr,
            )
            return 2
        access = {a.stone: a for a in check_stone_access(scene)}[args.stone]
        if not access.converged:
            print(f"pcnl-twin snapshot: the constrained IK did not reach {args.stone}", file=sys.stderr)
            return 1
        q = access.q
    with TwinWorld(scene) as world:
        try:
            world.set_joint_state(q)
            out = world.snapshot(args.out, args.width, args.height)
        except (JointCommandError, ValueError) as exc:
            print(f"pcnl-twin snapshot: {exc}", file=sys.stderr)
            return 2
        tip = world.tip()
    print(f"wrote {out} (tip at {tip[0]:.4f} {tip[1]:.4f} {tip[2]:.4f} m)")
    return 0
