"""``pcnl-twin twin-node``: the twin's shadow-mode live loop as a Zenoh node (thin shell).

    pcnl-twin twin-node --scene assets/scene.toml --listen tcp/127.0.0.1:7447 --key-file lab.key \\
        [--rate-hz 500] [--no-haptics] [--falcon-stale-ms 20] [--robot-stale-ms 25] [--duration-s T] \\
        [--sessions-dir sessions] [--no-record] [--scale 1.0] [--clutch-button FORWARD] [--align catch-up|hold]
        [--clock-only]

Loads the scene, the safety gate, the pybullet twin (DIRECT, headless) and the baked
haptic field, then runs :class:`twin.live.TwinLoop` on a :class:`drivers.bus.ZenohBus`
until SIGTERM/SIGINT or ``--duration-s``. It needs the deployment key (``--key-file`` or
``$PCNL_KEY_FILE``). On exit it sends a STOP approval (the driver halts at once; a killed
twin is caught by the driver's stale-stream stop instead) and, with ``--stats-json``, writes
the loop's counters and per-tick compute statistics.

Every session is recorded (:mod:`twin.recording`) into ``--sessions-dir``/<UTC date-time>-shadow/
``session.mcap`` unless ``--no-record``: every bus record the node received or sent, its tick
reports, events, verdicts and trials, with the scene, the URDF and the settings the replay
(``pcnl-twin replay``) needs. A folder that cannot be written or a full disk stops the node at
start; a write error during the session is reported on the twin's event key (``RECORDING_FAILED``)
and the loop goes on.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bus_config import add_bus_arguments, bus_from_args
from drivers.falcon.codec import Buttons
from drivers.stop_signal import StopRequest
from drivers.wire import DEFAULT_PREFIX, Severity
from twin.teleop import AlignMode

if TYPE_CHECKING:
    from twin.live import LiveConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", type=Path, default=None, help="scene file (default assets/scene.toml)")
    add_bus_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key-expression prefix (default %(default)s)")
    p.add_argument("--rate-hz", type=float, default=500.0, help="loop rate (default %(default)s)")
    p.add_argument(
        "--falcon-stale-ms",
        type=float,
        default=30.0,
        help="a Falcon stream older than this stops the arm (default %(default)s)",
    )
    p.add_argument(
        "--robot-stale-ms",
        type=float,
        default=40.0,
        help="a robot-state stream older than this stops the arm (default %(default)s)",
    )
    p.add_argument(
        "--valid-for-ms",
        type=float,
        default=30.0,
        help="validity of each approval (default %(default)s; the driver's own limit applies too)",
    )
    p.add_argument("--key-file", default=None, help="the deployment key (default $PCNL_KEY_FILE); required")
    p.add_argument(
        "--operator",
        action="append",
        default=None,
        metavar="NAME",
        help="identity whose operator commands (reset) the twin obeys, repeatable (default: operator)",
    )
    p.add_argument(
        "--divergence-rad",
        type=float,
        default=0.05,
        help="measured-vs-approved bound beyond which approvals stop (default %(default)s)",
    )
    p.add_argument(
        "--button",
        choices=sorted(b.name for b in Buttons if b),
        default="CENTER",
        help="Falcon button that toggles the entry/RCM (default %(default)s)",
    )
    p.add_argument(
        "--clutch-button",
        choices=sorted(b.name for b in Buttons if b),
        default="FORWARD",
        help="Falcon button that clutches while held: the arm holds, the grip repositions, the release "
        "re-anchors (default %(default)s; not the --button)",
    )
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="motion scale, tip metres per grip metre, 0.1 to 2 (default %(default)s); the operator's "
        "'scale' command changes it while clutched",
    )
    p.add_argument(
        "--align",
        choices=[m.value.replace("_", "-") for m in AlignMode],
        default=AlignMode.CATCH_UP.value.replace("_", "-"),
        help="how following starts: catch-up brings the tip to the grip (absolute, then relative after a "
        "clutch), hold keeps the arm still and follows from wherever the grip is once it is still "
        "(default %(default)s)",
    )
    p.add_argument(
        "--clock-only",
        action="store_true",
        help="tick on the clock only (a new Falcon sample does not wake the loop; for comparison)",
    )
    p.add_argument("--no-haptics", action="store_true", help="no haptic guidance (zero force)")
    p.add_argument(
        "--haptics-at",
        choices=("falcon", "twin"),
        default="falcon",
        help="where the guidance field is rendered: 'falcon' (the Falcon driver, every device cycle, from the "
        "field file it finds by hash: --field/--field-dir there, or this machine's cache) or 'twin' (the twin "
        "evaluates it each tick and sends the force: a round trip; default %(default)s)",
    )
    p.add_argument(
        "--stone",
        default=None,
        help="the trial's target stone: guide along that stone's expert demonstrations only "
        "(default: every demonstration, which pulls toward whichever expert path is nearest)",
    )
    p.add_argument(
        "--no-home", action="store_true", help="do not move the arm to the scene's home pose before teleoperation"
    )
    p.add_argument(
        "--home-speed-rad-s",
        type=float,
        default=0.5,
        help="joint speed of the gate-checked move to the home pose (default %(default)s)",
    )
    p.add_argument(
        "--duration-s", type=float, default=0.0, help="stop after this many seconds (0: until SIGTERM/SIGINT)"
    )
    p.add_argument(
        "--stats-json", type=Path, default=None, help="write the loop's counters and compute statistics here at exit"
    )
    p.add_argument(
        "--sessions-dir",
        type=Path,
        default=Path("sessions"),
        help="record the session into a new folder <UTC date-time>-shadow/ here "
        "(default %(default)s/ in the working directory)",
    )
    p.add_argument("--no-record", action="store_true", help="do not record the session")
    from twin.cli.view import add_view_arguments  # --view, --view-port, --gui

    add_view_arguments(p)


def live_config(args: argparse.Namespace) -> LiveConfig:
    """The loop's settings from the parsed arguments (:class:`twin.live.LiveConfigError` names a bad one)."""
    from twin.live import LiveConfig

    return LiveConfig(
        rate_hz=args.rate_hz,
        falcon_stale_s=args.falcon_stale_ms * 1e-3,
        robot_stale_s=args.robot_stale_ms * 1e-3,
        valid_for_s=args.valid_for_ms * 1e-3,
        operators=tuple(args.operator or ("operator",)),
        divergence_rad=args.divergence_rad,
        button_mask=int(Buttons[args.button]),
        haptics=not args.no_haptics,
        go_home=not args.no_home,
        home_speed_rad_s=args.home_speed_rad_s,
        scale=args.scale,
        clutch_mask=int(Buttons[args.clutch_button]),
        align_mode=args.align.replace("-", "_"),
        event_driven=not args.clock_only,
        haptics_at=args.haptics_at,
    )


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from drivers.auth import KeyFileError, resolve_key_file
    from twin.cli.view import gui_problem, open_viewer
    from twin.live import LiveConfigError, TwinLoop
    from twin.scene import SceneError, load_scene
    from twin.viewer import ViewerError

    if TYPE_CHECKING:
        from drivers.bus import Bus
        from twin.recording.live import LiveRecording

    try:
        key = resolve_key_file(args.key_file)
        config = live_config(args)
        if not (math.isfinite(args.duration_s) and args.duration_s >= 0):
            raise LiveConfigError(f"--duration-s must be >= 0, got {args.duration_s}")
        scene = load_scene(args.scene)
        if args.stone is not None and args.stone not in scene.stone_centers:
            raise LiveConfigError(
                f"--stone {args.stone!r} is not a stone of the scene; it has {sorted(scene.stone_centers)}"
            )
        if gui_problem(args):
            raise LiveConfigError(gui_problem(args))
        viewer = open_viewer(args, scene, "shadow mode", stone=args.stone)
    except (LiveConfigError, SceneError, KeyFileError, ViewerError) as exc:
        print(f"twin-node: {exc}", file=sys.stderr)
        return 2
    stop = StopRequest().install()  # SIGTERM/SIGINT

    from drivers.wire import Keys
    from twin.gate import SafetyGate
    from twin.world import TwinWorld

    field = None
    if config.haptics:
        from haptics.defaults import default_field

        field = default_field(scene, target=args.stone)
    gate = SafetyGate(scene)
    try:
        bus: Bus = bus_from_args(args, "twin")
    except ValueError as exc:
        print(f"twin-node: {exc}", file=sys.stderr)
        return 2
    world = TwinWorld(scene, gui=args.gui)
    keys = Keys(args.prefix)
    recording: LiveRecording | None = None
    problems: list = []  # set once the loop exists: the recorder's problems go out as twin events
    if not args.no_record:
        from twin.recording.live import LiveRecording
        from twin.recording.writer import RecordingError

        def on_problem(code: str, text: str) -> None:
            for fn in problems:
                fn(code, text)

        try:
            recording = LiveRecording.open(
                args.sessions_dir,
                bus,
                scene=scene,
                urdf_path=world.urdf_path,
                gate_config=gate.config,
                config=config,
                keys=keys,
                field=field,
                stone=args.stone,
                argv=sys.argv[1:],
                on_problem=on_problem,
            )
        except RecordingError as exc:
            print(f"twin-node: {exc}", file=sys.stderr)
            bus.close()
            world.close()
            return 2
        bus = recording.bus
    loop = TwinLoop(bus, scene, config, key=key, keys=keys, gate=gate, world=world, field=field)
    if viewer is not None:
        # the viewer's observer on a thread of its own: the loop's thread only hands each tick over
        # (bench_session_overhead)
        loop.add_tick_observer(viewer.observe, on_thread=True)
    if recording is not None:
        problems.append(
            lambda code, text: loop.event(
                Severity.ERROR if code == "RECORDING_FAILED" else Severity.WARNING, code, text
            )
        )
        # the recording's ticks are queued in their place among the tick's bus records (the replay relies on
        # the file's order); the recorder's writer thread builds their reports and runs the trials on them
        recording.attach(loop)
        print(f"twin-node: recording the session to {recording.path}", flush=True)
    loop.event(
        Severity.INFO, "TWIN_READY", f"twin node ready at {config.rate_hz:g} Hz, haptics {'on' if field else 'off'}"
    )
    loop.start()
    print(f"twin-node: running at {config.rate_hz:g} Hz, prefix {args.prefix!r}, key {key.key_id}", flush=True)
    deadline = time.monotonic() + args.duration_s if args.duration_s > 0 else math.inf
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(min(0.05, max(0.0, deadline - time.monotonic())))
    finally:
        loop.stop()
        loop.close_observers()
        stats = loop.stats()
        print(f"twin-node: stopped; {json.dumps(stats)}", flush=True)
        if args.stats_json is not None:
            args.stats_json.write_text(json.dumps(stats, indent=2) + "\n")
        if recording is not None:
            rs = recording.close()  # the trial under way ends after the last tick's report
            print(
                f"twin-node: recording closed: {rs.records} records in {recording.path}"
                + (f"; {rs.lost} LOST" if rs.lost else "")
                + (f"; {rs.error}" if rs.error else ""),
                flush=True,
            )
        if viewer is not None:
            viewer.close()
        bus.close()
        world.close()
    return 0
