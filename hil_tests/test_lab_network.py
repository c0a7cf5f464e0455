"""The lab deployment over Zenoh on loopback: mutual TLS, access control per certificate, the router.

Certificates are made at test time (:mod:`twin.lab.certs`) and every node gets the configuration
``pcnl-twin zenoh-config`` would write for its role (:class:`twin.lab.network.LabNetwork`). Each
"machine" of a lab is a process (or a Zenoh session) on 127.0.0.1 with its own port; the router
layout is the star a lab runs: every node connects to the router only.

What must hold: a link over ``tls/`` between two processes carries records; a peer without a
certificate, with one from another CA or with an expired one gets no link; approvals put by a
process holding another role's valid certificate (and the deployment key) are dropped by the ACL
before they reach the Meca500 driver (it counts none) and the arm does not move, while the same
records put with the twin's certificate do reach it (the control that lets the test fail); a
viewer's certificate can subscribe but every put it makes is dropped; the shadow-mode scenario
runs through the router; a loopback ``tcp/`` endpoint still works with no configuration.

Across machines (the time base, :mod:`drivers.clock`): the twin node runs with its monotonic clock
shifted by a day (the test-only hook ``PCNL_TEST_ONLY_MONOTONIC_OFFSET_S``: as on a machine booted at
another time); with every node (and this process) in the ``synced`` time base the shadow scenario
still passes through the router, and in the ``monotonic`` base the driver refuses every approval of
that twin as stamped in the future and the arm never follows.
"""

from __future__ import annotations

import datetime as dt
import json
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from drivers import clock, wire
from drivers.bus import ZenohBus
from drivers.bus_config import role_config
from drivers.meca500.mock import fetch_motion_record
from drivers.wire import Decoder, Keys, OperatorOp, RobotFlags
from hil_tests.conftest import PYTHON, NodeProcess, free_tcp_port, wait_for_port, wait_until
from twin.console import OperatorConsole
from twin.lab.certs import Credential, make_ca, make_node_certificate, write_credential
from twin.lab.network import LabNetwork
from twin.rig import CLI, FalconScript, ShadowRig
from twin.scene import load_scene

pytestmark = pytest.mark.hil

T = 20.0  # seconds: the timeout of every wait in this module


class Counter:
    """Payloads received on a bus subscription, by their first bytes (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.payloads: list[bytes] = []

    def __call__(self, payload: bytes) -> None:
        with self._lock:
            self.payloads.append(payload)

    def count(self, marker: bytes = b"") -> int:
        with self._lock:
            return sum(1 for p in self.payloads if p.startswith(marker))


def start_router(net: LabNetwork, log_dir: Path) -> NodeProcess:
    router = NodeProcess(CLI + net.router_command(), log_dir / "router.log")
    try:
        wait_until(
            lambda: "router: running" in router.log() or not router.alive(), T, "the router running", poll_s=0.02
        )
    except BaseException:
        router.stop()
        raise
    if not router.alive():
        raise RuntimeError(f"the router exited:\n{router.log()}")
    return router


@pytest.fixture(scope="module")
def star(tmp_path_factory):
    """A lab in the star layout on loopback: certificates, per-role configurations and the router."""
    d = tmp_path_factory.mktemp("star")
    net = LabNetwork.create(d, prefix=f"lab{free_tcp_port()}")
    router = start_router(net, d)
    yield net
    router.stop()


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    """A lab with direct links: the Meca500 role listens; the twin, the Falcon and the viewer dial it."""
    d = tmp_path_factory.mktemp("direct")
    roles = ("twin", "falcon", "meca500", "viewer")
    return LabNetwork.create(
        d, prefix="labdirect", direct={r: ["meca500"] for r in roles if r != "meca500"}, roles=roles
    )


def _raw_peer_config(net: LabNetwork, connect: str, tls: dict) -> zenoh.Config:
    """A Zenoh config as the product writes it for a Falcon node, with other TLS settings (a foreign peer)."""
    cfg = role_config("falcon", net.certs_dir, connect=[connect], prefix=net.prefix)
    cfg["transport"]["link"]["tls"] = tls
    return zenoh.Config.from_json5(json.dumps(cfg))


def _lab_ca(net: LabNetwork) -> Credential:
    return Credential(
        x509.load_pem_x509_certificate((net.certs_dir / "ca.pem").read_bytes()),
        serialization.load_pem_private_key((net.certs_dir / "ca-key.pem").read_bytes(), None),
    )


# ----------------------------------------------------------------------------- links


def test_a_loopback_tcp_endpoint_still_works_with_no_configuration(spawn_node, key_file, zenoh_endpoint):
    keys = Keys("labplain")
    spawn_node(
        CLI
        + ["falcon-driver", "--mock", "--listen", zenoh_endpoint, "--prefix", keys.prefix, "--duration-s", "60"]
        + key_file.args,
        name="falcon",
    )
    wait_for_port(int(zenoh_endpoint.rsplit(":", 1)[1]), T)
    got = Counter()
    dec = Decoder(wire.FalconState, key_file.key)
    with ZenohBus(connect=[zenoh_endpoint]) as bus:
        bus.subscribe(keys.falcon_state, got)
        wait_until(lambda: got.count() >= 50, T, "50 Falcon states over plain loopback tcp")
        records = [dec.decode(p) for p in got.payloads[:50]]
    assert all(r is not None for r in records)
    assert all(not r.flags & wire.RecordFlags.INSECURE_NETWORK for r in records)


def test_two_processes_link_over_tls_with_mutual_authentication(spawn_node, key_file, tmp_path):
    net = LabNetwork.create(tmp_path / "lab", prefix="labtls", direct={"twin": ["falcon"]}, roles=("twin", "falcon"))
    falcon_ep = net.listen_endpoints["falcon"]
    node = spawn_node(
        CLI
        + ["falcon-driver", "--mock", *net.node_args("falcon"), "--prefix", net.prefix, "--duration-s", "60"]
        + key_file.args,
        name="falcon",
    )
    wait_for_port(int(falcon_ep.rsplit(":", 1)[1]), T)
    got, plain = Counter(), Counter()
    dec = Decoder(wire.FalconState, key_file.key)
    with net.open_bus("twin") as bus, ZenohBus(connect=[f"tcp/{falcon_ep.split('/', 1)[1]}"]) as plain_bus:
        bus.subscribe(net_keys(net).falcon_state, got)
        plain_bus.subscribe(net_keys(net).falcon_state, plain)  # plain tcp to the TLS port: no Zenoh link
        wait_until(lambda: got.count() >= 50, T, "50 Falcon states over mutual TLS", context=node.log)
        assert all(dec.decode(p) is not None for p in got.payloads[:50])
        assert plain.count() == 0
        assert [str(z) for z in plain_bus.session.info.peers_zid()] == []


def net_keys(net: LabNetwork) -> Keys:
    return Keys(net.prefix)


@pytest.mark.parametrize("who", ["no certificate", "another CA", "expired"])
def test_a_peer_without_a_valid_certificate_is_refused(direct, tmp_path, who):
    """The Meca500-role listener links the good Falcon peer, and never the bad one (same keys, same run)."""
    d = direct.certs_dir
    listen_ep = direct.listen_endpoints["meca500"]
    tls = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True}
    if who == "another CA":
        write_credential(tmp_path, "falcon", make_node_certificate(make_ca(), "falcon"))
    elif who == "expired":
        past = dt.datetime.now(dt.UTC) - dt.timedelta(days=10)
        write_credential(
            tmp_path, "falcon", make_node_certificate(_lab_ca(direct), "falcon", valid_days=1, not_before=past)
        )
    if who == "no certificate":
        tls["enable_mtls"] = False
    else:
        for side in ("listen", "connect"):
            tls[f"{side}_certificate"] = str(tmp_path / "falcon.pem")
            tls[f"{side}_private_key"] = str(tmp_path / "falcon-key.pem")
    keys = net_keys(direct)
    got = Counter()
    with direct.open_bus("meca500") as listener:
        listener.subscribe(keys.falcon_state, got)
        bad = zenoh.open(_raw_peer_config(direct, listen_ep, tls))
        t_bad = time.monotonic()
        try:
            with direct.open_bus("falcon") as good:
                stop = threading.Event()

                def publish() -> None:
                    while not stop.is_set():
                        bad.put(keys.falcon_state, b"bad")
                        good.publish(keys.falcon_state, b"good")
                        time.sleep(0.005)

                th = threading.Thread(target=publish, daemon=True)
                th.start()
                try:
                    # the bad peer retries its link about once a second: give it two tries while the good one flows
                    wait_until(
                        lambda: got.count(b"good") >= 100 and time.monotonic() - t_bad > 2.5,
                        T,
                        "the good peer's puts for 2.5 s",
                    )
                finally:
                    stop.set()
                    th.join(5.0)
                linked = {str(z) for z in listener.session.info.peers_zid()}
                assert str(bad.info.zid()) not in linked
                assert str(good.session.info.zid()) in linked
                assert got.count(b"bad") == 0
        finally:
            bad.close()


# ----------------------------------------------------------------------------- the ACL


def test_each_peer_enforces_the_acl_on_its_own_direct_links(direct):
    keys = net_keys(direct)
    got = Counter()
    with direct.open_bus("meca500") as driver_side:
        driver_side.subscribe(keys.approved_command, got)
        with direct.open_bus("falcon") as falcon, direct.open_bus("viewer") as viewer, direct.open_bus("twin") as twin:
            wait_until(lambda: len(list(driver_side.session.info.peers_zid())) == 3, T, "three peers linked")

            def put_all() -> bool:
                falcon.publish(keys.approved_command, b"falcon")
                viewer.publish(keys.approved_command, b"viewer")
                twin.publish(keys.approved_command, b"twin")
                return got.count(b"twin") >= 100

            wait_until(put_all, T, "100 approvals from the twin's certificate", poll_s=0.002)
    assert got.count(b"falcon") == 0 and got.count(b"viewer") == 0


def test_a_viewer_certificate_can_subscribe_but_cannot_put_on_any_key(star):
    keys = net_keys(star)
    every_key = [getattr(keys, name) for name in dir(Keys) if isinstance(getattr(Keys, name), property)]
    assert keys.approved_command in every_key and keys.robot_operator in every_key and len(set(every_key)) >= 12
    at_driver, at_twin, at_viewer = Counter(), Counter(), Counter()
    with star.open_bus("meca500") as driver_side, star.open_bus("twin") as twin, star.open_bus("viewer") as viewer:
        driver_side.subscribe(f"{keys.prefix}/**", at_driver)
        twin.subscribe(f"{keys.prefix}/**", at_twin)
        viewer.subscribe(keys.twin_status, at_viewer)

        def put_all() -> bool:
            for k in every_key:
                viewer.publish(k, b"viewer")
            twin.publish(keys.twin_status, b"twin")
            return at_viewer.count(b"twin") >= 50 and at_driver.count(b"twin") >= 50

        wait_until(put_all, T, "the twin's status at the viewer and at the driver (50 each)", poll_s=0.005)
        # the viewer's own subscription sees its own puts locally (same session); nobody else does
        assert at_driver.count(b"viewer") == 0 and at_twin.count(b"viewer") == 0


ROGUE = r"""
import json, sys, time
from drivers.auth import read_key_file
from drivers.bus_config import open_bus, plan_bus
from drivers.wire import ApprovedCommand, Encoder, Event, Keys, Severity

cfg = json.loads(sys.argv[1])
keys = Keys(cfg["prefix"])
bus = open_bus(plan_bus(cfg["role"], config_file=cfg["config"], prefix=cfg["prefix"]))
key = read_key_file(cfg["key_file"])
approvals = Encoder("twin-node", key)  # the driver's approver identity, tagged with the deployment key
beacon = Encoder("rogue", key)
q = tuple(cfg["q"])
t0 = time.monotonic()
n = 0
while time.monotonic() - t0 < cfg["duration_s"]:
    n += 1
    bus.publish(keys.approved_command, approvals.encode(ApprovedCommand(q, n, 0.3)))
    if n % 5 == 0:  # on a key this certificate may put on: proves the link and the router carry its puts
        bus.publish(cfg["beacon_key"], beacon.encode(Event(int(Severity.INFO), n, "ROGUE_BEACON", "")))
    time.sleep(0.002)
print(f"rogue: sent {n} approvals as twin-node with the {cfg['role']} certificate", flush=True)
bus.close()
"""


class DriverRig:
    """Mock Meca500 + Meca500 driver on the star network; this process is the operator."""

    def __init__(self, net: LabNetwork, log_dir: Path, key_file) -> None:
        self.net, self.log_dir, self.key_file = net, log_dir, key_file
        self.keys = net_keys(net)
        self.robot_port, self.fault_port = free_tcp_port(), free_tcp_port()
        self.stats = log_dir / "driver-stats.json"
        self.nodes: list[NodeProcess] = []
        self.bus = net.open_bus("operator")
        self.console = OperatorConsole(self.bus, key_file.key, self.keys)
        self.beacons = Counter()

    def start(self) -> DriverRig:
        self.nodes.append(
            NodeProcess(
                CLI + ["mock-meca500", "--port", str(self.robot_port), "--fault-port", str(self.fault_port)],
                self.log_dir / "mock.log",
            )
        )
        wait_for_port(self.fault_port, T)
        self.driver = NodeProcess(
            CLI
            + ["meca500-driver", "--robot", f"127.0.0.1:{self.robot_port}", *self.net.node_args("meca500")]
            + ["--prefix", self.keys.prefix, "--staleness-s", "0.3", "--monitor-stale-s", "0.3"]
            + ["--stats-json", str(self.stats), *self.key_file.args],
            self.log_dir / "driver.log",
        )
        self.nodes.append(self.driver)
        homed = self.console.wait_for(lambda: self.console.robot and self.console.robot.flags & RobotFlags.HOMED, T)
        assert homed, f"no homed robot through the router:\n{self.driver.log()}"
        for op in (OperatorOp.RESET_ERROR, OperatorOp.RESUME_MOTION):
            result = self.console.send(op, timeout_s=T)
            assert result.ok, f"{op.name}: {result.kind}: {result.text}"
        armed = self.console.wait_for(lambda: self.console.robot.flags & RobotFlags.ARMED, T)
        assert armed, "the driver did not arm"
        return self

    def rogue(self, role: str, beacon_key: str, duration_s: float) -> NodeProcess:
        q = np.asarray(self.console.robot.q) + np.array([0.08, 0.0, 0.0, 0.0, 0.0, 0.0])
        cfg = {
            "role": role,
            "config": str(self.net.configs[role]),
            "prefix": self.keys.prefix,
            "key_file": str(self.key_file.path),
            "q": q.tolist(),
            "duration_s": duration_s,
            "beacon_key": beacon_key,
        }
        self.bus.subscribe(beacon_key, self.beacons)
        node = NodeProcess([PYTHON, "-c", ROGUE, json.dumps(cfg)], self.log_dir / f"rogue-{role}.log")
        self.nodes.append(node)
        return node

    def motion(self, since_s: float) -> list:
        return list(fetch_motion_record(self.fault_port, since_s)[:, 1:])

    def stop_driver(self) -> dict:
        self.driver.stop(timeout_s=10.0)
        return json.loads(self.stats.read_text())

    def close(self) -> None:
        for n in reversed(self.nodes):
            n.stop()
        self.bus.close()


@pytest.fixture
def driver_rig(star, tmp_path, key_file):
    rig = DriverRig(star, tmp_path, key_file)
    try:
        yield rig.start()
    finally:
        rig.close()


def test_approvals_from_another_roles_certificate_are_dropped_before_the_driver(driver_rig):
    rig = driver_rig
    t0 = time.monotonic()
    approved_seq0 = rig.console.robot.approved_seq
    rogue = rig.rogue("falcon", rig.keys.falcon_event, duration_s=4.0)
    wait_until(
        lambda: rig.beacons.count() >= 100, T, "100 of the rogue's beacons through the router", context=rogue.log
    )
    wait_until(lambda: not rogue.alive(), T, "the rogue done")
    assert "rogue: sent" in rogue.log()
    state = rig.console.robot
    assert state.approved_seq == approved_seq0 and not state.flags & RobotFlags.MOTION_ENABLED
    record = rig.motion(t0)
    assert len(record) > 100 and all(np.array_equal(q, record[0]) for q in record), "the arm moved"
    stats = rig.stop_driver()
    assert stats["approvals_accepted"] == 0 and stats["approvals_refused"] == {} and stats["approvals_lost"] == 0


def test_control_the_same_approvals_with_the_twins_certificate_reach_the_driver(driver_rig):
    rig = driver_rig
    t0 = time.monotonic()
    approved_seq0 = rig.console.robot.approved_seq
    rogue = rig.rogue("twin", rig.keys.twin_event, duration_s=4.0)
    wait_until(lambda: rig.beacons.count() >= 100, T, "100 beacons through the router", context=rogue.log)
    moved = rig.console.wait_for(lambda: rig.console.robot.approved_seq > approved_seq0, T)
    assert moved, "no approval of the twin's certificate reached the driver"
    wait_until(lambda: not rogue.alive(), T, "the publisher done")
    record = rig.motion(t0)
    assert any(not np.array_equal(q, record[0]) for q in record), "the arm did not move"
    assert rig.stop_driver()["approvals_accepted"] > 0


# ----------------------------------------------------------------------------- shadow mode through the router

P_FOLLOW = (0.17, 0.0, 0.18)  # above the phantom (as hil_tests/test_shadow_mode.py)
P_NOGO = (0.235, 0.0, 0.075)  # inside the colon


def _shadow_rig(tmp_path: Path, net: LabNetwork) -> ShadowRig:
    script = FalconScript(
        hand_path="waypoints",
        waypoints=((0.0, P_FOLLOW), (8.0, P_FOLLOW), (10.0, P_NOGO), (30.0, P_NOGO)),
        extra=("--duration-s", "90"),
    )
    (tmp_path / "rig").mkdir()
    return ShadowRig(
        tmp_path / "rig",
        falcon=script,
        twin_args=("--falcon-stale-ms", "300", "--robot-stale-ms", "300", "--valid-for-ms", "300"),
        driver_args=("--staleness-s", "0.3", "--monitor-stale-s", "0.3"),
        network=net,
    )


def test_shadow_mode_runs_through_the_router_with_every_node_on_its_own_certificate(tmp_path):
    """Falcon node, twin node and Meca500 driver (and this process, the operator) each link only to
    the router: the twin homes the arm, the tip follows the grip, a grip in the colon is refused."""
    net = LabNetwork.create(tmp_path / "lab", prefix=f"labshadow{free_tcp_port()}")
    router = start_router(net, tmp_path)
    rig = None
    try:
        rig = _shadow_rig(tmp_path, net)
        rig.start()
        _shadow_scenario(rig)
    finally:
        if rig is not None:
            rig.close()
        router.stop()


def _shadow_scenario(rig: ShadowRig) -> None:
    """The shadow-mode scenario through the router: homing, the tip at the grip, the colon refused."""
    assert len(list(rig.bus.session.info.routers_zid())) == 1 and list(rig.bus.session.info.peers_zid()) == []
    rig.wait(lambda: "BLOCKED:ROBOT_DISARMED" in rig.events("twin_event"), "the twin waiting for the operator", T)
    rig.arm(T)
    robot = load_scene().robot()

    def tip() -> np.ndarray:
        return robot.tip(np.array(rig.last("state").q))

    def rearm_if_stopped() -> None:
        st = rig.last("state")
        if st is not None and not st.flags & RobotFlags.ARMED:
            rig.arm(T)  # a descheduled node on this 2-core machine stopped the arm: the operator re-arms

    def at(p, tol_m: float) -> bool:
        rearm_if_stopped()
        return bool(np.linalg.norm(tip() - np.asarray(p)) < tol_m)

    rig.wait(lambda: at(P_FOLLOW, 1.5e-3), "the tip at the grip", 60.0)
    rig.wait(lambda: any(not v.message.ok for _, v in rig.get("verdict")), "a gate rejection of the colon grip", 30.0)
    t_held = time.monotonic()
    rig.wait(lambda: time.monotonic() - t_held > 1.0 and rig.last("falcon") is not None, "a second in the colon")
    assert np.linalg.norm(tip() - np.asarray(P_NOGO)) > 0.03
    assert rig.get("approved"), "no approval seen through the router"
    for name in ("twin-node", "meca500-driver", "falcon-driver"):
        assert rig.nodes[name].alive(), f"{name} exited:\n{rig.nodes[name].log()}"


def _clock_check(net: LabNetwork, rig: ShadowRig) -> subprocess.CompletedProcess:
    """``pcnl-twin clock-check`` on the lab with the viewer's certificate, 2 s, a 2 ms round trip."""
    check = subprocess.run(
        [*CLI, "clock-check", *net.node_args("viewer"), "--prefix", net.prefix, "--key-file", str(rig.key_file)]
        + ["--duration-s", "2", "--round-trip-ms", "2"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    print(check.stdout, check.stderr)
    return check


#: the twin node's monotonic clock is a day ahead of the other nodes': as if it ran on a machine booted a day earlier
TWIN_MONOTONIC_OFFSET_S = "86400"


@pytest.mark.parametrize("time_base", ["synced", "monotonic"])
def test_shadow_mode_across_machines_with_unrelated_monotonic_clocks_needs_the_synced_time_base(
    tmp_path, monkeypatch, time_base
):
    net = LabNetwork.create(tmp_path / "lab", prefix=f"labclock{free_tcp_port()}", time_base=time_base)
    assert f'pcnl_time_base": "{time_base}"' in net.configs["twin"].read_text()
    router = start_router(net, tmp_path)
    clock.set_time_base(time_base)  # this process (observer and operator) is one more machine of the lab
    rig = None
    try:
        rig = _shadow_rig(tmp_path, net)
        rig.start_mock_robot()
        monkeypatch.setenv(clock.TEST_OFFSET_ENV, TWIN_MONOTONIC_OFFSET_S)
        try:
            rig.start_twin()
        finally:
            monkeypatch.delenv(clock.TEST_OFFSET_ENV)
        twin_log = rig.nodes["twin-node"].log()
        assert f"TEST HOOK {clock.TEST_OFFSET_ENV} is set" in twin_log and f"time base {time_base}" in twin_log
        rig.start_driver()
        rig.wait(
            lambda: (s := rig.last("state")) is not None and s.flags & RobotFlags.HOMED, "a homed robot from the driver"
        )
        rig.start_falcon()
        if time_base == "synced":
            _shadow_scenario(rig)
            check = _clock_check(net, rig)
            assert check.returncode == 0, check.stdout + check.stderr
            for name in ("twin-node", "meca500-driver", "falcon-driver"):
                assert f"{name} (" in check.stdout and "within the 5.0 ms" in check.stdout
            return

        def refused_from_future(since_s: float) -> bool:
            return any(
                r.message.kind == "REJECTED_COMMAND" and "from_future" in r.message.text
                for _, r in rig.get("robot_event", since_s)
            )

        rig.wait(lambda: refused_from_future(-1.0), "the driver refusing the twin's approvals as from the future", T)
        rig.arm(T)  # the operator arms the driver: it still obeys nothing the shifted twin stamps
        t_armed = time.monotonic()
        rig.wait(lambda: refused_from_future(t_armed), "approvals refused after the operator armed the driver", T)
        state = rig.last("state")
        assert state.approved_seq == 0 and not state.flags & RobotFlags.MOTION_ENABLED
        assert rig.get("approved") == [] and rig.get("status") == []  # this process refuses them too
        check = _clock_check(net, rig)  # what an operator runs to see why
        assert check.returncode == 1, check.stdout + check.stderr
        twin_line = next(line for line in check.stdout.splitlines() if "twin-node (" in line)
        assert "beyond the 5.0 ms" in twin_line and "--time-base synced" in twin_line
    finally:
        if rig is not None:
            rig.close()
        router.stop()
        clock.set_time_base("monotonic")
