"""What ``pcnl-twin view --connect`` reads from a running system (twin.viewer.bus_source.BusSource), on a LocalBus.

The test plays the nodes: it publishes genuine records (encoded with the deployment key under the
nodes' identities) and forged ones, and checks what the viewer would show, and that the viewer
never publishes anything.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.auth import AuthKey
from drivers.bus import LocalBus
from drivers.wire import (
    ApprovedCommand,
    Encoder,
    Event,
    FalconForce,
    FalconState,
    GateVerdict,
    JointRequest,
    Keys,
    RobotFlags,
    RobotState,
    Severity,
    TwinStatus,
)
from twin.rig import wait_until
from twin.viewer.bus_source import STATUS_STALE_S, BusSource, stage_name

KEY = AuthKey.generate()
KEYS = Keys("viewertest")
READY = int(RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED | RobotFlags.ARMED)


class SpyBus(LocalBus):
    """A LocalBus that remembers every publish made through it."""

    def __init__(self) -> None:
        super().__init__()
        self.published: list[str] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.published.append(key)
        super().publish(key, payload)


class Nodes:
    """The system's nodes, as far as the viewer can tell: encoders under the nodes' identities."""

    def __init__(self, bus: LocalBus, key: AuthKey = KEY):
        self.bus = bus
        self.robot = Encoder("meca500-driver", key)
        self.falcon = Encoder("falcon-driver", key)
        self.telemetry = Encoder("twin-node/telemetry", key)
        self.request = Encoder("twin-node/request", key)

    def arm(self, q) -> None:
        msg = RobotState(0.0, tuple(float(v) for v in q), (0.0,) * 6, READY)
        self.bus.publish(KEYS.robot_state, self.robot.encode(msg))

    def status(self, stage="teleop", blocked="", detail="", phase="free", t_ns=None) -> None:
        self.bus.publish(KEYS.twin_status, self.telemetry.encode(TwinStatus(stage, blocked, detail, phase), t_ns))

    def verdict(self, ok: bool, reasons: str = "", clearance: float = 0.004, angle: float = -1.0) -> None:
        msg = GateVerdict(1, int(ok), clearance, angle, 1e-4, reasons)
        self.bus.publish(KEYS.gate_verdict, self.telemetry.encode(msg))

    def event(self, kind: str, text: str) -> None:
        self.bus.publish(KEYS.twin_event, self.telemetry.encode(Event(int(Severity.WARNING), 1, kind, text)))

    def request_rcm(self, q, rcm) -> None:
        msg = JointRequest(tuple(float(v) for v in q), 1, tuple(float(v) for v in rcm))
        self.bus.publish(KEYS.joint_request, self.request.encode(msg))

    def force(self, f) -> None:
        self.bus.publish(KEYS.falcon_force, self.telemetry.encode(FalconForce(tuple(float(v) for v in f))))

    def grip(self, target, homing: int = 7) -> None:
        msg = FalconState((0.0, 0.0, 0.1), tuple(float(v) for v in target), (0.0,) * 3, 0, 0, 0, homing)
        self.bus.publish(KEYS.falcon_state, self.falcon.encode(msg))


@pytest.fixture
def bus():
    b = SpyBus()
    yield b
    b.close()


@pytest.fixture
def source(bus, default_scene):
    seen: list = []
    src = BusSource(bus, default_scene, KEY, seen.append, keys=KEYS)
    src.seen = seen  # type: ignore[attr-defined]
    return src


def poll(bus: LocalBus, source: BusSource):
    bus.flush()
    return source.poll()


def test_the_live_state_becomes_a_shadow_mode_tick_report(bus, source, default_scene):
    nodes = Nodes(bus)
    q = np.asarray(default_scene.home_q)
    port = tuple(default_scene.port.center_m)
    nodes.arm(q)
    nodes.status(stage="teleop", phase="rcm")
    nodes.verdict(False, "COLLISION_NOGO:colon,SURFACE_ANGLE", clearance=0.0, angle=14.0)
    nodes.event("GATE_REJECTED", "step rejected (3 since the last report): the shaft enters colon")
    nodes.request_rcm(q, port)
    nodes.force((0.0, 1.0, 0.0))
    nodes.grip((0.19, -0.03, 0.16))
    r = poll(bus, source)
    assert r is not None and source.seen == [r]
    assert r.mode == "shadow" and r.stage == "ENGAGED" and r.blocked_code is None and r.approved
    assert r.q_rad == pytest.approx(tuple(q))
    assert r.tip_m == pytest.approx(tuple(default_scene.robot().tip(q)))
    assert r.rcm_m == pytest.approx(port) and r.force_n == (0.0, 1.0, 0.0) and r.tip_target_m == (0.19, -0.03, 0.16)
    assert r.gate is not None and not r.gate.ok and r.gate.codes == ("COLLISION_NOGO:colon", "SURFACE_ANGLE")
    assert r.gate.text.endswith("the shaft enters colon") and r.gate.surface_angle_deg == 14.0


def test_a_block_and_its_sentence_come_from_the_twins_status(bus, source):
    Nodes(bus).status(
        stage="waiting", blocked="FALCON_NOT_HOMED", detail="Falcon not homed (homing bits 0x3, need 0x7)"
    )
    r = poll(bus, source)
    assert r.stage == "WAITING" and r.blocked_code == "FALCON_NOT_HOMED" and not r.approved
    assert r.blocked_text == "Falcon not homed (homing bits 0x3, need 0x7)"


def test_no_twin_status_is_shown_as_such(bus, source):
    nodes = Nodes(bus)
    nodes.status(t_ns=time.monotonic_ns() - int((STATUS_STALE_S + 0.5) * 1e9))
    r = poll(bus, source)
    assert r.blocked_code == "NO_TWIN_STATUS" and "is the twin node running" in r.blocked_text
    assert poll(bus, source) is not None  # shown again while the status stays missing (its age grows)


def test_forged_records_and_other_identities_are_never_shown(bus, source, default_scene):
    forger = Nodes(bus, AuthKey.generate())  # not the deployment's key
    forger.arm(np.zeros(6))
    forger.status(blocked="FORGED")
    impostor = Encoder("falcon-driver", KEY)  # a genuine key holder speaking for the twin on its status key
    bus.publish(KEYS.twin_status, impostor.encode(TwinStatus("teleop", "IMPOSTOR", "", "free")))
    r = poll(bus, source)
    assert r is not None and r.q_rad is None and r.blocked_code == "NO_TWIN_STATUS"
    assert source.rejected_records >= 3


def test_the_falcon_grip_is_not_a_target_before_it_is_homed(bus, source):
    Nodes(bus).grip((0.1, 0.1, 0.1), homing=3)
    r = poll(bus, source)
    assert r.tip_target_m is None


def test_nothing_new_gives_no_report(bus, source):
    Nodes(bus).status()
    assert poll(bus, source) is not None
    assert poll(bus, source) is None


def test_the_viewer_never_publishes(bus, source, default_scene):
    nodes = Nodes(bus)
    nodes.arm(default_scene.home_q)
    nodes.status()
    nodes.verdict(True)
    before = list(bus.published)
    source.start()
    try:
        wait_until(lambda: (bus.flush(), source.seen)[1], 10.0, "a report from the source's thread")
    finally:
        source.stop()
    assert bus.published == before  # only the test's own records went out
    assert not any(k == KEYS.approved_command for k in bus.published)


def test_it_refuses_to_run_without_the_key(bus, default_scene):
    with pytest.raises(TypeError, match="deployment key"):
        BusSource(bus, default_scene, None, lambda r: None, keys=KEYS)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "stage, phase, name",
    [
        ("waiting", "free", "WAITING"),
        ("homing", "free", "HOMING"),
        ("teleop", "free", "VERTICAL"),
        ("teleop", "rcm", "ENGAGED"),
    ],
)
def test_stage_names_match_the_live_loops(stage, phase, name):
    assert stage_name(TwinStatus(stage, "", "", phase)) == name


def test_an_approval_key_is_not_among_what_it_reads(source):
    assert KEYS.approved_command not in source._mailboxes
    assert ApprovedCommand not in {s.decoder.expect for s in source.streams.values()}
