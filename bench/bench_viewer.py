"""Viewer benchmark: what serving the browser viewer costs the loops, with the viewer and without, in one run.

1. The live loop: one :class:`twin.live.TwinLoop` on a LocalBus with synthetic Falcon and robot
   records (a perfect arm that follows the approvals; the grip goes down to the port, engages and
   pushes into the kidney, as in ``bench_recording``), haptics on, paced at 500 Hz like the node.
   Blocks of ticks alternate between the viewer on (its tick observer registered, its render
   thread sending to a connected client) and off (the observer switched off: the render thread
   idles), so that both see the same machine load. The whole ``tick()`` is timed, observers included.
2. The rehearsal, unpaced (as fast as it runs): one trial toward ``stone_lower`` without haptics,
   alternately with and without the viewer's observer; the wall time per tick.

The client is a separate process that connects to the viewer's websocket as a browser does and
reads everything it is sent (a headless Chromium rendering with software WebGL would load the two
cores far more than the viewer itself and measure the browser, not the viewer). Goal: the median
tick at most 5 % slower with the viewer.

Writes ``bench/results/viewer.json``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from bench.common import gc_paused, print_table, stats_us, write_result

BLOCK = 250
BLOCKS = 24  # per side (on, off)
PERIOD_NS = 2_000_000
REHEARSAL_PAIRS = 4


def _client(url: str, deadline_s: float = 600.0) -> int:
    """Read everything the viewer sends, like a browser that draws nothing; print the byte count."""
    import msgspec
    import viser
    from viser._messages import ViewerCameraMessage
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    received = 0
    end = time.monotonic() + deadline_s
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=30) as ws:  # type: ignore[list-item]
        # a browser reports its camera first; the viewer counts it as a client from then on
        camera = ViewerCameraMessage(
            (1.0, 0.0, 0.0, 0.0), (0.5, -0.5, 0.5), 1.0, 0.01, 100.0, 800, 1280, (0.2, 0.0, 0.1), (0.0, 0.0, 1.0)
        )
        ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        print("connected", flush=True)
        try:
            while time.monotonic() < end and not stop.is_set():
                try:
                    received += len(ws.recv(timeout=1.0))
                except TimeoutError:
                    continue
        except ConnectionClosed:
            pass
    print(f"received {received}", flush=True)
    return 0


def _grip(scene, i: int):
    """The grip target and buttons of tick ``i``: down to the port, engage, push in (a 4 s cycle)."""
    home_tip = scene.robot().tip(scene.home_q)
    port = np.asarray(scene.port.center_m, float)
    a = np.asarray(scene.port.axis, float)
    u = np.cross(a, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    tilt, az = np.radians(16.0), np.radians(285.0)
    d = np.cos(tilt) * a + np.sin(tilt) * (np.cos(az) * u + np.sin(az) * v)
    t = (i % 2000) * PERIOD_NS * 1e-9
    if t < 1.0:
        p = home_tip + (port - home_tip) * min(1.0, t / 0.5)
    elif t < 1.8:
        p = port + d * 0.035 * (t - 1.0) / 0.8
    else:
        p = port + d * min(0.060, 0.035 + 0.025 * (t - 1.8) / 0.8)
    return p, (4 if 0.85 <= t < 0.88 else 0)


class _Live:
    """A twin loop with its own perfect arm and synthetic drivers on a LocalBus."""

    def __init__(self, scene, gate, field, key):
        from drivers.bus import LocalBus
        from drivers.wire import Encoder, Keys
        from twin.live import LiveConfig, TwinLoop
        from twin.world import TwinWorld

        self.bus = LocalBus()
        self.keys = Keys("benchviewer")
        self.world = TwinWorld(scene)
        self.now_ns = 10_000_000_000
        self.loop = TwinLoop(
            self.bus,
            scene,
            LiveConfig(go_home=False),
            key=key,
            keys=self.keys,
            gate=gate,
            world=self.world,
            field=field,
            clock_ns=lambda: self.now_ns,
        )
        self.falcon_enc, self.robot_enc = Encoder("falcon-driver", key), Encoder("meca500-driver", key)
        self.q = tuple(float(x) for x in scene.home_q)
        self.scene = scene
        self.i = 0

    def tick(self) -> float:
        from drivers.falcon.mapping import DEFAULT_MAPPING
        from drivers.wire import FalconState, RobotFlags, RobotState

        target, buttons = _grip(self.scene, self.i)
        self.i += 1
        ready = int(RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED | RobotFlags.ARMED)
        for k in range(2):  # the Falcon at 1 kHz: two records per tick
            msg = FalconState(
                tuple(DEFAULT_MAPPING.to_device(target)),
                tuple(float(x) for x in target),
                (0.0,) * 3,
                buttons,
                buttons,
                0,
                7,
            )
            self.bus.publish(self.keys.falcon_state, self.falcon_enc.encode(msg, self.now_ns - (1 - k) * 1_000_000))
        robot = RobotState(0.0, self.q, (0.0,) * 6, ready)
        self.bus.publish(self.keys.robot_state, self.robot_enc.encode(robot, self.now_ns - 500_000))
        self.now_ns += PERIOD_NS
        t0 = time.perf_counter()
        r = self.loop.tick()
        dt = time.perf_counter() - t0
        if r.approved is not None:
            self.q = r.approved
        return dt

    def close(self) -> None:
        self.bus.close()
        self.world.close()


class _Switch:
    """A tick observer that forwards to the viewer only while ``on`` (the same call in both arms)."""

    def __init__(self, observe):
        self.observe = observe
        self.on = False

    def __call__(self, report) -> None:
        if self.on:
            self.observe(report)


def bench_live(scene, gate, field, key, viewer) -> dict:
    live = _Live(scene, gate, field, key)
    switch = _Switch(viewer.observe)
    live.loop.add_tick_observer(switch)
    times: dict[bool, list[float]] = {False: [], True: []}
    wall_on_s = 0.0
    frames_on = 0
    try:
        next_ns = time.monotonic_ns()
        for block in range(2 * BLOCKS):
            switch.on = block % 2 == 1
            t_block, frames_block = time.monotonic(), viewer.stats().frames_sent
            with gc_paused():
                for _ in range(BLOCK):
                    next_ns += PERIOD_NS
                    delay = next_ns - time.monotonic_ns()
                    if delay > 0:
                        time.sleep(delay * 1e-9)
                    else:
                        next_ns = time.monotonic_ns()
                    times[switch.on].append(live.tick())
            if switch.on:
                wall_on_s += time.monotonic() - t_block
                frames_on += viewer.stats().frames_sent - frames_block
    finally:
        live.close()
    on, off = stats_us(times[True]), stats_us(times[False])
    return {
        "tick_viewer_off": off,
        "tick_viewer_on": on,
        "median_ratio_on_off": on["median_us"] / off["median_us"],
        "p99_ratio_on_off": on["p99_us"] / off["p99_us"],
        "frames_per_s_sent_while_on": frames_on / wall_on_s,
        "wall_s_on": wall_on_s,
        "ticks_each": len(times[True]),
    }


def bench_rehearsal(scene, gate, viewer) -> dict:
    from twin.rehearsal import run_rehearsal
    from twin.world import TwinWorld

    wall: dict[bool, list[float]] = {False: [], True: []}
    cpu: dict[bool, list[float]] = {False: [], True: []}
    with TwinWorld(scene) as world:
        for i in range(2 * REHEARSAL_PAIRS):
            on = i % 2 == 1
            stamps: list[tuple[float, float]] = []

            def stamp(_report, stamps=stamps) -> None:
                stamps.append((time.perf_counter(), time.thread_time()))

            observers = [stamp, viewer.observe] if on else [stamp]
            viewer.start_trial("bench", "stone_lower")
            run_rehearsal(scene, gate, world, None, "stone_lower", haptics=False, observers=observers)
            a = np.asarray(stamps)
            wall[on].extend(np.diff(a[:, 0]).tolist())
            cpu[on].extend(np.diff(a[:, 1]).tolist())
    on, off = stats_us(wall[True]), stats_us(wall[False])
    cpu_on, cpu_off = stats_us(cpu[True]), stats_us(cpu[False])
    return {
        "tick_viewer_off": off,
        "tick_viewer_on": on,
        "median_ratio_on_off": on["median_us"] / off["median_us"],
        "tick_cpu_viewer_off": cpu_off,
        "tick_cpu_viewer_on": cpu_on,
        "cpu_median_ratio_on_off": cpu_on["median_us"] / cpu_off["median_us"],
        "trials_each": REHEARSAL_PAIRS,
    }


def run_bench() -> dict:
    from drivers.auth import AuthKey
    from haptics.defaults import default_field
    from twin.gate import SafetyGate
    from twin.rig import wait_until
    from twin.scene import load_scene
    from twin.viewer import TwinViewer

    scene = load_scene()
    gate = SafetyGate(scene)
    field = default_field(scene)
    with TwinViewer(scene, title="bench") as viewer:
        client = subprocess.Popen(
            [sys.executable, "-m", "bench.bench_viewer", "--client", f"ws://127.0.0.1:{viewer.port}"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert client.stdout is not None
            if client.stdout.readline().strip() != "connected":
                raise RuntimeError("the benchmark's viewer client did not connect")
            wait_until(lambda: viewer.stats().clients == 1, 30.0, "the client on the viewer")
            live = bench_live(scene, gate, field, AuthKey.generate(), viewer)
            rehearsal = bench_rehearsal(scene, gate, viewer)
        finally:
            client.terminate()
            out, _ = client.communicate(timeout=30)
    received = [int(line.split()[1]) for line in out.splitlines() if line.startswith("received ")]
    return {
        "live_loop": live,
        "rehearsal": rehearsal,
        "client_bytes_received": received[0] if received else None,
        "render_errors": viewer.stats().render_errors,
    }


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--client":
        return _client(argv[1])
    load = os.getloadavg()
    r = run_bench()
    r = {"load_average": list(load), "after_load_average": list(os.getloadavg()), **r}
    live, reh = r["live_loop"], r["rehearsal"]
    print_table(
        "twin loop tick (us), haptics on, paced at 500 Hz, same run",
        ["viewer", "median", "p90", "p99", "n"],
        [
            [name, s["median_us"], s["p90_us"], s["p99_us"], s["n"]]
            for name, s in (("off", live["tick_viewer_off"]), ("on", live["tick_viewer_on"]))
        ],
    )
    print(
        f"  median on/off {live['median_ratio_on_off']:.3f} (goal <= 1.05), p99 on/off {live['p99_ratio_on_off']:.3f}; "
        f"{live['frames_per_s_sent_while_on']:.1f} frames/s sent while on"
    )
    print_table(
        "rehearsal tick (us), unpaced, same run",
        ["viewer", "median", "p90", "p99", "n"],
        [
            [name, s["median_us"], s["p90_us"], s["p99_us"], s["n"]]
            for name, s in (("off", reh["tick_viewer_off"]), ("on", reh["tick_viewer_on"]))
        ],
    )
    print(
        f"  median on/off {reh['median_ratio_on_off']:.3f} (CPU time of the loop's thread per tick: "
        f"{reh['cpu_median_ratio_on_off']:.3f}); load average {load[0]:.2f} before, "
        f"{r['after_load_average'][0]:.2f} after; the client received {r['client_bytes_received']} bytes"
    )
    path = write_result("viewer", r)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
