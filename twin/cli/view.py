"""``pcnl-twin view``: watch a running system live in a browser (read-only).

    pcnl-twin view --connect tcp/127.0.0.1:7447 --connect tcp/127.0.0.1:7448 --key-file lab.key \\
        [--prefix pcnl] [--stone stone_lower] [--port 0] [--duration-s T]

Subscribes to what the nodes publish (the measured arm from the Meca500 driver, the twin's
status, verdicts, requests and forces, the Falcon's grip) and serves the viewer
(:mod:`twin.viewer`) on ``http://127.0.0.1:PORT``; it never publishes. Zenoh peers do not
forward for each other: connect to the twin's endpoint and to the robot driver's. The
deployment key (``--key-file`` or ``$PCNL_KEY_FILE``) is needed to verify what is read.

This module also gives ``--view``/``--view-port`` (and ``--gui``) to ``twin-node`` and
``rehearse``: :func:`add_view_arguments`, :func:`open_viewer`, :func:`gui_problem`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bus_config import add_bus_arguments, bus_from_args
from drivers.stop_signal import StopRequest
from drivers.wire import DEFAULT_PREFIX

if TYPE_CHECKING:
    from twin.observe import TickReport
    from twin.scene import Scene
    from twin.viewer.server import TwinViewer


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a port must be an integer, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port must be in [0, 65535] (0: a free one), got {value}")
    return value


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    """``--view``, ``--view-port`` and ``--gui`` for a command that runs a loop."""
    p.add_argument(
        "--view",
        action="store_true",
        help="serve the live viewer from this process on http://127.0.0.1:PORT (open it in a browser)",
    )
    p.add_argument(
        "--view-port",
        type=_port,
        default=0,
        metavar="PORT",
        help="the viewer's port (default 0: a free one, printed at start)",
    )
    p.add_argument("--gui", action="store_true", help="also open pybullet's own GUI window (needs a display)")


def gui_problem(args: argparse.Namespace) -> str | None:
    """Why ``--gui`` cannot be used here (pybullet ends the process without a display), or None."""
    if getattr(args, "gui", False) and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "--gui needs a display ($DISPLAY is not set); use --view to watch the twin in a browser instead"
    return None


def open_viewer(args: argparse.Namespace, scene: Scene, title: str, stone: str | None = None) -> TwinViewer | None:
    """The viewer asked for by ``--view`` (None without it); prints its URL. Raises
    :class:`twin.viewer.ViewerError` when it cannot be served."""
    if not getattr(args, "view", False):
        return None
    from twin.viewer import TwinViewer

    viewer = TwinViewer(scene, port=args.view_port, title=title, stone=stone)
    print(f"viewer: open {viewer.url} in a browser", flush=True)
    return viewer


def hold_viewer(viewer: TwinViewer | None, what: str) -> None:
    """After a run with ``--view``: keep serving until SIGINT/SIGTERM, then close the viewer."""
    if viewer is None:
        return
    stop = StopRequest().install()
    try:
        print(f"viewer: {what} done; still serving {viewer.url} (Ctrl-C to stop)", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        stop.restore()
        viewer.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key-expression prefix (default %(default)s)")
    p.add_argument(
        "--key-file", default=None, help="the deployment key (default $PCNL_KEY_FILE), to verify what is read"
    )
    p.add_argument("--scene", type=Path, default=None, help="scene file (default assets/scene.toml)")
    p.add_argument("--stone", default=None, help="the trial's stone: draw its expert demonstrations (default: all)")
    p.add_argument("--port", type=_port, default=0, help="the viewer's port (default 0: a free one)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="how often the bus is read and the browser updated")
    p.add_argument(
        "--duration-s", type=float, default=0.0, help="stop after this many seconds (0: until SIGTERM/SIGINT)"
    )


def run(args: argparse.Namespace) -> int:
    from drivers.auth import KeyFileError, resolve_key_file
    from drivers.wire import Keys
    from twin.scene import SceneError, load_scene
    from twin.viewer import TwinViewer, ViewerError
    from twin.viewer.bus_source import BusSource

    try:
        if not (args.connect or args.listen or args.zenoh_config):
            raise ValueError("give at least one --connect ENDPOINT (the twin node's, and the robot driver's)")
        if not (math.isfinite(args.duration_s) and args.duration_s >= 0):
            raise ValueError(f"--duration-s must be >= 0, got {args.duration_s}")
        if not (math.isfinite(args.rate_hz) and 0.5 <= args.rate_hz <= 120):
            raise ValueError(f"--rate-hz must be in [0.5, 120], got {args.rate_hz}")
        key = resolve_key_file(args.key_file)
        keys = Keys(args.prefix)
        scene = load_scene(args.scene)
        if args.stone is not None and args.stone not in scene.stone_centers:
            raise ValueError(
                f"--stone {args.stone!r} is not a stone of the scene; it has {sorted(scene.stone_centers)}"
            )
        bus = bus_from_args(args, "viewer")
    except (ValueError, SceneError, KeyFileError) as exc:
        print(f"pcnl-twin view: {exc}", file=sys.stderr)
        return 2
    stop = StopRequest().install()  # SIGTERM/SIGINT
    try:
        viewer = TwinViewer(
            scene, port=args.port, title="shadow mode (read-only)", stone=args.stone, rate_hz=args.rate_hz
        )
    except ViewerError as exc:
        print(f"pcnl-twin view: {exc}", file=sys.stderr)
        bus.close()
        return 2
    in_sight = threading.Event()

    def observe(report: TickReport) -> None:
        viewer.observe(report)
        if not in_sight.is_set() and report.blocked_code != "NO_TWIN_STATUS":
            in_sight.set()
            print(f"pcnl-twin view: the twin is in sight (stage {report.stage.lower()})", flush=True)

    source = BusSource(bus, scene, key, observe, keys=keys, rate_hz=args.rate_hz).start()
    print(
        f"pcnl-twin view: open {viewer.url} in a browser (prefix {args.prefix!r}, key {key.key_id}; read-only)",
        flush=True,
    )
    deadline = time.monotonic() + args.duration_s if args.duration_s > 0 else math.inf
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(min(0.2, max(0.0, deadline - time.monotonic())))
    finally:
        stuck = _close_within(
            CLOSE_TIMEOUT_S, [("the bus reader", source.stop), ("the viewer", viewer.close), ("the bus", bus.close)]
        )
        print(
            f"pcnl-twin view: stopped; {source.reports} states shown, {source.rejected_records} records refused",
            flush=True,
        )
        if stuck is not None:
            # read-only: nothing is lost by leaving now; waiting could hang the exit for good
            print(f"pcnl-twin view: {stuck} did not close within {CLOSE_TIMEOUT_S:g} s; exiting without it", flush=True)
            sys.stderr.flush()
            os._exit(0)
    return 0


#: how long the viewer waits for its parts to close after SIGTERM/SIGINT before it exits anyway
CLOSE_TIMEOUT_S = 10.0


def _close_within(timeout_s: float, closers: list[tuple[str, Callable[[], None]]]) -> str | None:
    """Run ``closers`` in order on a helper thread; the name of the one still running after
    ``timeout_s`` (None when all finished). A closer that raises is reported and the rest still run."""
    current = [""]
    done = threading.Event()

    def work() -> None:
        for name, close in closers:
            current[0] = name
            try:
                close()
            except Exception as exc:  # broad on purpose: report it and close the rest
                print(f"pcnl-twin view: closing {name} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        done.set()

    threading.Thread(target=work, name="view-close", daemon=True).start()
    return None if done.wait(timeout_s) else current[0]
