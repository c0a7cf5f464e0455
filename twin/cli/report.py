"""``pcnl-twin report``: a trainer's HTML report from the training database.

    pcnl-twin report --db training.sqlite --trainee T01 [--out report.html] [--demos DIR] [--scene FILE]
    pcnl-twin report --db training.sqlite --cohort [--out cohort.html]

One self-contained page (figures embedded): a trainee's learning curves, latest tip path against the
expert paths and place in the cohort; or the cohort's box plots per group (Figs. 9-10), criteria per
trial and Table 3 (:mod:`twin.training.report`). Exit codes: 0 written, 2 bad input (one line on
stderr: an unknown trainee, an empty database, a missing recording; nothing is written).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", type=Path, required=True, help="the training database (SQLite file)")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--trainee", default=None, metavar="ID", help="the trainee's id")
    who.add_argument("--cohort", action="store_true", help="the group view of every trainee")
    p.add_argument("--out", type=Path, default=None, help="the page to write (default report-<ID>.html, cohort.html)")
    p.add_argument("--demos", type=Path, default=None, help="the expert demonstrations (default: assets/demos)")
    p.add_argument("--scene", type=Path, default=None, help="scene file for the stone positions (default scene)")


def run(args) -> int:
    from haptics.demos import DemoFormatError
    from twin.recording.reader import RecordingFileError
    from twin.scene import SceneError, load_scene
    from twin.training.db import TrainingDB, TrainingDBError
    from twin.training.report import cohort_report, trainee_report, write_report

    out = args.out or Path("cohort.html" if args.cohort else f"report-{args.trainee}.html")
    try:
        if not out.parent.is_dir():
            raise TrainingDBError(f"the folder {out.parent} for {out.name} does not exist")
        with TrainingDB(args.db, create=False) as db:
            if args.cohort:
                page = cohort_report(db)
            else:
                page = trainee_report(db, args.trainee, demos_dir=args.demos, scene=load_scene(args.scene))
        write_report(out, page)
    except (TrainingDBError, RecordingFileError, DemoFormatError, SceneError) as exc:
        print(f"pcnl-twin report: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({len(page) / 1e3:.0f} kB)")
    return 0
