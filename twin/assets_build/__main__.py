"""Regenerate the committed assets: ``python -m twin.assets_build [--check]``.

Writes ``assets/phantom/*.stl`` (the phantom, in its own frame) and
``assets/meca500/meca500.urdf`` (from ``ik.params``, with the scene's tool).
With ``--check`` nothing is written; the exit status is 1 if any committed
file differs from what the generators produce.
"""

from __future__ import annotations

import argparse
import sys

from . import outputs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m twin.assets_build", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="compare with the committed files instead of writing")
    p.add_argument("--scene", default=None, help="scene file whose tool the URDF carries (default assets/scene.toml)")
    args = p.parse_args(argv)
    stale = []
    for path, data in outputs.generate(args.scene).items():
        if args.check:
            if not path.is_file() or not outputs.same_content(path, data):
                stale.append(path)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
            print(f"wrote {path.relative_to(outputs.ASSETS_DIR.parent)}")
    for path in stale:
        print(f"stale: {path.relative_to(outputs.ASSETS_DIR.parent)}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    raise SystemExit(main())
