"""Record a running system from outside, like ``ros2 bag record``: every record on the bus keys
matching the key expressions, byte for byte, read-only (it declares no publisher, it never sends).

Each record goes on the channel of its key (direction ``received``), log time = when this process
received it (CLOCK_MONOTONIC), publish time = the record's own stamp. Zenoh's peers do not forward
for each other here (gossip is off): connect to every node whose output you want.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from drivers import clock as _clock
from drivers.bus import ZenohBus
from drivers.stop_signal import StopRequest
from twin.recording.bus import stamp_ns
from twin.recording.writer import RecorderStats, RecordingError, SessionRecorder


@dataclass(frozen=True)
class ExternalRecording:
    stats: RecorderStats
    keys_seen: tuple[str, ...]
    duration_s: float


def record_system(
    connect: Sequence[str],
    key_exprs: Sequence[str],
    out: Path,
    *,
    stop: threading.Event | StopRequest,
    duration_s: float = 0.0,
    listen: Sequence[str] = (),
    scene_path: Path | None = None,
    urdf_path: Path | None = None,
    overwrite: bool = False,
    on_status: Callable[[int, int], None] | None = None,
    open_bus: Callable[[], ZenohBus] | None = None,
) -> ExternalRecording:
    """Record until ``stop`` is set (or ``duration_s`` > 0 elapses). :class:`RecordingError` at
    start if the file cannot be made; ``ValueError`` for an endpoint that is not loopback.
    ``open_bus`` makes the bus (a node's configuration, e.g. TLS); default: loopback ``listen``/``connect``."""

    if not key_exprs:
        raise RecordingError("give at least one key expression to record")
    recorder = SessionRecorder(
        Path(out),
        "record",
        scene_path=scene_path,
        urdf_path=urdf_path,
        extra_metadata={"node": "pcnl-twin record", "keys": " ".join(key_exprs), "connect": " ".join(connect)},
        overwrite=overwrite,
    )
    seen: set[str] = set()
    count = [0]
    t0 = time.monotonic()
    try:
        bus = open_bus() if open_bus is not None else ZenohBus(listen=listen, connect=connect)
    except BaseException:
        recorder.close()
        raise
    try:

        def on_sample(sample) -> None:
            t = _clock.stamp_ns()
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            recorder.record_bus(key, payload, t, stamp_ns(payload, t), "received")
            seen.add(key)
            count[0] += 1

        subs = [bus.session.declare_subscriber(expr, on_sample) for expr in key_exprs]
        deadline = t0 + duration_s if duration_s > 0 else float("inf")
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(min(0.5, max(0.0, deadline - time.monotonic())))
            if on_status is not None:
                on_status(count[0], recorder.lost)
        for s in subs:
            s.undeclare()
    finally:
        bus.close()
        stats = recorder.close()
    return ExternalRecording(stats, tuple(sorted(seen)), time.monotonic() - t0)
