"""Measure a twin node's Falcon-to-approval latency from outside, beside a raw Zenoh round trip.

:class:`ShadowProbe` plays, in this process, the Falcon (a homed ``FalconState`` at 1 kHz, stamped
with CLOCK_MONOTONIC at publish) and a perfect arm (``RobotState`` at 500 Hz equal to the last
approval, from the scene's home pose, so the twin goes straight to teleoperation) for a running
twin node. :meth:`ShadowProbe.step_latencies` moves the grip target by ``step_m`` once the
approvals have settled and times the first approval that moves: from the stamp of the first
Falcon record with the new target to its arrival here (and to the approval's own stamp). Beside it,
:meth:`ShadowProbe.start_pings` times a raw round trip of a record-sized payload to an echo
(:func:`run_echo`, another process on the same kind of link) and back, at 100 Hz, while the steps
run. The Falcon and the arm may be two buses (two certificates under the lab's ACL) or one.
Stamps and arrivals are on this process's stamp clock (:func:`drivers.clock.stamp_ns`); across
machines run every node, and this process, in the ``synced`` time base. Used by
``bench/bench_network.py``.

**How far apart are the lab's clocks?** :class:`ClockWatch` listens to every record of a running
system (read-only) and keeps, per sender, the smallest *receive time minus stamp* it saw: the
fastest one-way trip plus (our clock minus the sender's). With the link's round trip
(:meth:`ShadowProbe.start_pings`, or ``ping``), :class:`ClockOffset` bounds the offset: ``min
delay - round trip <= ours - theirs <= min delay`` (a one-way trip takes between 0 and a round
trip), and :meth:`ClockOffset.advice` says whether the guards' tolerance holds and what to do
when it does not. :meth:`ShadowProbe.clock_offset` does the same for the twin node it drives.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers import clock
from drivers.auth import AuthKey
from drivers.bus import Bus
from drivers.wire import (
    ApprovedCommand,
    Decoder,
    Encoder,
    FalconState,
    Keys,
    RobotFlags,
    RobotState,
    peek_header,
    sender_id_for,
    time_base_of,
)

#: ping payloads start with this (so that an echo or a probe ignores anything else on its keys)
PING_MAGIC = b"PCNLPING"


def run_echo(bus: Bus, ping_key: str, pong_key: str, stop: threading.Event, timeout_s: float = 600.0) -> None:
    """Publish every ping payload heard on ``ping_key`` back on ``pong_key`` until ``stop`` (or the timeout)."""

    def echo(payload: bytes) -> None:
        if payload.startswith(PING_MAGIC):
            bus.publish(pong_key, payload)

    sub = bus.subscribe(ping_key, echo)
    try:
        stop.wait(timeout_s)
    finally:
        sub.unsubscribe()


class ShadowProbe:
    """The Falcon and a perfect arm for one twin node; latencies and raw round trips (see the module doc)."""

    def __init__(self, falcon_bus: Bus, robot_bus: Bus, keys: Keys, key: AuthKey, scene: Any) -> None:
        from drivers.falcon.mapping import DEFAULT_MAPPING

        self._falcon_bus, self._robot_bus, self.keys = falcon_bus, robot_bus, keys
        self._mapping = DEFAULT_MAPPING
        self._robot = scene.robot()
        self._home_q = tuple(float(v) for v in scene.home_q)
        self._home_tip = self._robot.tip(scene.home_q).copy()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.approvals: list[tuple[int, int, tuple[float, ...]]] = []  # (arrival ns, stamp ns, q)
        self._target: dict[str, Any] = {"p": self._home_tip.copy(), "gen": 0, "stamped_gen": -1, "first_stamp": None}
        self._falcon_enc, self._robot_enc = Encoder("falcon-driver", key), Encoder("meca500-driver", key)
        self._dec = Decoder(ApprovedCommand, key)
        self._pongs: dict[int, int] = {}
        self.round_trips_s: list[float] = []
        self._ping_size = len(Encoder("ping", key).encode(ApprovedCommand((0.0,) * 6)))
        robot_bus.subscribe(keys.approved_command, self._on_approved)

    def _on_approved(self, payload: bytes) -> None:
        t = clock.stamp_ns()
        rec = self._dec.decode(payload)
        if rec is not None and isinstance(rec.message, ApprovedCommand) and rec.message.action == 1:
            with self._lock:
                self.approvals.append((t, rec.t_mono_ns, rec.message.q))

    def _spawn(self, fn: Callable[[], None]) -> None:
        th = threading.Thread(target=fn, daemon=True)
        th.start()
        self._threads.append(th)

    def start(self) -> ShadowProbe:
        """Start the Falcon (1 kHz) and the arm (500 Hz)."""
        flags = int(
            RobotFlags.CONNECTED
            | RobotFlags.ACTIVATED
            | RobotFlags.HOMED
            | RobotFlags.MOTION_ENABLED
            | RobotFlags.ARMED
        )

        def falcon_loop() -> None:
            next_t = time.monotonic()
            while not self._stop.is_set():
                with self._lock:
                    p, gen = self._target["p"].copy(), self._target["gen"]
                device = tuple(float(v) for v in self._mapping.to_device(p))
                msg = FalconState(device, tuple(float(v) for v in p), (0.0, 0.0, 0.0), 0, 0, 0, 7)
                t = clock.stamp_ns()
                self._falcon_bus.publish(self.keys.falcon_state, self._falcon_enc.encode(msg, t))
                with self._lock:
                    if self._target["stamped_gen"] != gen:
                        self._target["stamped_gen"], self._target["first_stamp"] = gen, t
                next_t += 0.001
                self._stop.wait(max(0.0, next_t - time.monotonic()))

        def arm_loop() -> None:
            next_t = time.monotonic()
            while not self._stop.is_set():
                with self._lock:
                    q = self.approvals[-1][2] if self.approvals else self._home_q
                state = RobotState(time.monotonic(), q, (0.0,) * 6, flags)
                self._robot_bus.publish(self.keys.robot_state, self._robot_enc.encode(state))
                next_t += 0.002
                self._stop.wait(max(0.0, next_t - time.monotonic()))

        self._spawn(falcon_loop)
        self._spawn(arm_loop)
        return self

    def start_pings(self, ping_bus: Bus, ping_key: str, pong_bus: Bus, pong_key: str, period_s: float = 0.01) -> None:
        """Time raw round trips through an echo (:func:`run_echo` on ``ping_key`` -> ``pong_key``)."""

        def on_pong(payload: bytes) -> None:
            t = time.monotonic_ns()
            if payload.startswith(PING_MAGIC):
                with self._lock:
                    self._pongs[int.from_bytes(payload[len(PING_MAGIC) : len(PING_MAGIC) + 8], "little")] = t

        pong_bus.subscribe(pong_key, on_pong)
        pad = bytes(max(0, self._ping_size - len(PING_MAGIC) - 8))

        def ping_loop() -> None:
            k = 0
            while not self._stop.is_set():
                k += 1
                t = time.monotonic_ns()
                ping_bus.publish(ping_key, PING_MAGIC + k.to_bytes(8, "little") + pad)
                self._stop.wait(period_s)
                with self._lock:
                    got = self._pongs.pop(k, None)
                if got is not None:
                    self.round_trips_s.append((got - t) * 1e-9)

        self._spawn(ping_loop)

    def wait(self, predicate: Callable[[], Any], what: str, timeout_s: float = 30.0) -> Any:
        from twin.rig import wait_until

        return wait_until(predicate, timeout_s, what, poll_s=0.002)

    def wait_for_approvals(self, n: int, timeout_s: float = 60.0) -> None:
        self.wait(lambda: len(self.approvals) > n, f"{n} approvals from the twin node", timeout_s)

    def step_latencies(self, n_steps: int, step_m: float = 0.005) -> tuple[list[float], list[float]]:
        """Latencies (s) of ``n_steps`` grip steps: to the approval's arrival here, and to its stamp."""
        lat_recv: list[float] = []
        lat_stamp: list[float] = []
        base = self._home_tip.copy()
        for i in range(n_steps):

            def settled() -> bool:
                with self._lock:
                    last = [a[2] for a in self.approvals[-30:]]
                return len(last) == 30 and float(np.max(np.abs(np.subtract(last, last[0])))) < 1e-7

            self.wait(settled, "the approvals to settle")
            with self._lock:
                q_settled = np.array(self.approvals[-1][2])
                n0 = len(self.approvals)
                up = step_m if i % 2 == 0 else 0.0
                side = step_m if i % 4 >= 2 else 0.0
                self._target["p"] = base + np.array([0.0, side, up])
                self._target["gen"] += 1
                gen = self._target["gen"]

            def moved(gen: int = gen, n0: int = n0, q_settled: np.ndarray = q_settled) -> tuple[int, int, int] | None:
                with self._lock:
                    if self._target["stamped_gen"] != gen:
                        return None
                    for arr, stamp, q in self.approvals[n0:]:
                        if float(np.max(np.abs(np.array(q) - q_settled))) > 1e-6:
                            return arr, stamp, int(self._target["first_stamp"])
                return None

            arr, stamp, t_step = self.wait(moved, "an approval that moves")
            lat_recv.append((arr - t_step) * 1e-9)
            lat_stamp.append((stamp - t_step) * 1e-9)
        return lat_recv, lat_stamp

    def clock_offset(self) -> ClockOffset:
        """The twin node's clock against ours, from every approval so far and the pings' round trip."""
        with self._lock:
            delays = [arr - stamp for arr, stamp, _ in self.approvals]
            rtt = min(self.round_trips_s) if self.round_trips_s else None
        return ClockOffset(
            "twin-node", len(delays), min(delays) * 1e-9 if delays else float("nan"), rtt, clock.time_base()
        )

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)


# ----------------------------------------------------------------------------- clock offsets

#: the node names whose sender ids a report can name (others are shown as hex ids)
KNOWN_SENDERS = (
    "twin-node",
    "twin-node/telemetry",
    "twin-node/request",
    "meca500-driver",
    "falcon-driver",
    "operator",
)
#: what the guards tolerate of a peer's clock running ahead (StreamGuard's default future tolerance)
DEFAULT_TOLERANCE_S = 0.005


@dataclass(frozen=True)
class ClockOffset:
    """What one sender's records say about its clock against this process's (see the module docstring)."""

    sender: str
    records: int
    min_delay_s: float  # min over its records of (receive time - stamp)
    round_trip_s: float | None  # the link's (smallest) raw round trip, if measured
    time_base: clock.TimeBase

    @property
    def bounds_s(self) -> tuple[float | None, float]:
        """(lower, upper) bounds of (our clock - the sender's); lower is None without a round trip."""
        lower = None if self.round_trip_s is None else self.min_delay_s - self.round_trip_s
        return lower, self.min_delay_s

    @property
    def worst_offset_s(self) -> float | None:
        """The largest clock offset the bounds allow (None without a round trip: unbounded below)."""
        lower, upper = self.bounds_s
        return None if lower is None else max(abs(lower), abs(upper))

    def within(self, tolerance_s: float = DEFAULT_TOLERANCE_S) -> bool:
        worst = self.worst_offset_s
        return worst is not None and worst <= tolerance_s

    def advice(self, tolerance_s: float = DEFAULT_TOLERANCE_S) -> str:
        """One sentence for people: the bound, and what to do when it exceeds ``tolerance_s``."""
        lower, upper = self.bounds_s
        span = (
            f"ours - theirs <= {upper * 1e3:+.3f} ms"
            if lower is None
            else f"{lower * 1e3:+.3f} ms <= ours - theirs <= {upper * 1e3:+.3f} ms"
        )
        head = f"{self.sender} ({self.records} records, {self.time_base.value} time base): {span}"
        if self.within(tolerance_s):
            return f"{head}: within the {tolerance_s * 1e3:.1f} ms the guards tolerate"
        if lower is None:
            return f"{head}: measure the round trip to bound the offset from below (start_pings, or ping)"
        if self.time_base is not clock.TimeBase.SYNCED:
            return (
                f"{head}: beyond the {tolerance_s * 1e3:.1f} ms the guards tolerate; in the monotonic time base "
                "only nodes of one machine agree: run every node with --time-base synced across machines"
            )
        return (
            f"{head}: beyond the {tolerance_s * 1e3:.1f} ms the guards tolerate: its records will be refused "
            "(from_future when its clock is ahead) or eat into the staleness limits (when behind). Check the "
            "synchronisation on both machines (chronyc tracking: 'System time' and 'Root dispersion' well under "
            "1 ms; chronyc sources; with PTP the ptp4l/phc2sys offsets), fix it, then restart the nodes there"
        )


class ClockWatch:
    """Per sender, the smallest receive-time-minus-stamp of its records (read-only; thread-safe).

    Feed it payloads with :meth:`on_payload` (e.g. ``bus.subscribe(f"{prefix}/**", watch.on_payload)``).
    A record is counted only if it verifies under ``key`` and is stamped in this process's time base
    (others are counted in ``other_base``: their stamps say nothing about our clock)."""

    def __init__(self, key: AuthKey, clock_ns: Callable[[], int] = clock.stamp_ns, names: Iterable[str] = ()) -> None:
        self._decoder = Decoder(None, key)
        self._clock_ns = clock_ns
        self._names = {sender_id_for(n): n for n in (*KNOWN_SENDERS, *names)}
        self._min_ns: dict[int, int] = {}
        self._count: dict[int, int] = {}
        self.other_base = 0
        self._lock = threading.Lock()

    def on_payload(self, payload: bytes) -> None:
        t = self._clock_ns()
        h = peek_header(payload)
        if h is None:
            return
        if time_base_of(h.flags) is not clock.time_base():
            with self._lock:
                self.other_base += 1
            return
        rec = self._decoder.decode(payload)
        if rec is None:
            return
        d = t - rec.t_mono_ns
        with self._lock:
            self._count[rec.sender_id] = self._count.get(rec.sender_id, 0) + 1
            if rec.sender_id not in self._min_ns or d < self._min_ns[rec.sender_id]:
                self._min_ns[rec.sender_id] = d

    def offsets(self, round_trip_s: float | None = None) -> list[ClockOffset]:
        """One :class:`ClockOffset` per sender heard, by name."""
        with self._lock:
            items = [(sid, self._min_ns[sid], self._count[sid]) for sid in self._min_ns]
        base = clock.time_base()
        out = [
            ClockOffset(self._names.get(sid, f"0x{sid:08x}"), n, d * 1e-9, round_trip_s, base) for sid, d, n in items
        ]
        return sorted(out, key=lambda o: o.sender)
