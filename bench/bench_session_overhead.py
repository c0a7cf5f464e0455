"""Session-features benchmark: what recording and the viewer cost the twin loop, alone and together, in one run.

Four twin loops (:class:`twin.live.TwinLoop` on LocalBuses, each with its own pybullet world and a
perfect arm that follows the approvals; the grip goes down to the port, engages and pushes into the
kidney, the path of ``bench_recording``), haptics on, paced at 500 Hz like the node, on the real
monotonic clock. One per configuration:

- ``off``: the bare loop;
- ``off2``: a second bare loop, the same as ``off``: the A/A control. Its ratio to ``off`` is the
  noise of this run (two identical loops differ by that much); an overhead smaller than it is not
  measured;
- ``recording``: the node's recording set-up (:class:`twin.recording.bus.RecordingBus` around the
  bus, :class:`~twin.recording.writer.SessionRecorder` into a temporary folder recording the loop
  with the :class:`~twin.recording.trials.LiveTrials` tracker following its ticks
  (``SessionRecorder.record_loop``), as ``twin/cli/twin_node.py`` wires them);
- ``viewer``: ``TwinViewer.observe`` as a tick observer of a :class:`twin.viewer.TwinViewer` whose
  render thread sends frames to a connected client (a separate process that reads the websocket as a
  browser does: ``bench_viewer``'s client);
- ``both``: the viewer's observer, then the recorder's, as the node registers them.

As in the node, the viewer's observer runs on the loop's observer thread (``add_tick_observer(...,
on_thread=True)``: the loop hands each tick over) and the recording is a deferred observer: the
loop's thread queues each tick in order with the tick's bus records (the replay relies on the
file's order) and the writer thread builds its report and runs the trials tracker on it.

Blocks of ticks run in a shuffled order in every round, so that machine noise and what one block
leaves behind hit every configuration alike (the paired ratio, the median over rounds of a block's
median over the median of the ``off`` block of the same round, follows a load that drifts during
the run better than the ratio of the whole medians; both are reported); before each block the
recorders' writers have emptied their queues and the viewer has sent its last frame (a backlog is
not charged to the next block).

Measured per configuration: the whole ``tick()`` (observers included), ``TickResult.compute_s``
(the loop's own timing, observers excluded; their difference, ``notify``, is the tick report and
the observers), how late each tick starts after its scheduled time (a loop thread waking from its
sleep waits there for the GIL if another thread of the process holds it: contention shows up here,
not in the tick), and the approval latency inside the loop: from the
stamp (``t_mono_ns``) of the newest Falcon record, made just before the tick as a driver makes it, to
the moment the approval is handed to the transport (the LocalBus under the RecordingBus: whatever the
recording does before the approval goes out is counted). Goal: recording and viewer together add at
most 5 % to the median tick and nothing to the approvals' latency beyond noise.

``--diagnose`` adds two configurations that tell where the cost is (not product set-ups):

- ``recording-nowrite``: the recording set-up whose writer thread takes the records off its queue
  and writes nothing (no JSON, no MCAP framing, no compression): against ``recording``, what the
  writer's work in the twin's process costs the loop (GIL contention), i.e. the most that moving
  the MCAP writer to a child process could gain;
- ``recording-child``: the recording set-up with the MCAP writer in a child process
  (``SessionRecorder(writer_process=True)``, :mod:`twin.recording.child`): the recorder's thread
  only encodes the JSON records and hands bytes over a pipe;
- ``viewer-norender``: a second viewer whose render thread sends nothing: against ``viewer``, what
  the rendering in the twin's process costs the loop.

Writes ``bench/results/session_overhead.json`` (``session_overhead_diagnose.json`` with ``--diagnose``).
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.bench_recording import PERIOD_NS, _grip
from bench.common import gc_paused, print_table, stats_us, write_result
from drivers.bus import LocalBus

BLOCK = 100  # ticks per block (0.2 s: several viewer frames per block)
ROUNDS = 60  # blocks per configuration: 6000 ticks each, three turns of the 4 s path
CONFIGS = ("off", "off2", "recording", "viewer", "both")
DIAGNOSE_CONFIGS = ("recording-nowrite", "recording-child", "viewer-norender")
RECORDING_CONFIGS = ("recording", "both", "recording-nowrite", "recording-child")
GOAL_RATIO = 1.05
SEED = 20240611


class _TimedBus(LocalBus):
    """A LocalBus that notes when an approval is handed to it (the moment it goes out)."""

    def __init__(self, approval_key: str):
        super().__init__()
        self.approval_key = approval_key
        self.approval_ns: int | None = None

    def publish(self, key: str, payload: bytes) -> None:
        if key == self.approval_key:
            self.approval_ns = time.monotonic_ns()
        super().publish(key, payload)


class _LastReport:
    """The viewer's tick observer, keeping the newest report (to wait until it is sent)."""

    def __init__(self, observe):
        self.observe = observe
        self.report = None

    def __call__(self, report) -> None:
        self.report = report
        self.observe(report)


class _Side:
    """One twin loop in one configuration, with its own perfect arm and synthetic drivers."""

    def __init__(self, name: str, scene, gate, field, key, record_dir: Path | None, shown: _LastReport | None):
        from drivers.wire import Encoder, Keys
        from twin.live import LiveConfig, TwinLoop
        from twin.world import TwinWorld

        self.name = name
        self.keys = Keys(f"benchsession{name}")
        self.inner = _TimedBus(self.keys.approved_command)
        self.world = TwinWorld(scene)
        config = LiveConfig(go_home=False)
        bus = self.inner
        self.recording = self.recorder = None
        if record_dir is not None:  # as the twin node records
            from twin.recording.live import LiveRecording

            self.recording = LiveRecording.open(
                record_dir,
                self.inner,
                scene=scene,
                urdf_path=self.world.urdf_path,
                gate_config=gate.config,
                config=config,
                keys=self.keys,
                field=field,
                writer_process=name == "recording-child",
            )
            bus, self.recorder = self.recording.bus, self.recording.recorder
        self.loop = TwinLoop(bus, scene, config, key=key, keys=self.keys, gate=gate, world=self.world, field=field)
        if shown is not None:  # as the node registers them: the viewer's observer first, on the observers' thread
            self.loop.add_tick_observer(shown, on_thread=True)
        if self.recording is not None:
            self.recording.attach(self.loop)
        self.falcon_enc, self.robot_enc = Encoder("falcon-driver", key), Encoder("meca500-driver", key)
        self.q = tuple(float(x) for x in scene.home_q)
        self.scene = scene
        self.i = 0
        self.tick_s: list[float] = []
        self.compute_s: list[float] = []
        self.latency_s: list[float] = []
        self.late_s: list[float] = []  # how late each tick started after its scheduled time

    def tick(self) -> None:
        from drivers.falcon.mapping import DEFAULT_MAPPING
        from drivers.wire import FalconState, RobotFlags, RobotState

        target, buttons = _grip(self.scene, self.i)
        self.i += 1
        ready = int(RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED | RobotFlags.ARMED)
        robot = RobotState(0.0, self.q, (0.0,) * 6, ready)
        self.inner.publish(self.keys.robot_state, self.robot_enc.encode(robot, time.monotonic_ns() - 500_000))
        msg = FalconState(
            tuple(DEFAULT_MAPPING.to_device(target)),
            tuple(float(x) for x in target),
            (0.0,) * 3,
            buttons,
            buttons,
            0,
            7,
        )
        # the Falcon at 1 kHz: two records per tick, the newest stamped now (when the driver makes it)
        self.inner.publish(self.keys.falcon_state, self.falcon_enc.encode(msg, time.monotonic_ns() - 1_000_000))
        falcon_ns = time.monotonic_ns()
        self.inner.publish(self.keys.falcon_state, self.falcon_enc.encode(msg, falcon_ns))
        self.inner.approval_ns = None
        t0 = time.perf_counter()
        r = self.loop.tick()
        self.tick_s.append(time.perf_counter() - t0)
        self.compute_s.append(r.compute_s)
        if r.approved is not None:
            self.q = r.approved
            if self.inner.approval_ns is not None:
                self.latency_s.append((self.inner.approval_ns - falcon_ns) * 1e-9)

    def settle(self, timeout_s: float = 10.0) -> None:
        """Wait until this side's observers have seen every tick and its recorder has emptied its queue."""
        self.loop.drain_observers(timeout_s)
        deadline = time.monotonic() + timeout_s
        while self.recorder is not None and self.recorder._queue and time.monotonic() < deadline:
            time.sleep(0.002)

    def close(self):
        stats = None
        self.loop.close_observers()
        if self.recording is not None:
            stats = self.recording.close()
        self.inner.close()
        self.world.close()
        return stats


def _run_blocks(sides: dict[str, _Side], viewer, shown: _LastReport) -> None:
    rng = random.Random(SEED)
    order = list(sides)
    for _ in range(ROUNDS):
        rng.shuffle(order)
        for name in order:
            for other in sides.values():
                other.settle()
            if shown.report is not None:  # the viewer's newest report sent (None: only after a timeout)
                viewer.wait_rendered(shown.report, 5.0)
            side = sides[name]
            next_ns = time.monotonic_ns()
            with gc_paused():
                for _ in range(BLOCK):
                    next_ns += PERIOD_NS
                    delay = next_ns - time.monotonic_ns()
                    if delay > 0:
                        time.sleep(delay * 1e-9)
                    else:
                        next_ns = time.monotonic_ns()
                    side.late_s.append((time.monotonic_ns() - next_ns) * 1e-9)
                    side.tick()


def _paired_ratio(ticks_s: list[float], off_s: list[float]) -> float:
    """The median over rounds of (this block's median tick / the off block's median tick, same round)."""
    import numpy as np

    a = np.asarray(ticks_s, dtype=float).reshape(-1, BLOCK)
    b = np.asarray(off_s, dtype=float).reshape(-1, BLOCK)
    return float(np.median(np.median(a, axis=1) / np.median(b, axis=1)))


def run_bench(tmp: Path, diagnose: bool = False) -> dict:
    from drivers.auth import AuthKey
    from haptics.defaults import default_field
    from twin.gate import SafetyGate
    from twin.rig import wait_until
    from twin.scene import load_scene
    from twin.viewer import TwinViewer

    scene = load_scene()
    key = AuthKey.generate()
    field = default_field(scene)
    sides: dict[str, _Side] = {}
    recorder_stats = {}
    configs = CONFIGS + (DIAGNOSE_CONFIGS if diagnose else ())
    quiet = None
    if diagnose:  # a viewer whose frames are never made nor sent
        quiet = TwinViewer(scene, port=0, title="bench-norender")
        quiet._render = lambda report: None  # type: ignore[method-assign]
    with TwinViewer(scene, port=0, title="bench") as viewer:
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
            shown = _LastReport(viewer.observe)
            for name in configs:
                record_dir = tmp / name if name in RECORDING_CONFIGS else None
                observer = shown if name in ("viewer", "both") else None
                if name == "viewer-norender":
                    assert quiet is not None
                    observer = _LastReport(quiet.observe)
                sides[name] = _Side(name, scene, SafetyGate(scene), field, key, record_dir, observer)
            if diagnose:  # a diagnosis only: the writer takes the records off its queue and writes nothing
                sides["recording-nowrite"].recorder._write = lambda item: None  # type: ignore[method-assign]
            frames0 = viewer.stats().frames_sent
            t0 = time.monotonic()
            _run_blocks(sides, viewer, shown)
            wall_s = time.monotonic() - t0
            frames = viewer.stats().frames_sent - frames0
        finally:
            for name, side in sides.items():
                stats = side.close()
                if stats is not None:
                    recorder_stats[name] = {
                        "records": stats.records,
                        "lost": stats.lost,
                        "error": stats.error,
                        "bytes": Path(stats.path).stat().st_size,
                    }
            client.terminate()
            out, _ = client.communicate(timeout=30)
            if quiet is not None:
                quiet.close()
        render_errors = viewer.stats().render_errors
    received = [int(line.split()[1]) for line in out.splitlines() if line.startswith("received ")]
    per: dict[str, dict] = {}
    for name, side in sides.items():
        per[name] = {
            "tick": stats_us(side.tick_s),
            "compute": stats_us(side.compute_s),
            "notify": stats_us([t - c for t, c in zip(side.tick_s, side.compute_s, strict=True)]),
            "start_late": stats_us(side.late_s),
            "approval_latency": stats_us(side.latency_s),
            "approvals": len(side.latency_s),
        }
    off = per["off"]
    for name in configs:
        p = per[name]
        p["tick_median_ratio"] = p["tick"]["median_us"] / off["tick"]["median_us"]
        p["tick_paired_ratio"] = _paired_ratio(sides[name].tick_s, sides["off"].tick_s)
        p["tick_p99_ratio"] = p["tick"]["p99_us"] / off["tick"]["p99_us"]
        p["latency_median_ratio"] = p["approval_latency"]["median_us"] / off["approval_latency"]["median_us"]
        p["latency_p99_ratio"] = p["approval_latency"]["p99_us"] / off["approval_latency"]["p99_us"]
    return {
        "configs": per,
        "recorders": recorder_stats,
        # the viewer is fed in two of the configurations
        "viewer_frames_per_s": frames / (wall_s * sum(c in ("viewer", "both") for c in configs) / len(configs)),
        "viewer_render_errors": render_errors,
        "client_bytes_received": received[0] if received else None,
        "ticks_each": BLOCK * ROUNDS,
        "wall_s": wall_s,
    }


def goal_line(r: dict) -> str:
    both = r["configs"]["both"]
    pct = (both["tick_median_ratio"] - 1.0) * 100.0
    noise = (r["configs"]["off2"]["tick_median_ratio"] - 1.0) * 100.0
    paired = (both["tick_paired_ratio"] - 1.0) * 100.0
    paired_noise = (r["configs"]["off2"]["tick_paired_ratio"] - 1.0) * 100.0
    met = "met" if both["tick_median_ratio"] <= GOAL_RATIO else "not met"
    return (
        f"recording and viewer together: median tick {pct:+.1f} % (goal <= {(GOAL_RATIO - 1) * 100:.0f} %): {met}; "
        f"approval latency median ratio {both['latency_median_ratio']:.3f}; "
        f"A/A control (off2 vs off) {noise:+.1f} %; paired by round: both {paired:+.1f} %, A/A {paired_noise:+.1f} %"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_session_overhead", description=(__doc__ or "").split("\n")[0]
    )
    parser.add_argument(
        "--diagnose",
        action="store_true",
        help="also run recording-nowrite and viewer-norender: where the cost is (see the module docstring)",
    )
    args = parser.parse_args(argv)
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-session-") as d:
        r = run_bench(Path(d), diagnose=args.diagnose)
    after = os.getloadavg()
    r = {"load_average": list(load), "after_load_average": list(after), **r}
    per = r["configs"]
    print_table(
        "twin loop, haptics on, paced at 500 Hz, same run (us; ratio = median / median of off)",
        [
            "config",
            "tick med",
            "tick p99",
            "ratio",
            "paired",
            "compute med",
            "notify med",
            "late med",
            "late p99",
            "latency med",
            "latency p99",
            "ratio",
            "n",
        ],
        [
            [
                name,
                p["tick"]["median_us"],
                p["tick"]["p99_us"],
                p["tick_median_ratio"],
                p["tick_paired_ratio"],
                p["compute"]["median_us"],
                p["notify"]["median_us"],
                p["start_late"]["median_us"],
                p["start_late"]["p99_us"],
                p["approval_latency"]["median_us"],
                p["approval_latency"]["p99_us"],
                p["latency_median_ratio"],
                p["tick"]["n"],
            ]
            for name, p in per.items()
        ],
    )
    recs = ", ".join(
        f"{name} {s['records'] / r['ticks_each']:.1f} records/tick, lost {s['lost']}"
        for name, s in r["recorders"].items()
    )
    print(
        f"  recorders: {recs}; viewer {r['viewer_frames_per_s']:.1f} frames/s while fed, "
        f"{r['viewer_render_errors']} render errors, client received {r['client_bytes_received']} bytes"
    )
    print(f"  load average {load[0]:.2f} before, {after[0]:.2f} after; {r['wall_s']:.0f} s of blocks")
    print(f"  {goal_line(r)}")
    path = write_result(
        "session_overhead_diagnose" if args.diagnose else "session_overhead", {**r, "goal": goal_line(r)}
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
