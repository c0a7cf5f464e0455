"""``pcnl-twin keygen --out FILE``: make a deployment key (mode 0600) for the twin, the drivers and the console.

Copy the file to every machine of the rig over a channel you trust, and pass it with ``--key-file``
(or ``$PCNL_KEY_FILE``). The key itself is never printed; its id is, so that two machines can be
checked to hold the same key.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="where to write the key file")
    p.add_argument(
        "--force", action="store_true", help="replace an existing key file (every node then needs the new one)"
    )


def run(args: argparse.Namespace) -> int:
    from drivers.auth import KeyFileError, write_key_file

    try:
        key = write_key_file(args.out, overwrite=args.force)
    except KeyFileError as exc:
        print(f"keygen: {exc}", file=sys.stderr)
        return 2
    print(f"keygen: wrote {args.out} (key id {key.key_id}, mode 600)")
    return 0
