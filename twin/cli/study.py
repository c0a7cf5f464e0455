"""``pcnl-twin study``: the paper's three-group protocol on the calibrated simulated trainee cohort.

Parses the arguments and calls :func:`twin.training.study.run_study`; the protocol, the outputs and what
a simulated cohort can and cannot show are in that module and in ``docs/cohort.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--groups", type=int, default=3, help="the paper's groups to run, in order: 1, 2 or 3 (default 3)")
    p.add_argument("--trainees", type=int, default=6, help="simulated trainees per group (default 6)")
    p.add_argument(
        "--trials", type=int, default=5, help="trials per trainee; the last two are the evaluation (default 5)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (new or empty of a previous study)")
    p.add_argument("--seed", type=int, default=0, help="cohort seed (default 0: group 1 is the calibration's cohort)")
    p.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: the machine's cores)"
    )
    p.add_argument("--scene", type=Path, default=None, help="scene file (default assets/scene.toml)")
    p.add_argument("--stone", default=None, help="the stone every trial reaches (default stone_lower)")


def run(args: argparse.Namespace) -> int:
    from twin.cli.progress import ProgressBar
    from twin.training.cohort import STUDY_STONE, CohortError
    from twin.training.study import StudyConfig, StudyError, format_table3, run_study

    try:
        config = StudyConfig(
            out=args.out,
            groups=args.groups,
            trainees=args.trainees,
            trials=args.trials,
            seed=args.seed,
            jobs=args.jobs,
            scene_path=args.scene,
            stone=args.stone or STUDY_STONE,
        )
        with ProgressBar("study", unit="trial") as bar:
            result = run_study(config, on_progress=bar)
    except (StudyError, CohortError) as exc:
        print(f"pcnl-twin study: {exc}", file=sys.stderr)
        return 2
    print(format_table3(result))
    for name, path in result.files.items():
        print(f"wrote {name}: {path}")
    print(f"recordings: {Path(config.out) / 'recordings'} ({len(result.trials)} trials)")
    return 0
