"""``pcnl-twin export FILE.mcap --csv DIR``: the per-trial CSV logs of a rehearsal's recording.

The rehearsal records its session as one MCAP file; the CSV logs are an export of it
(:mod:`twin.recording.export`): one ``<trial>.csv`` per trial in ``DIR``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="a rehearsal's session recording (.mcap)")
    p.add_argument("--csv", type=Path, required=True, metavar="DIR", help="write one CSV log per trial into DIR")


def run(args: argparse.Namespace) -> int:
    from twin.recording.export import ExportError, export_csv

    try:
        done = export_csv(args.recording, args.csv)
    except ExportError as exc:
        print(f"pcnl-twin export: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {len(done.files)} CSV log(s), {done.rows} rows, to {args.csv}: " + ", ".join(f.name for f in done.files)
    )
    if done.incomplete:
        print(
            f"pcnl-twin export: {args.recording}: the recording ends inside trial(s) {', '.join(done.incomplete)}"
            + (" (it was not closed: the rehearsal was stopped)" if done.truncated else "")
            + "; their CSV logs hold the samples recorded until then",
            file=sys.stderr,
        )
        return 1
    return 0
