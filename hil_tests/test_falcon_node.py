"""The falcon-driver node as a process against its mock, over loopback Zenoh.

The node runs with the deployment key; this test process plays the twin, whose force records come
from the identity "twin-node/telemetry" (the only one the node takes forces from).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers import wire
from drivers.auth import AuthKey
from drivers.bus import ZenohBus
from drivers.falcon.codec import Buttons
from drivers.falcon.mapping import DEFAULT_MAPPING

from .conftest import PYTHON, KeyFile, wait_for_port, wait_until

pytestmark = pytest.mark.hil

FORCE_SENDER = "twin-node/telemetry"  # the node's default force sender
REPORT_S = 1.0  # the node reports rejected force records at most once per this interval


class Listener:
    """Collects the node's states and events; publishes forces as the twin would."""

    def __init__(self, endpoint: str, keys: wire.Keys, key: wire.AuthKey):
        self.bus = ZenohBus(connect=[endpoint])
        self.keys = keys
        self.key = key
        self.states: list[wire.FalconState] = []
        self.events: list[wire.Event] = []
        self._lock = threading.RLock()  # wait() holds it around predicates that use the helpers below
        self.bus.subscribe(keys.falcon_state, self._on_state)
        self.bus.subscribe(keys.falcon_event, self._on_event)
        self.enc = wire.Encoder(FORCE_SENDER, key)

    def _on_state(self, b: bytes) -> None:
        with self._lock:
            self.states.append(wire.decode(b, self.key, wire.FalconState).message)

    def _on_event(self, b: bytes) -> None:
        with self._lock:
            self.events.append(wire.decode(b, self.key, wire.Event).message)

    def wait(self, pred, timeout_s: float, what: str):
        def locked():
            with self._lock:
                return pred(self)

        return wait_until(locked, timeout_s, what, poll_s=0.01)

    def count(self) -> int:
        with self._lock:
            return len(self.states)

    def workspace(self, since: int, until: int | None = None) -> np.ndarray:
        with self._lock:
            return np.array([s.position_workspace_m for s in self.states[since:until]])

    def events_since(self, since: int, kind: str) -> list[wire.Event]:
        with self._lock:
            return [e for e in self.events[since:] if e.kind == kind]

    def n_events(self) -> int:
        with self._lock:
            return len(self.events)

    def wait_at_rest(self, timeout_s: float = 10.0, window: int = 200) -> np.ndarray:
        """Wait until the grip has stayed within 0.3 mm over the last ``window`` states; its mean position."""

        def still(lis):
            if len(lis.states) < window:
                return None
            p = np.array([s.position_workspace_m for s in lis.states[-window:]])
            return tuple(p.mean(axis=0)) if np.ptp(p, axis=0).max() < 3e-4 else None

        return np.array(self.wait(still, timeout_s, "the hand at rest"))

    def push_force(
        self,
        f_ws,
        duration_s: float,
        rate_hz: float = 200.0,
        encoder: wire.Encoder | None = None,
        stamp_offset_ns: int = 0,
    ) -> None:
        """Publish a force stream (the stimulus) for ``duration_s``; returns the number of records."""
        enc = encoder or self.enc
        end = time.monotonic() + duration_s
        n = 0
        while time.monotonic() < end:
            self.bus.publish(
                self.keys.falcon_force, enc.encode(wire.FalconForce(tuple(f_ws)), time.monotonic_ns() + stamp_offset_ns)
            )
            n += 1
            time.sleep(1.0 / rate_hz)  # the stream's pace
        return n

    def close(self) -> None:
        self.bus.close()


class Pusher:
    """A force stream from a thread until stopped (the twin's haptic stream)."""

    def __init__(self, lis: Listener, f_ws, rate_hz: float = 200.0):
        self._stop = threading.Event()

        def run():
            while not self._stop.is_set():
                lis.bus.publish(lis.keys.falcon_force, lis.enc.encode(wire.FalconForce(tuple(f_ws))))
                self._stop.wait(1.0 / rate_hz)

        self._thread = threading.Thread(target=run, daemon=True, name="force-pusher")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def start_driver(spawn_node, endpoint: str, prefix: str, key_file: KeyFile, *extra: str):
    node = spawn_node(
        [
            PYTHON,
            "-m",
            "twin.cli",
            "falcon-driver",
            "--mock",
            "--listen",
            endpoint,
            "--prefix",
            prefix,
            "--duration-s",
            "60",
            *key_file.args,
            *extra,
        ],
        name="falcon-driver",
    )
    wait_for_port(int(endpoint.rsplit(":", 1)[1]), timeout_s=20)
    return node


def test_mock_driver_homes_reports_a_button_press_and_stops_with_zero_torque(spawn_node, zenoh_endpoint, key_file):
    keys = wire.Keys("hilfalcon1")
    node = start_driver(spawn_node, zenoh_endpoint, keys.prefix, key_file, "--mock-press", "CENTER@3.5:0.3")
    lis = Listener(zenoh_endpoint, keys, key_file.key)
    try:
        lis.wait(lambda heard: any(s.homing == 7 for s in heard.states), 20, "all three arms homed")
        lis.wait(lambda heard: any(e.kind == "HOMED" for e in heard.events), 5, "the HOMED event")
        lis.wait(
            lambda heard: (
                any(s.pressed & Buttons.CENTER for s in heard.states)
                or any(e.kind == "BUTTON_PRESSED" for e in heard.events)
            ),
            10,
            "the CENTER press",
        )
        lis.wait(
            lambda heard: any(e.kind == "BUTTON_RELEASED" and e.code == Buttons.CENTER for e in heard.events),
            10,
            "the CENTER release",
        )
        last = lis.states[-1]
        np.testing.assert_allclose(
            last.position_workspace_m, DEFAULT_MAPPING.to_workspace(last.position_device_m), atol=1e-12
        )
        cycles = [s.cycle for s in lis.states]
        assert cycles == sorted(cycles) and len(set(cycles)) == len(cycles)
    finally:
        lis.close()
    assert node.stop() == 0
    assert "zero torque sent" in node.log_path.read_text()


def test_streamed_guidance_force_moves_the_simulated_hand_and_stops_when_the_stream_goes_stale(
    spawn_node, zenoh_endpoint, key_file
):
    keys = wire.Keys("hilfalcon2")
    node = start_driver(
        spawn_node, zenoh_endpoint, keys.prefix, key_file, "--stale-force-ms", "100"
    )  # slack for a loaded test machine
    lis = Listener(zenoh_endpoint, keys, key_file.key)
    pusher = None
    try:
        lis.wait(lambda heard: any(s.homing == 7 for s in heard.states), 20, "all three arms homed")
        rest = lis.wait_at_rest()  # the homing gesture is over
        # 3 N up in the workspace is 3 N along device +y: about 20 mm on the 150 N/m hand, 30 mm after the 1.5 scale
        pusher = Pusher(lis, (0.0, 0.0, 3.0))
        lis.wait(lambda heard: heard.states[-1].position_workspace_m[2] - rest[2] > 0.010, 5, "the hand moving up")
        pushed = lis.wait_at_rest()
        pusher.stop()
        assert pushed[2] - rest[2] > 0.015, (rest, pushed)
        assert abs(pushed[0] - rest[0]) < 0.005 and abs(pushed[1] - rest[1]) < 0.005
        # no more force records: the driver zeroes the torque once they are 100 ms old, the hand falls back
        lis.wait(
            lambda heard: abs(heard.states[-1].position_workspace_m[2] - rest[2]) < 0.003, 5, "the hand back at rest"
        )
        released = lis.wait_at_rest()
    finally:
        if pusher is not None:
            pusher.stop()
        lis.close()
    assert abs(released[2] - rest[2]) < 0.003, (rest, released)
    assert node.stop() == 0
    assert "torque zeroed" in node.log_path.read_text()


def test_forces_without_the_key_from_another_identity_or_from_the_future_do_not_move_the_hand(
    spawn_node, zenoh_endpoint, key_file
):
    keys = wire.Keys("hilfalcon3")
    node = start_driver(spawn_node, zenoh_endpoint, keys.prefix, key_file, "--stale-force-ms", "100")
    lis = Listener(zenoh_endpoint, keys, key_file.key)
    try:
        lis.wait(lambda heard: any(s.homing == 7 for s in heard.states), 20, "all three arms homed")
        rest = lis.wait_at_rest()
        since, n0 = lis.n_events(), lis.count()
        t0 = time.monotonic()
        up = (0.0, 0.0, 3.0)
        bad = [
            dict(encoder=wire.Encoder(FORCE_SENDER, AuthKey.generate())),  # not the deployment's key
            dict(encoder=wire.Encoder("operator-console", key_file.key)),  # a key holder, not the twin
            dict(stamp_offset_ns=10_000_000_000),  # the twin's identity, stamped 10 s ahead (would never go stale)
        ]
        sent = sum(lis.push_force(up, 0.6, rate_hz=400.0, **kw) for kw in bad)
        moved = np.abs(lis.workspace(n0) - rest).max()
        assert moved < 0.003, f"the hand moved {1e3 * moved:.1f} mm under forces it must ignore"
        # every rejection is counted and reported at most once a second, with the count since the last report:
        # one more bad record every 0.1 s until the reports account for (nearly) all of them
        flush = wire.Encoder("operator-console", key_file.key)

        def counted():
            lis.bus.publish(lis.keys.falcon_force, flush.encode(wire.FalconForce(up)))
            n = sum(e.code for e in lis.events_since(since, "BAD_FORCE_RECORD"))
            return n if n >= 0.95 * sent else None

        counted_n = wait_until(counted, 10, f"{sent} rejections reported", poll_s=0.1)
        elapsed = time.monotonic() - t0
        reports = lis.events_since(since, "BAD_FORCE_RECORD")
        assert len(reports) <= 2 + elapsed / REPORT_S, (len(reports), elapsed)
        assert counted_n <= sent + 10 * elapsed + 1  # nothing counted twice (the flush adds at most 10 a second)
        texts = " ".join(e.text for e in reports)
        assert "does not verify" in texts, texts  # the first report is the first bad record's
        # positive control: the twin's own fresh stream moves it
        pusher = Pusher(lis, up)
        try:
            lis.wait(lambda heard: heard.states[-1].position_workspace_m[2] - rest[2] > 0.015, 5, "the hand pushed up")
        finally:
            pusher.stop()
    finally:
        lis.close()
    assert node.stop() == 0
    log = node.log_path.read_text()
    lines = log.count("force command rejected")
    assert 1 <= lines <= 2 + elapsed / REPORT_S + 2, lines  # the log is rate-limited too


def test_the_falcon_node_refuses_to_run_without_a_deployment_key(spawn_node, zenoh_endpoint):
    node = spawn_node(
        [PYTHON, "-m", "twin.cli", "falcon-driver", "--mock", "--listen", zenoh_endpoint, "--duration-s", "5"],
        name="keyless-falcon",
        env={"PCNL_KEY_FILE": ""},
    )
    assert node.proc.wait(timeout=20) == 2
    assert "no deployment key" in node.log()
