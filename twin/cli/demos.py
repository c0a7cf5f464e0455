"""``pcnl-twin demos``: expert demonstrations recorded on the rig, and their check.

    pcnl-twin demos record --stone stone_lower --out demos/stone_lower-expert1.csv --from-recording session.mcap
    pcnl-twin demos record --stone stone_lower --out demos/stone_lower-expert1.csv --connect tcp/127.0.0.1:7447
    pcnl-twin demos check demos/

``record`` cuts the access (the descent to the port, the RCM engagement, to the stone) out of a
session recording, or out of the
live bus recorded until Ctrl-C / ``--duration-s`` (kept beside the CSV as ``<out>.mcap``), resamples
it to 50 Hz and writes it in the demonstration CSV format (:mod:`twin.training.demos`,
:mod:`haptics.demos`). The demonstration is named ``<stone>-<rest of the file name>``. ``check``
prints each demonstration's six criteria and gate replay, and exits 1 if one is rejected (the gate
refuses one of its steps, or it misses its stone). Workflow: ``docs/training.md``.
Exit codes: 0 done, 1 a demonstration rejected, 2 bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

from drivers.bus_config import add_bus_arguments, bus_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    r = sub.add_parser("record", help="a recorded session (or the live bus) -> one demonstration CSV")
    r.add_argument("--stone", required=True, help="the stone the expert reached (a scene stone name)")
    r.add_argument("--out", type=Path, required=True, help="the demonstration file to write (.csv)")
    r.add_argument("--from-recording", type=Path, default=None, metavar="FILE.mcap", help="a session recording")
    add_bus_arguments(r)
    r.add_argument("--prefix", default="pcnl", help="the bus key prefix (live, or a bus-only recording)")
    r.add_argument("--duration-s", type=float, default=0.0, help="live: stop after this long (0: at Ctrl-C)")
    r.add_argument("--scene", type=Path, default=None, help="scene file (default: the recording's, else the default)")
    r.add_argument("--trial", default=None, help="the trial's name in the recording (default: the last one)")
    r.add_argument("--rate-hz", type=float, default=50.0, help="the demonstration's sample rate (Hz)")
    r.add_argument("--goal-radius-mm", type=float, default=2.0, help="the stone is reached within this (mm)")
    r.add_argument("--overwrite", action="store_true", help="replace an existing demonstration file")
    c = sub.add_parser("check", help="criteria and gate replay of each demonstration; reject the unsafe ones")
    c.add_argument("demos", nargs="+", type=Path, help="demonstration files (*.csv) or folders of them")
    c.add_argument("--scene", type=Path, default=None, help="scene file (default: assets/scene.toml)")
    c.add_argument("--goal-radius-mm", type=float, default=2.0, help="the stone is reached within this (mm)")


def _scene_for(recording: Path | None, scene_path: Path | None, tmp: str):
    from twin.recording.reader import open_recording
    from twin.recording.replay import ReplayError, materialize_scene
    from twin.scene import load_scene

    if scene_path is not None or recording is None:
        return load_scene(scene_path)
    try:
        return load_scene(materialize_scene(open_recording(recording), Path(tmp)))
    except ReplayError:
        return load_scene(None)  # a recording without its scene (pcnl-twin record without --scene)


def _record(args) -> int:
    from haptics.demos import save_demonstration
    from twin.training.demos import demo_name, demonstration_from_recording

    live = bool(args.connect or args.listen or args.zenoh_config)
    if (args.from_recording is None) == (not live):
        print("demos record: give either --from-recording FILE.mcap or --connect ENDPOINT (not both)", file=sys.stderr)
        return 2
    for label, v in (("--rate-hz", args.rate_hz), ("--goal-radius-mm", args.goal_radius_mm)):
        if not (math.isfinite(v) and v > 0):
            print(f"demos record: {label} must be a positive number, got {v}", file=sys.stderr)
            return 2
    if args.out.exists() and not args.overwrite:
        print(f"demos record: {args.out} exists (an expert's demonstration is never replaced silently: "
              "choose another name, or --overwrite)", file=sys.stderr)  # fmt: skip
        return 2
    if not args.out.parent.is_dir():
        print(f"demos record: the folder {args.out.parent} does not exist", file=sys.stderr)
        return 2
    recording = args.from_recording
    if live:
        from drivers.stop_signal import StopRequest
        from twin.recording.external import record_system

        recording = args.out.with_suffix(".mcap")
        stop = StopRequest().install()
        print(f"demos record: recording {args.prefix}/** into {recording}; perform the access, then Ctrl-C", flush=True)
        result = record_system(
            args.connect,
            [f"{args.prefix}/**"],
            recording,
            stop=stop,
            duration_s=args.duration_s,
            listen=args.listen,
            scene_path=args.scene,
            overwrite=args.overwrite,
            open_bus=lambda: bus_from_args(args, "recorder"),
        )
        print(f"demos record: {result.stats.records} records in {result.duration_s:.1f} s", flush=True)
    with tempfile.TemporaryDirectory(prefix="pcnl-demo-scene-") as tmp:
        scene = _scene_for(recording, args.scene, tmp)
        got = demonstration_from_recording(
            recording,
            scene,
            args.stone,
            name=demo_name(args.stone, args.out),
            trial=args.trial,
            goal_radius_m=args.goal_radius_mm * 1e-3,
            rate_hz=args.rate_hz,
            prefix=args.prefix,
        )
    save_demonstration(args.out, got.demo)
    print(
        f"wrote {args.out}: demonstration {got.demo.name!r} from trial {got.trial} ({got.source}), "
        f"{got.duration_s:.2f} s (the descent, the RCM engaged at {got.engaged_at_s:.2f} s, then to within "
        f"{args.goal_radius_mm:g} mm of {got.stone}), {got.samples_in} samples -> {got.demo.n_samples} at "
        f"{args.rate_hz:g} Hz"
    )
    return 0


def _check(args) -> int:
    from haptics.demos import load_demonstrations
    from twin.gate import SafetyGate
    from twin.scene import load_scene
    from twin.training.demos import check_demonstration

    scene = load_scene(args.scene)
    gate = SafetyGate(scene)
    demos = load_demonstrations(args.demos)
    rejected = 0
    for demo in demos:
        c = check_demonstration(demo, scene, gate, goal_radius_m=args.goal_radius_mm * 1e-3)
        verdict = "accepted" if c.accepted else "REJECTED"
        print(f"{verdict}: {c.name} ({c.source}) -> {c.stone}, {demo.n_samples} samples")
        if c.score is not None:
            print(f"  {c.score.table_mm()}")
        print(f"  gate: {c.gate_steps - c.gate_rejected} of {c.gate_steps} steps accepted")
        for p in c.problems:
            print(f"  - {p}")
        rejected += not c.accepted
    print(
        f"{len(demos) - rejected} of {len(demos)} demonstrations accepted"
        + (f", {rejected} rejected" if rejected else "")
    )
    return 1 if rejected else 0


def run(args) -> int:
    from haptics.demos import DemoFormatError
    from twin.recording.reader import RecordingFileError
    from twin.scene import SceneError
    from twin.training.demos import DemoRecordError

    try:
        return _record(args) if args.action == "record" else _check(args)
    except (DemoFormatError, DemoRecordError, RecordingFileError, SceneError, OSError, ValueError) as exc:
        print(f"pcnl-twin demos {args.action}: {exc}", file=sys.stderr)
        return 2
