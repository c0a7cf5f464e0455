"""``pcnl-twin soak``: minutes of shadow-mode teleoperation on a loopback rig with faults injected at random.

    pcnl-twin soak --minutes 10 [--seed 1] [--out DIR]

Prints one line per fault and a summary line; exit 0 when every check held (see :mod:`twin.soak`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=10.0, help="how long to run (default %(default)s)")
    p.add_argument("--seed", type=int, default=1, help="seed of the fault schedule (default %(default)s)")
    p.add_argument(
        "--warmup-s",
        type=float,
        default=30.0,
        help="teleoperation before the warm-up's round of every fault once; the memory baseline follows it "
        "(default %(default)s)",
    )
    p.add_argument("--out", type=Path, default=None, help="keep the nodes' logs and a summary.json here")


def run(args: argparse.Namespace) -> int:
    from twin.soak import run_soak

    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    summary = run_soak(
        args.minutes * 60.0,
        seed=args.seed,
        log_dir=args.out,
        warmup_s=args.warmup_s,
        progress=lambda s: print(s, flush=True),
    )
    print(summary.line(), flush=True)
    if args.out is not None:
        (args.out / "summary.json").write_text(
            json.dumps(
                {
                    "ok": summary.ok,
                    "line": summary.line(),
                    "faults": summary.faults,
                    "failures": [f.fault + ": " + f.detail for f in summary.failures],
                    "rss_growth": summary.rss_growth,
                    "rss_samples": [{"t_s": round(t, 1), "rss_bytes": rss} for t, rss in summary.rss_samples],
                    "spurious_stops": summary.spurious_stops,
                    "spurious_causes": summary.spurious_causes,
                },
                indent=2,
            )
            + "\n"
        )
    return 0 if summary.ok else 1
