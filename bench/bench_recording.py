"""Recording benchmark: what the session recording costs the caller and the twin loop, beside its peers.

1. Per record, on the caller's thread: ``RecordingBus.publish`` of a FalconState record minus the
   plain ``LocalBus.publish`` (the recording's share: header peek, tuple, queue append), and
   ``SessionRecorder.record_bus`` alone, beside the peer: the raw cost of making the same record
   (``Encoder.encode``: pack + HMAC-SHA256). Also the writer thread's cost per record (wall time to
   write and close N queued records, / N), which is spent off the loop's thread.
2. The twin loop's tick with recording on and off, in one run: two :class:`twin.live.TwinLoop` on
   LocalBuses with the same synthetic Falcon and robot records (a perfect arm following the
   approvals; the grip goes to the port, engages, and pushes into the kidney), haptics on, paced
   at 500 Hz like the node (the writer works in the gaps, as live), alternating blocks of ticks so
   that both see the same machine load. Recording on = the node's set-up: RecordingBus, the tick
   report observer and the trial tracker. Goal: the median tick at most 5 % slower.

Writes ``bench/results/recording.json``.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import gc_paused, print_table, stats_us, write_result

N_RECORDS = 20_000
BLOCK = 25
BLOCKS = 240  # per loop (short blocks: both loops see the same load)
PERIOD_NS = 2_000_000


def _grip(scene, i: int):
    """The grip target and buttons of tick ``i`` (the same path as unit_tests/test_recording_replay.py)."""
    home_tip = scene.robot().tip(scene.home_q)
    port = np.asarray(scene.port.center_m, float)
    a = np.asarray(scene.port.axis, float)
    u = np.cross(a, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    t_, z = np.radians(16.0), np.radians(285.0)
    d = np.cos(t_) * a + np.sin(t_) * (np.cos(z) * u + np.sin(z) * v)
    t = (i % 2000) * PERIOD_NS * 1e-9  # a 4 s cycle: down, engage, in, (blocked pull-back on the next cycle)
    if t < 1.0:
        p = home_tip + (port - home_tip) * min(1.0, t / 0.5)
    elif t < 1.8:
        p = port + d * 0.035 * (t - 1.0) / 0.8
    else:
        p = port + d * min(0.060, 0.035 + 0.025 * (t - 1.8) / 0.8)
    return p, (4 if 0.85 <= t < 0.88 else 0)


class _Side:
    """One twin loop with its own perfect arm and its own synthetic drivers."""

    def __init__(self, scene, gate, field, key, record_dir: Path | None):
        from drivers.bus import LocalBus
        from drivers.wire import Encoder, Keys
        from twin.live import LiveConfig, TwinLoop
        from twin.world import TwinWorld

        self.inner = LocalBus()
        self.keys = Keys("benchrec")
        self.world = TwinWorld(scene)
        self.now_ns = 10_000_000_000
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
                clock_ns=self.clock,
            )
            bus, self.recorder = self.recording.bus, self.recording.recorder
        self.loop = TwinLoop(
            bus, scene, config, key=key, keys=self.keys, gate=gate, world=self.world, field=field, clock_ns=self.clock
        )
        if self.recording is not None:
            self.recording.attach(self.loop)
        self.falcon_enc, self.robot_enc = Encoder("falcon-driver", key), Encoder("meca500-driver", key)
        self.q = tuple(float(x) for x in scene.home_q)
        self.scene = scene
        self.times: list[float] = []

    def clock(self) -> int:
        return self.now_ns

    def tick(self, i: int) -> None:
        from drivers.falcon.mapping import DEFAULT_MAPPING
        from drivers.wire import FalconState, RobotFlags, RobotState

        target, buttons = _grip(self.scene, i)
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
            self.inner.publish(self.keys.falcon_state, self.falcon_enc.encode(msg, self.now_ns - (1 - k) * 1_000_000))
        robot = RobotState(0.0, self.q, (0.0,) * 6, ready)
        self.inner.publish(self.keys.robot_state, self.robot_enc.encode(robot, self.now_ns - 500_000))
        self.now_ns += PERIOD_NS
        t0 = time.perf_counter()
        r = self.loop.tick()
        self.times.append(time.perf_counter() - t0)
        if r.approved is not None:
            self.q = r.approved

    def idle(self, timeout_s: float = 10.0) -> None:
        """Wait until the recorder's writer has emptied its queue."""
        deadline = time.monotonic() + timeout_s
        while self.recorder is not None and self.recorder._queue and time.monotonic() < deadline:
            time.sleep(0.002)

    def close(self):
        stats = None
        if self.recording is not None:
            stats = self.recording.close()
        self.inner.close()
        self.world.close()
        return stats


def _per_call(fn, n: int) -> list[float]:
    pc = time.perf_counter
    out = []
    with gc_paused():
        for i in range(n):
            t0 = pc()
            fn(i)
            out.append(pc() - t0)
    return out


def bench_records(tmp: Path) -> dict:
    from drivers.auth import AuthKey
    from drivers.bus import LocalBus
    from drivers.wire import Encoder, FalconState
    from twin.recording.bus import RecordingBus
    from twin.recording.writer import SessionRecorder

    key = AuthKey.generate()
    enc = Encoder("falcon-driver", key)
    msg = FalconState((0.0, 0.0, 0.1), (0.18, 0.0, 0.16), (0.0, 0.0, 0.0), 0, 0, 0, 7)
    payload = enc.encode(msg)
    encode = stats_us(_per_call(lambda i: enc.encode(msg), N_RECORDS))
    plain_bus = LocalBus()
    plain = stats_us(_per_call(lambda i: plain_bus.publish("bench/x", payload), N_RECORDS))
    plain_bus.close()
    rec = SessionRecorder(tmp / "records.mcap", "bench", queue_capacity=10 * N_RECORDS)
    rbus = RecordingBus(LocalBus(), rec)
    recorded = stats_us(_per_call(lambda i: rbus.publish("bench/x", payload), N_RECORDS))
    rbus.close()
    rec.close()
    rec2 = SessionRecorder(tmp / "records2.mcap", "bench", queue_capacity=10 * N_RECORDS)
    t = time.monotonic_ns()
    record_bus = stats_us(_per_call(lambda i: rec2.record_bus("bench/x", payload, t + i, t + i), N_RECORDS))
    rec2.close()
    # the writer thread's cost per record: fill the queue while it is held up, then time the drain + close
    import threading

    rec3 = SessionRecorder(tmp / "records3.mcap", "bench", queue_capacity=10 * N_RECORDS)
    gate = threading.Event()
    rec3.record_computed("hold", lambda: (gate.wait(30.0), {})[1], t)
    time.sleep(0.1)
    for i in range(N_RECORDS):
        rec3.record_bus("bench/x", payload, t + i, t + i)
    t0 = time.perf_counter()
    gate.set()
    rec3.close()
    writer_us = (time.perf_counter() - t0) / N_RECORDS * 1e6
    return {
        "encode_hmac": encode,
        "localbus_publish": plain,
        "recordingbus_publish": recorded,
        "record_bus_call": record_bus,
        "recording_share_median_us": recorded["median_us"] - plain["median_us"],
        "writer_thread_us_per_record": writer_us,
        "file_bytes_per_record": (tmp / "records3.mcap").stat().st_size / N_RECORDS,
    }


def bench_ticks(tmp: Path) -> dict:
    from drivers.auth import AuthKey
    from haptics.defaults import default_field
    from twin.gate import SafetyGate
    from twin.scene import load_scene

    scene = load_scene()
    key = AuthKey.generate()
    field = default_field(scene)
    off = _Side(scene, SafetyGate(scene), field, key, None)
    on = _Side(scene, SafetyGate(scene), field, key, tmp / "sessions")
    try:
        i_off = i_on = 0
        next_ns = time.monotonic_ns()
        for block in range(2 * BLOCKS):
            side = off if block % 2 == 0 else on
            if side is off:
                on.idle()  # the recorder's backlog is not charged to the loop without it
            with gc_paused():
                for _ in range(BLOCK):
                    next_ns += PERIOD_NS
                    delay = next_ns - time.monotonic_ns()
                    if delay > 0:
                        time.sleep(delay * 1e-9)
                    else:
                        next_ns = time.monotonic_ns()
                    if side is off:
                        side.tick(i_off)
                        i_off += 1
                    else:
                        side.tick(i_on)
                        i_on += 1
        off_stats, on_stats = stats_us(off.times), stats_us(on.times)
        rec_stats = on.close()
        size = Path(rec_stats.path).stat().st_size
    finally:
        off.close()
        if on.recorder is not None and not on.recorder._closed:
            on.close()
    ticks = len(on.times)
    return {
        "tick_recording_off": off_stats,
        "tick_recording_on": on_stats,
        "median_ratio_on_off": on_stats["median_us"] / off_stats["median_us"],
        "p99_ratio_on_off": on_stats["p99_us"] / off_stats["p99_us"],
        "records_per_tick": rec_stats.records / ticks,
        "lost": rec_stats.lost,
        "file_bytes_per_s_of_session": size / (ticks * PERIOD_NS * 1e-9),
        "ticks_each": ticks,
    }


def main(argv: list[str]) -> int:
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-recording-") as d:
        tmp = Path(d)
        records = bench_records(tmp)
        ticks = bench_ticks(tmp)
    result = {
        "load_average": list(load),
        "after_load_average": list(os.getloadavg()),
        "records": records,
        "ticks": ticks,
    }
    print_table(
        "per record (us, caller's thread)",
        ["what", "median", "p99"],
        [
            [
                "Encoder.encode (pack + HMAC), the peer",
                records["encode_hmac"]["median_us"],
                records["encode_hmac"]["p99_us"],
            ],
            ["LocalBus.publish", records["localbus_publish"]["median_us"], records["localbus_publish"]["p99_us"]],
            [
                "RecordingBus.publish",
                records["recordingbus_publish"]["median_us"],
                records["recordingbus_publish"]["p99_us"],
            ],
            [
                "SessionRecorder.record_bus",
                records["record_bus_call"]["median_us"],
                records["record_bus_call"]["p99_us"],
            ],
        ],
    )
    share, writer = records["recording_share_median_us"], records["writer_thread_us_per_record"]
    print(
        f"  recording's share of a publish: {share:.2f} us; writer thread {writer:.2f} us/record off the loop; "
        f"{records['file_bytes_per_record']:.0f} B/record"
    )
    print_table(
        "twin loop tick (us), haptics on, paced at 500 Hz, same run",
        ["recording", "median", "p90", "p99", "n"],
        [
            [
                "off",
                ticks["tick_recording_off"]["median_us"],
                ticks["tick_recording_off"]["p90_us"],
                ticks["tick_recording_off"]["p99_us"],
                ticks["tick_recording_off"]["n"],
            ],
            [
                "on",
                ticks["tick_recording_on"]["median_us"],
                ticks["tick_recording_on"]["p90_us"],
                ticks["tick_recording_on"]["p99_us"],
                ticks["tick_recording_on"]["n"],
            ],
        ],
    )
    print(
        f"  median on/off {ticks['median_ratio_on_off']:.3f} (goal <= 1.05), p99 on/off "
        f"{ticks['p99_ratio_on_off']:.3f}; {ticks['records_per_tick']:.1f} records/tick, "
        f"{ticks['file_bytes_per_s_of_session'] / 1e3:.0f} kB per s of session, lost {ticks['lost']}; "
        f"load average {load[0]:.2f}"
    )
    path = write_result("recording", result)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main([]))
