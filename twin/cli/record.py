"""``pcnl-twin record``: record a running system from outside into one MCAP file (read-only).

    pcnl-twin record --connect tcp/127.0.0.1:7447 [--connect ...] [--keys 'pcnl/**'] --out run.mcap [--duration-s T]

Like ``ros2 bag record``: every record on the matching keys, byte for byte, until SIGINT/SIGTERM
or ``--duration-s`` (:mod:`twin.recording.external`). It never publishes. Peers do not forward for
each other (gossip is off): connect to each node whose records you want. The twin node records its
own sessions (with its ticks, which ``pcnl-twin replay`` needs); this records anything else.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from drivers.bus_config import add_bus_arguments, bus_from_args
from drivers.stop_signal import StopRequest


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument(
        "--keys", action="append", default=None, metavar="EXPR", help="key expression, repeatable (default pcnl/**)"
    )
    p.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    p.add_argument(
        "--duration-s", type=float, default=0.0, help="stop after this many seconds (0: until SIGINT/SIGTERM)"
    )
    p.add_argument("--scene", type=Path, default=None, help="attach this scene (and its meshes) to the file")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")


def run(args: argparse.Namespace) -> int:
    from twin.recording.external import record_system
    from twin.recording.writer import RecordingError

    if not (math.isfinite(args.duration_s) and args.duration_s >= 0):
        print(f"record: --duration-s must be >= 0, got {args.duration_s}", file=sys.stderr)
        return 2
    if not args.connect and not args.listen and args.zenoh_config is None:
        print("record: give at least one --connect (or --listen, or a --zenoh-config) endpoint", file=sys.stderr)
        return 2
    stop = StopRequest().install()  # SIGTERM/SIGINT
    print(f"record: recording {' '.join(args.keys or ['pcnl/**'])} into {args.out}", flush=True)
    try:
        result = record_system(
            args.connect,
            args.keys or ["pcnl/**"],
            args.out,
            stop=stop,
            duration_s=args.duration_s,
            listen=args.listen,
            scene_path=args.scene,
            overwrite=args.overwrite,
            open_bus=lambda: bus_from_args(args, "recorder"),
        )
    except (RecordingError, ValueError) as exc:
        print(f"record: {exc}", file=sys.stderr)
        return 2
    s = result.stats
    print(
        f"record: {s.records} records on {len(result.keys_seen)} keys in {result.duration_s:.1f} s into {s.path}"
        + (f"; {s.lost} LOST" if s.lost else "")
        + (f"; {s.error}" if s.error else ""),
        flush=True,
    )
    return 1 if s.error else 0
