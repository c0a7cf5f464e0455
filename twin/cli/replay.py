"""``pcnl-twin replay FILE.mcap``: replay a recorded shadow-mode session through the gate, and score it.

    pcnl-twin replay sessions/20260101T120000Z-shadow/session.mcap [--out DIR] [--realtime]
        [--key-file lab.key] [--surface-angle-min-deg 21]

Feeds the recorded Falcon and robot records (and operator commands), at their recorded times on a
simulated clock, into a fresh twin loop with the recording's scene, settings and haptic field, and
compares what it approves with what the node approved (:mod:`twin.recording.replay`): the first
difference is printed and the exit status is 1. Then prints the six criteria of each trial from
the recording and writes one PNG per trial (tip speed, force, clearance, kidney-surface angle,
the gate's rejections marked) to ``--out`` (default: the recording's folder). A file that is
missing, empty, cut short before its metadata, another program's, or of another wire version is
refused with one sentence (exit 2). A file cut short (the node was killed) is replayed up to its
last complete chunk.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from drivers.stop_signal import StopRequest


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="the recording (session.mcap)")
    p.add_argument(
        "--out", type=Path, default=None, help="folder for the per-trial PNGs (default: the recording's folder)"
    )
    p.add_argument("--realtime", action="store_true", help="replay at the recorded pace (default: as fast as it goes)")
    p.add_argument(
        "--key-file",
        default=None,
        help="verify each recorded input with this deployment key first (one that does not verify is refused by the "
        "replayed loop, as the node refused it). Without it the recorded inputs are trusted as genuine: the "
        "recording is taken as your own file (the key is never stored in it; the replay re-tags the records with "
        "a key of its own)",
    )
    p.add_argument(
        "--surface-angle-min-deg",
        type=float,
        default=None,
        help="replay with another kidney-surface angle limit (what-if): the replay then reports the first step the "
        "changed gate judges differently",
    )
    p.add_argument("--no-plots", action="store_true", help="do not write the per-trial PNGs")
    p.add_argument(
        "--view",
        action="store_true",
        help="then play the recorded session in the viewer (http://127.0.0.1:PORT) with a timeline: pause, scrub, "
        "speed; until Ctrl-C",
    )
    p.add_argument("--view-port", type=int, default=0, metavar="PORT", help="the viewer's port (default 0: a free one)")


def run(args: argparse.Namespace) -> int:
    from drivers.auth import KeyFileError, read_key_file
    from twin.recording.plots import plot_trial, trial_png_name
    from twin.recording.reader import RecordingFileError, open_recording
    from twin.recording.replay import ReplayError, materialize_scene, replay_recording
    from twin.recording.trials import recorded_trials

    try:
        rec = open_recording(args.file)
        verify_key = read_key_file(args.key_file) if args.key_file else None
    except (RecordingFileError, KeyFileError) as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    info = rec.info
    print(
        f"replay: {rec.path}: a {info.get('mode')} session recorded {info.get('created_utc', '?')} by pcnl-twin "
        f"{info.get('software_version', '?')}, field {info.get('field_id') or 'none'}"
    )
    if rec.truncated:
        print(f"replay: the file is cut short ({rec.truncation}); read up to its last complete chunk")
    overrides = {}
    if args.surface_angle_min_deg is not None:
        overrides["surface_angle_min_deg"] = args.surface_angle_min_deg
    status = 0
    if info.get("mode") == "shadow":
        t0 = time.monotonic()
        try:
            result = replay_recording(rec, verify_key=verify_key, gate_overrides=overrides, realtime=args.realtime)
        except (ReplayError, RecordingFileError) as exc:
            print(f"replay: {exc}", file=sys.stderr)
            return 2
        wall = time.monotonic() - t0
        for note in result.notes:
            print(f"replay: note: {note}")
        if result.mismatch is not None:
            print(f"replay: MISMATCH at {result.mismatch.sentence()}")
            status = 1
        elif result.lost_records:
            print(f"replay: the recorder lost {result.lost_records} records: the session cannot be verified in full")
            status = 1
        print(
            f"replay: {result.ticks} ticks replayed in {wall:.1f} s; {result.approvals} approvals, {result.verdicts} "
            f"published verdicts and {result.rejections} gate rejections compared"
            + (": all match" if status == 0 else " up to the difference")
        )
    else:
        print(f"replay: a {info.get('mode')!r} recording: nothing to replay through the loop; its trials follow")
    import tempfile

    from twin.scene import SceneError, load_scene

    stone_centers = None
    with tempfile.TemporaryDirectory(prefix="pcnl-replay-scene-") as tmp:
        try:
            stone_centers = dict(load_scene(materialize_scene(rec, Path(tmp))).stone_centers)
        except (ReplayError, SceneError):
            pass
    trials = recorded_trials(rec, stone_centers)
    if not trials:
        print("replay: no trial in the recording (a live trial is an engagement of the entry point)")
    out = args.out if args.out is not None else rec.path.parent
    limit = overrides.get("surface_angle_min_deg", _recorded_angle_limit(rec))
    for i, trial in enumerate(trials, 1):
        head = f"trial {i} {trial.name} (stone {trial.stone or '?'}, {len(trial.t_s)} ticks)"
        if trial.score is not None:
            print(f"{head}: {trial.score.table_mm()} [{trial.score_source}]")
        else:
            print(f"{head}: not scored: {trial.score_error}")
        if not args.no_plots:
            try:
                out.mkdir(parents=True, exist_ok=True)
                png = plot_trial(trial, out / trial_png_name(trial, i), angle_limit_deg=limit)
            except OSError as exc:
                print(f"replay: cannot write the plot to {out}: {exc.strerror or exc}", file=sys.stderr)
                return 2
            print(f"  {png}")
    if args.view:
        view_status = _play_in_viewer(rec, args.view_port)
        if view_status:
            return view_status
    return status


def _play_in_viewer(rec, port: int) -> int:
    """Serve the viewer and play the recorded ticks on its timeline until SIGINT/SIGTERM."""
    import tempfile

    from twin.recording.playback import Playback, PlaybackError, recorded_ticks
    from twin.recording.reader import RecordingFileError
    from twin.recording.replay import ReplayError, materialize_scene
    from twin.recording.writer import TOPIC_TICK
    from twin.scene import SceneError, load_scene
    from twin.viewer import TwinViewer, ViewerError

    try:
        ticks = recorded_ticks(rec.json(TOPIC_TICK))
        with tempfile.TemporaryDirectory(prefix="pcnl-replay-view-") as tmp:
            scene = load_scene(materialize_scene(rec, Path(tmp)))
        viewer = TwinViewer(scene, port=port, title=f"replay of {rec.path.name}")
    except (PlaybackError, RecordingFileError, ReplayError, SceneError, ViewerError) as exc:
        print(f"replay: cannot play it in the viewer: {exc}", file=sys.stderr)
        return 2
    stop = StopRequest().install()
    try:
        playback = Playback(ticks, viewer)
        print(f"replay: open {viewer.url} in a browser ({len(ticks)} ticks; Ctrl-C to stop)", flush=True)
        playback.run(stop)
    finally:
        stop.restore()
        viewer.close()
    return 0


def _recorded_angle_limit(rec) -> float | None:
    import json

    try:
        return float(json.loads(rec.session["gate_config"])["surface_angle_min_deg"])
    except (KeyError, ValueError, TypeError):
        return None
