"""The Meca500 driver against the mock Meca500 over Zenoh, each node in its own process.

Rig: ``pcnl-twin mock-meca500`` (with its fault port) and ``pcnl-twin meca500-driver``
started as subprocesses with the rig's deployment key; this test process is the twin
(approvals as "twin-node") and the operator's console (operator commands as "operator"),
and listens to state and events on a loopback Zenoh endpoint. The driver also listens on
an endpoint of its own, where other processes (rogues) connect to it directly.
Motion is judged from the mock's own motion record (fetched over its fault port) and
from the published state. The mock stamps with CLOCK_MONOTONIC, which this process shares.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import socket
import threading
import time
import warnings
from dataclasses import dataclass

import pytest

from drivers import wire
from drivers.auth import AuthKey
from drivers.bus import ZenohBus
from drivers.meca500.mock import fault_request, fetch_motion_record
from drivers.wire import (
    ApprovalAction,
    ApprovedCommand,
    Decoder,
    Encoder,
    Event,
    JointRequest,
    Keys,
    OperatorCommand,
    OperatorOp,
    RobotFlags,
    RobotState,
)
from hil_tests.conftest import PYTHON, KeyFile, NodeProcess, free_tcp_port, make_key_file, wait_for_port, wait_until
from ik.params import JOINT_ACCEL_LIMITS_RAD_S2


class StallRerun(UserWarning):
    """A test was run again because a process of this machine froze (see :func:`retried_on_stall`)."""


# the suite turns warnings into errors; a rerun's warning is shown in the summary instead (an error would fail the
# very test the rerun is for: CI failed that way once)
pytestmark = [pytest.mark.hil, pytest.mark.filterwarnings("always::hil_tests.test_meca500_driver.StallRerun")]

T = 10.0  # seconds: the timeout of every wait in this module
RATE_HZ = 500.0
APPROVER = "twin-node"  # the driver's default --approver
OPERATOR = "operator"  # the driver's default --operator
THROTTLE_S = 0.2  # the driver reports rejected records at most once per this interval (per kind)
# Staleness limit of the shared rigs (and validity of their approvals): slack for a loaded test machine (on
# 2 cores with a concurrent test run, approvals were seen arriving 0.5 s late). The velocity timeout stays the
# driver's 30 ms (a stall then pauses the arm, never moves it). The driver's default staleness (0.03 s) is
# tested on a rig of its own.
SLACK_S = 1.0
CLI = [PYTHON, "-m", "twin.cli"]

# A process of its own that publishes approvals straight to the driver's endpoint: with a key
# file (a key holder under other identities) or without one (a random key: not the deployment's).
ROGUE = r"""
import json, sys, time
import zenoh
from drivers.auth import AuthKey, read_key_file
from drivers.bus import loopback_config
from drivers.wire import ApprovedCommand, Encoder, Keys
from twin.rig import wait_until

cfg = json.loads(sys.argv[1])
key = read_key_file(cfg["key_file"]) if cfg["key_file"] else AuthKey.generate()
session = zenoh.open(loopback_config(connect=[cfg["connect"]]))
pub = session.declare_publisher(Keys(cfg["prefix"]).approved_command)
wait_until(lambda: pub.matching_status.matching, 10.0, "rogue: the driver's subscriber matching", poll_s=0.01)
encoders = [Encoder(name, key) for name in cfg["senders"]]
q, period, n = tuple(cfg["q"]), 1.0 / cfg["rate_hz"], cfg["count"]
t0 = time.monotonic()
for i in range(n):
    pub.put(encoders[i % len(encoders)].encode(ApprovedCommand(q, i + 1, cfg["valid_for_s"])))
    delay = t0 + (i + 1) * period - time.monotonic()
    if delay > 0:
        time.sleep(delay)  # the stream's pace: absolute deadlines at rate_hz
print(f"rogue: sent {n} approvals in {time.monotonic() - t0:.3f} s (key {key.key_id})", flush=True)
pub.undeclare()
session.close()
"""


@dataclass(frozen=True)
class Streamed:
    last_stamp_ns: int
    last_q: tuple
    hook_stamps_ns: dict  # {hook t_s: stamp (ns) when it ran}
    sent: dict  # {seq: (stamp ns, q)} of the streamed approvals
    until_met: bool = False


_RIGS: list = []  # every rig made in this module, for retried_on_stall


def retried_on_stall(test):
    """Run a test again (at most three runs) when it failed in a run where a driver reported
    MONITORING_STALE: no robot sample for 30 ms, i.e. this machine froze a process that long. The driver
    then halts, as it must, and the test's own claim cannot be judged in that run. Each rerun is a warning."""

    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        for run in range(1, 4):
            marks = {id(r): r.n_events() for r in _RIGS}
            try:
                return test(*args, **kwargs)
            except (AssertionError, TimeoutError):
                stalled = any(r.events_since(marks.get(id(r), 0), "MONITORING_STALE") for r in list(_RIGS))
                if run == 3 or not stalled:
                    raise
                warnings.warn(
                    f"{test.__name__}: run {run} saw MONITORING_STALE (a process froze for 30 ms); running it again",
                    StallRerun,
                    stacklevel=2,
                )

    return wrapper


class Rig:
    def __init__(
        self,
        log_dir,
        key_file: KeyFile,
        sim: bool = False,
        staleness_s: float | None = SLACK_S,
        start_driver: bool = True,
    ):
        self.log_dir = log_dir
        self.key_file = key_file
        self.sim = sim
        self.staleness_s = staleness_s  # None: the driver's defaults
        self.valid_for_s = ApprovedCommand((0.0,) * 6).valid_for_s if staleness_s is None else staleness_s
        self.robot_port, self.fault_port, zport = free_tcp_port(), free_tcp_port(), free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{zport}"
        self.keys = Keys(f"pcnltest{zport}")
        self.bus = ZenohBus(listen=[self.endpoint])
        key = key_file.key
        self.twin = Encoder(APPROVER, key)  # the twin's approval session
        self.console = Encoder(OPERATOR, key)  # the operator's console
        self.states: list[RobotState] = []
        self.events: list[tuple[float, Event]] = []  # (arrival time, event)
        self._lock = threading.Lock()
        sdec, edec = Decoder(RobotState, key), Decoder(Event, key)

        def on_state(b):
            rec = sdec.decode(b)
            if rec is not None:
                with self._lock:
                    self.states.append(rec.message)

        def on_event(b):
            rec = edec.decode(b)
            if rec is not None:
                with self._lock:
                    self.events.append((time.monotonic(), rec.message))

        self.bus.subscribe(self.keys.robot_state, on_state)
        self.bus.subscribe(self.keys.robot_event, on_event)
        self.nodes: list[NodeProcess] = []
        self.driver: NodeProcess | None = None
        self.driver_endpoint = ""
        _RIGS.append(self)
        try:
            self.nodes.append(
                NodeProcess(
                    CLI + ["mock-meca500", "--port", str(self.robot_port), "--fault-port", str(self.fault_port)],
                    log_dir / "mock.log",
                )
            )
            wait_for_port(self.fault_port, T)
            if start_driver:
                self.start_driver()
        except BaseException:
            self.close()
            raise

    def start_driver(self) -> None:
        """Start a driver process (a new one after a crash: same robot, same bus) and wait for its first state."""
        self.driver_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        args = [
            "meca500-driver",
            "--robot",
            f"127.0.0.1:{self.robot_port}",
            "--connect",
            self.endpoint,
            "--listen",
            self.driver_endpoint,
            "--prefix",
            self.keys.prefix,
            *self.key_file.args,
        ]
        if self.staleness_s is not None:
            args += ["--staleness-s", str(self.staleness_s)]
        n = len(self.states)
        self.driver = NodeProcess(
            CLI + args + (["--sim"] if self.sim else []), self.log_dir / f"driver-{len(self.nodes)}.log"
        )
        self.nodes.append(self.driver)
        self.wait(
            lambda: len(self.states) > n and self.state().flags & RobotFlags.HOMED, "driver publishing a homed robot"
        )

    def close(self) -> None:
        for n in reversed(self.nodes):
            n.stop()
        self.bus.close()

    def logs(self) -> str:
        with self._lock:
            events = [f"{e.kind} {e.code}: {e.text}" for _, e in self.events[-20:]]
            state = self.states[-1] if self.states else None
        nodes = "\n".join(f"--- {n.log_path.name}\n{n.log()[-3000:]}" for n in self.nodes)
        return f"{nodes}\n--- last state: {state}\n--- last events:\n" + "\n".join(events)

    # -------------------------------------------------------------- observation

    def state(self) -> RobotState | None:
        with self._lock:
            return self.states[-1] if self.states else None

    def n_states(self) -> int:
        with self._lock:
            return len(self.states)

    def states_since(self, since: int) -> list[RobotState]:
        with self._lock:
            return self.states[since:]

    def wait(self, predicate, what: str, timeout_s: float = T):
        return wait_until(predicate, timeout_s, what, context=self.logs)

    def n_events(self) -> int:
        with self._lock:
            return len(self.events)

    def events_since(self, since: int, kind: str | None = None) -> list[Event]:
        with self._lock:
            return [e for _, e in self.events[since:] if kind is None or e.kind == kind]

    def timed_events_since(self, since: int, kind: str) -> list[tuple[float, Event]]:
        with self._lock:
            return [(t, e) for t, e in self.events[since:] if e.kind == kind]

    def wait_event(self, kind: str, since: int, timeout_s: float = T, where=lambda e: True) -> Event:
        def found():
            return next((e for e in self.events_since(since, kind) if where(e)), None)

        return self.wait(found, f"event {kind}", timeout_s)

    def record(self, since_s: float) -> list:
        return [(r[0], r[1:]) for r in fetch_motion_record(self.fault_port, since_s).tolist()]

    def fault(self, line: str) -> None:
        assert fault_request(self.fault_port, line)["ok"]

    # -------------------------------------------------------------- the operator's console

    def operator_record(self, op: OperatorOp, encoder: Encoder | None = None, t_mono_ns: int | None = None) -> bytes:
        return (encoder or self.console).encode(OperatorCommand(int(op), "pytest"), t_mono_ns=t_mono_ns)

    def publish_operator(self, record: bytes) -> None:
        self.bus.publish(self.keys.robot_operator, record)

    def operator(self, op: OperatorOp, record: bytes | None = None) -> Event:
        """Send one operator command (or the given record) and wait for its outcome."""
        since = self.n_events()
        self.publish_operator(record if record is not None else self.operator_record(op))
        outcomes = (f"OPERATOR_{op.name}", "OPERATOR_FAILED")
        return self.wait(
            lambda: next((e for e in self.events_since(since) if e.kind in outcomes), None),
            f"operator {op.name} outcome",
        )

    def wait_at_rest(self) -> None:
        """Until the measured joint velocities are zero (the mock's are exactly zero at rest)."""
        self.wait(lambda: not any(self.state().qd), "the arm at rest")

    def ready(self) -> tuple[float, ...]:
        """Recover explicitly (reset error, resume) and return the measured joints (the arm at rest).
        A stream that a previous step left tracking is stopped first (operator STOP)."""
        if self.state().flags & RobotFlags.MOTION_ENABLED:
            self.operator(OperatorOp.STOP)
        self.wait(lambda: not (self.state().flags & RobotFlags.MOTION_ENABLED), "previous stream stopped")
        self.wait_at_rest()
        self.operator(OperatorOp.RESET_ERROR)
        ev = self.operator(OperatorOp.RESUME_MOTION)
        assert ev.kind == "OPERATOR_RESUME_MOTION", ev.text
        self.wait(
            lambda: (f := self.state().flags) & RobotFlags.ARMED and not f & (RobotFlags.PAUSED | RobotFlags.ERROR),
            "robot resumed and the driver armed",
        )
        return self.state().q

    # -------------------------------------------------------------- the twin

    def approval(
        self,
        q,
        encoder: Encoder | None = None,
        t_mono_ns: int | None = None,
        action: ApprovalAction = ApprovalAction.MOVE,
    ) -> bytes:
        t = time.monotonic_ns() if t_mono_ns is None else t_mono_ns
        msg = ApprovedCommand(tuple(q), valid_for_s=self.valid_for_s, action=int(action))
        return (encoder or self.twin).encode(msg, t_mono_ns=t)

    def publish_approval(self, record: bytes) -> None:
        self.bus.publish(self.keys.approved_command, record)

    def approve(
        self,
        q,
        t_mono_ns: int | None = None,
        encoder: Encoder | None = None,
        action: ApprovalAction = ApprovalAction.MOVE,
    ) -> int:
        t = time.monotonic_ns() if t_mono_ns is None else t_mono_ns
        self.publish_approval(self.approval(q, encoder, t, action))
        return t

    def stream(
        self, duration_s: float, target, encoder: Encoder | None = None, hooks: dict | None = None, until=None
    ) -> Streamed:
        """Publish fresh approvals of target(t) at 500 Hz for ``duration_s`` (or until ``until()``, checked every
        50 ms, is true: then ``until_met``); ``hooks`` {t_s: fn()} run once, at the first tick at or after t_s
        (their stamps are returned). Returns the last stamp (ns) and target, and every approval sent."""
        pending = sorted((hooks or {}).items())
        fired: dict = {}
        sent: dict = {}
        enc = encoder or self.twin
        period = 1.0 / RATE_HZ
        t0 = time.monotonic()
        k = 0
        met = False
        while True:
            t = k * period
            if t > duration_s:
                break
            if until is not None and k % 25 == 0 and until():
                met = True
                break
            while pending and pending[0][0] <= t:
                at, fn = pending.pop(0)
                fired[at] = time.monotonic_ns()
                fn()
            q = tuple(target(t))
            stamp = self.approve(q, encoder=enc)
            sent[enc.last_seq] = (stamp, q)
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # the stream's pace: absolute deadlines at RATE_HZ
        return Streamed(stamp, q, fired, sent, met)

    def assert_follows(self, target, encoder: Encoder | None = None) -> None:
        """Positive control: approvals of target(t) move the arm (streamed until the mock's record shows it;
        on a loaded machine the driver may first have a backlog of records to work through)."""
        t0 = time.monotonic()
        s = self.stream(T, target, encoder, until=lambda: moving_times(self.record(t0)))
        assert s.until_met, f"the arm did not follow the approvals within {T} s\n{self.logs()}"

    def flush_rejections(self, since: int, bad_record, at_least: int) -> int:
        """Publish ``bad_record()`` every 50 ms until the REJECTED_COMMAND reports since ``since`` count
        ``at_least`` rejections (proof that the driver has worked through a flood); returns the count and
        the number of records it published."""
        published = 0

        def counted():
            nonlocal published
            self.publish_approval(bad_record())
            published += 1
            n = sum(e.code for e in self.events_since(since, "REJECTED_COMMAND"))
            return n if n >= at_least else None

        n = wait_until(counted, T, f"{at_least} rejections reported", poll_s=0.05, context=self.logs)
        return n, published

    def rogue(
        self, name: str, q, senders: list[str], count: int, rate_hz: float, key_file: KeyFile | None
    ) -> NodeProcess:
        """A process of its own publishing ``count`` approvals of ``q`` to the driver's endpoint."""
        cfg = {
            "connect": self.driver_endpoint,
            "prefix": self.keys.prefix,
            "key_file": str(key_file.path) if key_file else None,
            "senders": senders,
            "q": list(q),
            "count": count,
            "rate_hz": rate_hz,
            "valid_for_s": self.valid_for_s,
        }
        node = NodeProcess([PYTHON, "-c", ROGUE, json.dumps(cfg)], self.log_dir / f"{name}-{len(self.nodes)}.log")
        self.nodes.append(node)
        return node


class Streamer:
    """Approvals of target(t) at 500 Hz from a thread, until stopped (a twin that keeps approving)."""

    def __init__(self, rig: Rig, target, encoder: Encoder):
        self.rig, self.target, self.encoder = rig, target, encoder
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="approval-streamer")
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / RATE_HZ
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            self.rig.approve(self.target(k * period), encoder=self.encoder)
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=T)


class RawRobotClient:
    """A bare control-port client of the mock robot (NUL-framed text): another controller than the driver."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=T)
        self.buf = b""
        assert self.read_until("[3000]")

    def send(self, line: str) -> None:
        self.sock.sendall(line.encode("ascii") + b"\0")

    def read_until(self, prefix: str) -> str:
        deadline = time.monotonic() + T
        while True:
            while b"\0" not in self.buf:
                assert time.monotonic() < deadline, f"no {prefix} from the mock"
                chunk = self.sock.recv(4096)
                assert chunk, "the mock closed the connection"
                self.buf += chunk
            msg, self.buf = self.buf.split(b"\0", 1)
            if msg.decode("ascii").startswith(prefix):
                return msg.decode("ascii")

    def close(self) -> None:
        self.sock.close()


def moving_times(record) -> list[float]:
    """Times of the mock's motion ticks whose joints changed since the previous tick."""
    return [b[0] for a, b in itertools.pairwise(record) if a[1] != b[1]]


def max_deviation(record, q_ref) -> float:
    return max((max(abs(a - b) for a, b in zip(q, q_ref, strict=True)) for _, q in record), default=0.0)


@pytest.fixture(scope="module")
def deploy_key(tmp_path_factory) -> KeyFile:
    return make_key_file(tmp_path_factory.mktemp("meca500-key"))


@pytest.fixture(scope="module")
def rig(tmp_path_factory, deploy_key):
    r = Rig(tmp_path_factory.mktemp("meca500-rig"), deploy_key)
    yield r
    r.close()


def ramp(q0, speed_rad_s: float, joint: int = 0):
    sign = -1.0 if q0[joint] > 0 else 1.0

    def target(t):
        q = list(q0)
        q[joint] += sign * speed_rad_s * t
        return q

    return target


def offset(q0, d: float, joint: int = 0) -> tuple:
    q = list(q0)
    q[joint] += -d if q0[joint] > 0 else d
    return tuple(q)


# ----------------------------------------------------------------------------- following and stopping


@retried_on_stall
def test_targets_streamed_at_500_hz_are_followed(rig):
    q0 = rig.ready()
    amp, dur = 0.2, 1.0
    sign = -1.0 if q0[0] > 0 else 1.0

    def target(t):
        s = 0.5 * (1 - math.cos(math.pi * min(t, dur) / dur))  # smooth 0 -> 1, zero speed at both ends
        return [q0[0] + sign * amp * s, q0[1] + 0.5 * amp * s, *q0[2:]]

    since, n0 = rig.n_events(), rig.n_states()
    t_start = time.monotonic()
    sent = rig.stream(dur + 0.3, target).sent  # the move, then 0.3 s holding the final target
    final = rig.state()
    assert not rig.events_since(since, "STALE_COMMAND") and final.flags & RobotFlags.ARMED, rig.events_since(since)
    assert final.q[0] == pytest.approx(q0[0] + sign * amp, abs=1e-3)
    assert final.q[1] == pytest.approx(q0[1] + 0.5 * amp, abs=1e-3)
    during = [s for s in rig.states_since(n0) if t_start < s.robot_time_s < t_start + dur and s.approved_seq in sent]
    assert len(during) > 100  # the state is published at the monitoring rate
    # lag behind the approved target the driver is following (the state names it): peak target speed
    # 0.31 rad/s, P gain 40/s: ~8 mrad, plus one velocity timeout of coasting if a process stalls
    lags = sorted(abs(s.q[0] - sent[s.approved_seq][1][0]) for s in during)
    assert lags[int(0.95 * len(lags))] < 0.02 and lags[-1] < 0.05, (lags[int(0.95 * len(lags))], lags[-1])
    assert final.approved_seq > 0 and final.flags & RobotFlags.MOTION_ENABLED and final.flags & RobotFlags.ARMED


def test_with_the_default_staleness_the_arm_stops_on_its_own_after_the_last_approval(tmp_path, key_file):
    """Behaviour only: the stream stops, the driver halts and the arm comes to rest (the time it takes is
    measured by bench/bench_meca500.py and bench/bench_faults.py, never asserted here)."""
    rig = Rig(tmp_path, key_file, staleness_s=None)  # the driver's defaults: 30 ms staleness and velocity timeout
    try:
        assert rig.valid_for_s == 0.03
        latencies, runs = [], 0
        while runs < 10 and not latencies:
            runs += 1
            q0 = rig.ready()
            since = rig.n_events()
            sent = rig.stream(0.3, ramp(q0, 0.1)).sent
            rig.wait(lambda: not rig.state().flags & RobotFlags.ARMED, "the driver halted")
            rig.wait(lambda: rig.state().flags & RobotFlags.PAUSED, "robot paused by the driver")
            st = rig.state()
            halts = rig.events_since(since, "STALE_COMMAND")
            if not halts or rig.events_since(since, "MONITORING_STALE"):
                continue  # a process froze for 30 ms (the driver stopped for that): no measurement
            assert halts[0].severity == 2
            t_last = sent[st.approved_seq][0] * 1e-9  # the last approval the driver took (a stall may drop the rest)
            moves = moving_times(rig.record(t_last - 0.2))
            assert not moves or moves[-1] < t_last + 0.2, "the arm kept moving after the stream went stale"
            if any(t_last - 0.02 < t < t_last for t in moves):  # else a process stalled just then: no measurement
                latencies.append(moves[-1] - t_last)
        assert latencies, f"no run without a stalled process in {runs} runs"
        print(f"arm at rest {1e3 * latencies[0]:.1f} ms after the last approval")
    finally:
        rig.close()


@retried_on_stall
def test_after_a_stop_fresh_approvals_move_nothing_until_the_operator_resumes(rig):
    q0 = rig.ready()
    rig.stream(0.2, ramp(q0, 0.1))
    since = rig.n_events()
    rig.wait_event("STALE_COMMAND", since)
    rig.wait(lambda: rig.state().flags & RobotFlags.PAUSED, "robot paused by the driver")
    rig.wait_at_rest()
    q_halted = rig.state().q
    t0 = time.monotonic()
    rig.stream(0.3, ramp(q_halted, 0.2))
    assert not moving_times(rig.record(t0))
    assert rig.wait_event("REJECTED_COMMAND", since, where=lambda e: "halted" in e.text)
    q1 = rig.ready()
    rig.assert_follows(ramp(q1, 0.2))


@retried_on_stall
def test_nothing_but_a_fresh_approved_command_moves_the_arm(rig):
    q0 = rig.ready()
    far = offset(q0, 0.3)
    since = rig.n_events()
    good = rig.approval(far)
    corrupt = bytearray(good)
    corrupt[30] ^= 0xFF
    t0 = time.monotonic()
    end = t0 + 0.4
    while time.monotonic() < end:
        now = time.monotonic_ns()
        rig.bus.publish(rig.keys.joint_request, rig.twin.encode(JointRequest(tuple(far))))
        rig.bus.publish(rig.keys.approved_command, rig.twin.encode(JointRequest(tuple(far))))
        rig.bus.publish(rig.keys.approved_command, rig.twin.encode(OperatorCommand(int(OperatorOp.RESUME_MOTION))))
        rig.bus.publish(rig.keys.approved_command, b"\x00garbage\xff" * 7)
        rig.bus.publish(rig.keys.approved_command, bytes(corrupt))
        rig.approve(far, t_mono_ns=now - int((rig.valid_for_s + 0.2) * 1e9))  # 200 ms past its validity
        rig.approve(far, t_mono_ns=now + 50_000_000)  # 50 ms in the future
        bad = list(far)
        bad[1] = 3.0  # J2 beyond its limit
        rig.approve(bad)
        time.sleep(0.002)  # the flood's pace: a burst every 2 ms for 0.4 s
    assert not moving_times(rig.record(t0))
    assert rig.wait_event("REJECTED_COMMAND", since)
    assert not rig.state().flags & RobotFlags.MOTION_ENABLED
    # positive control: fresh approvals do move it
    rig.assert_follows(lambda t: far)


# ----------------------------------------------------------------------------- robot faults


@retried_on_stall
def test_a_robot_error_stops_motion_is_published_and_needs_an_explicit_reset(rig):
    q0 = rig.ready()
    since = rig.n_events()
    rig.stream(0.2, ramp(q0, 0.1))
    rig.fault("motion_error 3005")
    ev = rig.wait_event("ROBOT_ERROR", since)
    assert ev.code == 3005
    rig.wait(lambda: rig.state().flags & RobotFlags.ERROR and rig.state().error_code == 3005, "error in the state")
    t0 = time.monotonic()
    rig.stream(0.2, ramp(rig.state().q, 0.1))
    assert not moving_times(rig.record(t0))
    refused = rig.operator(OperatorOp.RESUME_MOTION)
    assert refused.kind == "OPERATOR_FAILED" and "RESET_ERROR" in refused.text
    q1 = rig.ready()
    rig.assert_follows(ramp(q1, 0.1))


@retried_on_stall
def test_the_robot_error_event_carries_the_code_when_the_status_arrives_before_the_message(rig):
    q0 = rig.ready()
    since = rig.n_events()
    s = rig.stream(0.4, ramp(q0, 0.1), hooks={0.2: lambda: rig.fault("motion_error_status_first 3026 0.03")})
    t_fault = s.hook_stamps_ns[0.2] * 1e-9
    ev = rig.wait_event("ROBOT_ERROR", since)
    assert ev.code == 3026, ev.text
    assert "3026" in ev.text
    assert [e.code for e in rig.events_since(since, "ROBOT_ERROR")] == [3026]  # one event, with the code
    assert rig.wait_event("ROBOT_ERROR_MESSAGE", since, where=lambda e: e.code == 3026)
    rig.wait(lambda: rig.state().flags & RobotFlags.ERROR and rig.state().error_code == 3026, "error code in the state")
    moves = moving_times(rig.record(t_fault - 0.1))
    assert moves and moves[-1] - t_fault < 0.01  # the mock hard-stops with the status push
    assert not rig.state().flags & RobotFlags.ARMED
    q1 = rig.ready()
    rig.assert_follows(ramp(q1, 0.1))


@retried_on_stall
def test_a_lost_connection_stops_motion_and_the_operator_reconnects(rig):
    q0 = rig.ready()
    since = rig.n_events()
    rig.stream(0.1, ramp(q0, 0.1))
    rig.fault("disconnect")
    rig.wait_event("CONNECTION_LOST", since)
    rig.wait(lambda: not rig.state().flags & RobotFlags.CONNECTED, "state without CONNECTED")
    q1 = rig.ready()
    assert rig.wait_event("RECONNECTED", since)
    rig.assert_follows(ramp(q1, 0.1))


def test_frozen_monitoring_stops_motion(rig):
    q0 = rig.ready()
    since = rig.n_events()
    rig.fault("monitoring freeze")
    try:
        rig.stream(0.4, ramp(q0, 0.1))
        rig.wait_event("MONITORING_STALE", since)
    finally:
        rig.fault("monitoring on")
    rig.ready()


@retried_on_stall
def test_a_safety_stop_stops_motion_and_blocks_resume_until_released(rig):
    q0 = rig.ready()
    since = rig.n_events()
    rig.stream(0.1, ramp(q0, 0.1))
    rig.fault("safety_stop on")
    rig.wait_event("SAFETY_STOP", since)
    rig.wait(lambda: rig.state().flags & RobotFlags.SAFETY_STOP, "SAFETY_STOP flag")
    assert rig.operator(OperatorOp.RESUME_MOTION).kind == "OPERATOR_FAILED"
    rig.fault("safety_stop off")
    q1 = rig.ready()
    rig.assert_follows(ramp(q1, 0.1))


# ----------------------------------------------------------------------------- stops from the operator and the twin


@retried_on_stall
def test_an_operator_stop_halts_a_running_stream(rig):
    q0 = rig.ready()
    since = rig.n_events()
    target = ramp(q0, 0.1)
    stop = rig.operator_record(OperatorOp.STOP)
    rig.stream(0.4, target, hooks={0.15: lambda: rig.publish_operator(stop)})
    ev = rig.wait_event("STOPPED_BY_OPERATOR", since)
    assert "pytest" in ev.text
    # the stream went on for ~0.25 s after the stop: nothing of it moved the arm
    assert not moving_times(rig.record(time.monotonic() - 0.15))


@retried_on_stall
def test_a_stop_approval_halts_a_moving_arm_at_once_and_latches_until_the_operator_resumes(rig):
    speed = 0.3
    bound_s = 0.008 + speed / JOINT_ACCEL_LIMITS_RAD_S2[0]  # a few ms, then the deceleration at J1's limit
    latencies, runs = [], 0
    while runs < 5 and not latencies:
        runs += 1
        q0 = rig.ready()
        since = rig.n_events()
        s = rig.stream(
            0.6, ramp(q0, speed), hooks={0.3: lambda: rig.approve(rig.state().q, action=ApprovalAction.STOP)}
        )
        t_stop = s.hook_stamps_ns[0.3] * 1e-9
        ev = rig.wait_event("STOPPED_BY_TWIN", since)
        assert ev.severity == 2
        moves = moving_times(rig.record(t_stop - 0.1))
        # latched: the 0.3 s of fresh MOVE approvals after the STOP moved nothing once the arm was at rest
        assert moves and moves[-1] < t_stop + 0.15, "the arm kept moving after the STOP"
        assert not rig.events_since(since, "STALE_COMMAND")
        st = rig.state()
        assert st.flags & RobotFlags.PAUSED and not st.flags & (RobotFlags.ARMED | RobotFlags.MOTION_ENABLED)
        assert "STOPPED_BY_TWIN" in rig.wait_event("REJECTED_COMMAND", since, where=lambda e: "halted" in e.text).text
        if any(t_stop - 0.01 < t < t_stop for t in moves):  # else a process stalled just then: no measurement
            latencies.append(moves[-1] - t_stop)
    assert latencies, f"no run without a stalled process in {runs} runs"
    print(
        f"arm at rest {1e3 * latencies[0]:.1f} ms after the STOP "
        f"(a few ms plus the deceleration: {1e3 * bound_s:.1f} ms)"
    )
    q1 = rig.ready()
    rig.assert_follows(ramp(q1, 0.1))


# ----------------------------------------------------------------------------- who may approve


@retried_on_stall
def test_approvals_tagged_with_another_key_never_move_the_arm_and_are_reported_rate_limited(rig):
    q0 = rig.ready()
    since = rig.n_events()
    t0 = time.monotonic()
    n = 2000
    rogue = rig.rogue("rogue-nokey", offset(q0, 0.3), [APPROVER], n, 4000.0, key_file=None)
    assert rogue.proc.wait(timeout=30) == 0, rogue.log()
    foreign = Encoder(APPROVER, AuthKey.generate())  # one more such record every 50 ms, until the flood is reported
    counted, flushes = rig.flush_rejections(since, lambda: rig.approval(q0, foreign), int(0.95 * n))
    assert not moving_times(rig.record(t0))
    assert not rig.state().flags & RobotFlags.MOTION_ENABLED
    timed = rig.timed_events_since(since, "REJECTED_COMMAND")
    events = [e for _, e in timed]
    assert all("does not verify" in e.text for e in events), [e.text for e in events]
    span = timed[-1][0] - timed[0][0]
    assert len(events) <= 2 + span / THROTTLE_S and len(events) <= 12, (len(events), span)
    # each report carries the number of rejections since the last one (the first one also what earlier tests
    # left in the throttle): nothing is silently lost, nothing is counted twice
    assert counted - events[0].code < n + flushes, (counted, n, flushes)
    rig.assert_follows(lambda t: offset(q0, 0.3))  # the deployment's approver still moves it


@retried_on_stall
def test_approvals_from_a_key_holder_with_another_identity_never_move_the_arm(rig):
    key = rig.key_file.key
    q0 = rig.ready()
    since = rig.n_events()
    t0 = time.monotonic()
    senders = ["operator-console", OPERATOR, "twin-node/telemetry"]
    n = 600
    rogue = rig.rogue("rogue-identity", offset(q0, 0.3), senders, n, 1000.0, key_file=rig.key_file)
    assert rogue.proc.wait(timeout=30) == 0, rogue.log()
    console = Encoder("operator-console", key)
    rig.flush_rejections(since, lambda: rig.approval(offset(q0, 0.3), console), int(0.95 * n))
    assert not moving_times(rig.record(t0))
    assert not rig.state().flags & RobotFlags.MOTION_ENABLED
    timed = rig.timed_events_since(since, "REJECTED_COMMAND")
    assert all("is not the approver" in e.text for _, e in timed), [e.text for _, e in timed]
    assert len(timed) <= 2 + (timed[-1][0] - timed[0][0]) / THROTTLE_S
    rig.assert_follows(lambda t: offset(q0, 0.3))


@retried_on_stall
def test_a_replayed_approval_record_does_not_move_the_arm(rig):
    q0 = rig.ready()
    rig.stream(0.1, lambda t: q0)  # tracking: the session is armed and holds the arm at q0
    far = offset(q0, 0.3)
    r_far = rig.approval(far)
    r_hold = rig.approval(q0)
    seq_far = wire.decode(r_far, rig.key_file.key).seq
    since, n0 = rig.n_events(), rig.n_states()
    t0 = time.monotonic()
    rig.publish_approval(r_far)
    rig.publish_approval(r_hold)

    # the same bytes again while they are still fresh (for 0.1 s at least, until a report names them):
    # if one were taken, the arm would head for far
    def reported():
        rig.publish_approval(r_far)
        return time.monotonic() > t0 + 0.1 and any(
            "not newer" in e.text for e in rig.events_since(since, "REJECTED_COMMAND")
        )

    wait_until(reported, 0.8, "the replays refused", poll_s=0.001, context=rig.logs)  # (r_hold is valid for 1 s)
    t_replays = time.monotonic()
    rig.wait(lambda: not rig.state().flags & RobotFlags.MOTION_ENABLED, "the stream stopped (stale)")
    assert "replayed" in rig.wait_event("REJECTED_COMMAND", since, where=lambda e: "not newer" in e.text).text
    # one tick toward far at most (~0.1 mrad), never the 0.1 s of replays
    assert max_deviation(rig.record(t0), q0) < 0.002 and t_replays - t0 >= 0.1
    seqs = [s.approved_seq for s in rig.states_since(n0)]
    assert seq_far + 1 in seqs and seq_far not in seqs[seqs.index(seq_far + 1) :]
    # later, armed again: the same bytes are stale and still move nothing
    rig.ready()
    since = rig.n_events()
    t1 = time.monotonic()

    def refused_as_stale():
        rig.publish_approval(r_far)
        return any("stale" in e.text for e in rig.events_since(since, "REJECTED_COMMAND"))

    wait_until(refused_as_stale, T, "the old record refused as stale", poll_s=0.002, context=rig.logs)
    assert not moving_times(rig.record(t1))
    rig.assert_follows(lambda t: far)  # the genuine session goes on


# ----------------------------------------------------------------------------- sessions of the approver


@retried_on_stall
def test_a_restarted_approver_is_refused_while_halted_and_obeyed_after_the_operator_resumes(rig):
    key = rig.key_file.key
    q0 = rig.ready()
    before = Encoder(APPROVER, key)  # the twin before its restart
    rig.stream(0.2, ramp(q0, 0.1), encoder=before)
    since = rig.n_events()
    rig.wait(
        lambda: not rig.state().flags & RobotFlags.ARMED, "the stream stopped"
    )  # the twin died: its stream went stale
    rig.wait_at_rest()
    restarted = Encoder(APPROVER, key)  # the same identity, a new session
    t0 = time.monotonic()
    rig.stream(0.3, ramp(rig.state().q, 0.2), encoder=restarted)
    assert not moving_times(rig.record(t0))
    assert rig.wait_event("REJECTED_COMMAND", since, where=lambda e: "halted" in e.text)
    q1 = rig.ready()
    rig.assert_follows(ramp(q1, 0.2), encoder=restarted)
    # the session obeyed is the restarted one: the old session coming back (still fresh) is not
    q2 = rig.ready()
    rig.stream(0.1, lambda t: q2, encoder=restarted)  # re-armed: the restarted session is bound again
    since = rig.n_events()
    t2 = time.monotonic()

    def both(t):
        rig.approve(offset(q2, 0.3), encoder=before)
        return q2

    rig.stream(0.2, both, encoder=restarted)
    assert max_deviation(rig.record(t2), q2) < 0.002
    assert not rig.events_since(since, "STALE_COMMAND")
    assert rig.wait_event("REJECTED_COMMAND", since, where=lambda e: "session other than the one armed" in e.text)


@retried_on_stall
def test_a_record_with_a_huge_seq_from_another_session_does_not_lock_out_the_approver(rig):
    key = rig.key_file.key
    q0 = rig.ready()
    since = rig.n_events()
    n0 = rig.n_states()
    session = wire.new_session_id()

    def forge():  # fresh, in limits, tagged with the key, from the approver's identity: only its session is foreign
        msg = ApprovedCommand(offset(q0, 0.3), valid_for_s=rig.valid_for_s)
        rig.publish_approval(wire.encode(msg, key, wire.sender_id_for(APPROVER), session, 2**64 - 1))

    target = ramp(q0, 0.2)
    s = rig.stream(0.2, target, hooks={0.1: forge})  # the genuine session moves the arm; the forgery comes mid-way
    seq_at_forgery = max(seq for seq, (stamp, _) in s.sent.items() if stamp <= s.hook_stamps_ns[0.1])
    # the genuine session goes on and is still obeyed: its later approvals are taken and the arm follows them
    t1 = time.monotonic()
    s = rig.stream(
        T,
        lambda t: target(0.2 + t),
        until=lambda: (
            seq_at_forgery + 100 <= rig.state().approved_seq <= rig.twin.last_seq and moving_times(rig.record(t1))
        ),
    )
    assert s.until_met, rig.logs()
    assert not rig.events_since(since, "STALE_COMMAND")
    assert max(st.approved_seq for st in rig.states_since(n0)) <= rig.twin.last_seq  # never the forged seq

    def refused():
        forge()
        return any("session other than the one armed" in e.text for e in rig.events_since(since, "REJECTED_COMMAND"))

    wait_until(refused, T, "the forged session refused", poll_s=0.05, context=rig.logs)


# ----------------------------------------------------------------------------- who may operate


@retried_on_stall
def test_operator_commands_from_another_identity_stale_future_or_replayed_are_refused_and_do_nothing(rig):
    key = rig.key_file.key

    def refused(record: bytes, text: str) -> None:
        """Publish ``record`` (again every 50 ms: reports are rate-limited) until a REJECTED_OPERATOR names ``text``."""
        n = rig.n_events()

        def reported():
            rig.publish_operator(record)
            return any(text in e.text for e in rig.events_since(n, "REJECTED_OPERATOR"))

        wait_until(reported, T, f"REJECTED_OPERATOR naming {text!r}", poll_s=0.05, context=rig.logs)

    q0 = rig.ready()
    rig.stream(0.1, lambda t: q0)
    since = rig.n_events()
    for _ in range(3):  # the replay must be tried while the record is still fresh (<= 1 s): retried on a slow machine
        resume = rig.operator_record(OperatorOp.RESUME_MOTION)
        assert rig.operator(OperatorOp.RESUME_MOTION, resume).kind == "OPERATOR_RESUME_MOTION"
        assert rig.operator(OperatorOp.STOP).kind == "OPERATOR_STOP"
        rig.wait(lambda: not rig.state().flags & RobotFlags.ARMED, "the driver halted")
        rig.wait_at_rest()
        since = rig.n_events()
        if time.monotonic_ns() - wire.decode(resume, key).t_mono_ns < 500_000_000:
            refused(resume, "not newer than")  # accepted once, before the STOP: the same bytes again
            break
    else:
        pytest.fail("the machine is too slow to replay an operator command within its 1 s lifetime")
    now = time.monotonic_ns()
    refused(
        Encoder("operator-console", key).encode(OperatorCommand(int(OperatorOp.RESUME_MOTION), "console")),
        "may not publish here",
    )
    refused(rig.operator_record(OperatorOp.RESUME_MOTION, t_mono_ns=now - 1_500_000_000), "old (limit")
    refused(rig.operator_record(OperatorOp.RESUME_MOTION, t_mono_ns=now + 60_000_000_000), "in the future")
    refused(
        Encoder(OPERATOR, AuthKey.generate()).encode(OperatorCommand(int(OperatorOp.RESUME_MOTION), "x")),
        "does not verify",
    )
    assert not [e for e in rig.events_since(since) if e.kind.startswith("OPERATOR_")]
    t0 = time.monotonic()
    rig.stream(0.2, ramp(q0, 0.2))
    assert not moving_times(rig.record(t0))
    st = rig.state()
    assert st.flags & RobotFlags.PAUSED and not st.flags & RobotFlags.ARMED
    q1 = rig.ready()  # the operator's own fresh command still works
    rig.assert_follows(ramp(q1, 0.2))


@retried_on_stall
def test_operator_command_rejections_are_rate_limited(rig):
    key = rig.key_file.key
    rig.ready()
    since = rig.n_events()
    console = Encoder("operator-console", key)
    stop = OperatorCommand(int(OperatorOp.STOP), "console")
    n = 2000
    t0 = time.monotonic()
    for i in range(n):
        rig.publish_operator(console.encode(stop))
        if i % 8 == 7:
            time.sleep(0.002)  # the flood's pace: 8 records every 2 ms, leaving the driver CPU to work through them
    rig.wait_event("REJECTED_OPERATOR", since)
    assert rig.operator(OperatorOp.HOME).kind == "OPERATOR_HOME"  # the operator's own commands still come through
    timed = rig.timed_events_since(since, "REJECTED_OPERATOR")
    span = timed[-1][0] - timed[0][0]
    assert len(timed) <= 2 + span / THROTTLE_S and len(timed) <= 12, (len(timed), span, time.monotonic() - t0)
    assert sum(e.code for _, e in timed) <= n
    st = rig.state()
    assert st.flags & RobotFlags.ARMED and not rig.events_since(since, "STOPPED_BY_OPERATOR")


# ----------------------------------------------------------------------------- starts and restarts


@retried_on_stall
def test_neither_a_started_nor_a_restarted_driver_moves_the_arm_until_the_operator_resumes(tmp_path, key_file):
    rig = Rig(tmp_path, key_file)
    streamer = None
    try:
        q0 = rig.state().q
        since = rig.n_events()
        t0 = time.monotonic()
        streamer = Streamer(rig, ramp(q0, 0.1), rig.twin)  # the twin approves from before the driver is armed
        rig.wait(lambda: time.monotonic() > t0 + 0.3, "0.3 s of approvals")
        assert not moving_times(rig.record(t0))
        assert rig.wait_event("REJECTED_COMMAND", since, where=lambda e: "NOT_ARMED" in e.text)
        assert not rig.state().flags & (RobotFlags.ARMED | RobotFlags.MOTION_ENABLED)
        assert rig.operator(OperatorOp.RESUME_MOTION).kind == "OPERATOR_RESUME_MOTION"
        rig.wait(lambda: rig.state().flags & RobotFlags.MOTION_ENABLED, "driver tracking")
        rig.wait(lambda: moving_times(rig.record(time.monotonic() - 0.03)), "the arm following the approvals")
        # the driver crashes while the arm moves
        t_kill = time.monotonic()
        rig.driver.kill()
        rig.wait(lambda: not moving_times(rig.record(time.monotonic() - 0.1)), "the arm at rest without its driver")
        assert max(moving_times(rig.record(t_kill)), default=t_kill) - t_kill < 0.1
        # a new driver against the same robot, the twin still approving
        since = rig.n_events()
        rig.start_driver()
        t_restart = time.monotonic()
        assert rig.wait_event("REJECTED_COMMAND", since, where=lambda e: "NOT_ARMED" in e.text)
        rig.wait(lambda: time.monotonic() > t_restart + 0.5, "0.5 s of approvals to the restarted driver")
        assert not moving_times(rig.record(t_restart))
        st = rig.state()
        assert st.flags & RobotFlags.PAUSED and not st.flags & (RobotFlags.ARMED | RobotFlags.MOTION_ENABLED)
        assert not [e for e in rig.events_since(since) if e.kind.startswith("OPERATOR_")]
        t1 = time.monotonic()
        assert rig.operator(OperatorOp.RESUME_MOTION).kind == "OPERATOR_RESUME_MOTION"
        rig.wait(lambda: moving_times(rig.record(t1)), "the arm following the approvals again")
    finally:
        if streamer is not None:
            streamer.stop()
        rig.close()


@retried_on_stall
def test_the_operators_resume_never_runs_motion_left_queued_in_the_robot(tmp_path, key_file):
    rig = Rig(tmp_path, key_file, start_driver=False)
    try:
        # a previous controller (a driver that died) leaves a velocity command queued in the paused robot
        previous = RawRobotClient(rig.robot_port)
        previous.send("ActivateRobot")
        previous.read_until("[2000]")
        previous.send("Home")
        previous.read_until("[2002]")
        previous.send("PauseMotion")
        previous.read_until("[2042]")
        previous.send("MoveJointsVel(60,0,0,0,0,0)")
        previous.send("GetStatusRobot")  # answered after the queued command was taken
        previous.read_until("[2007]")
        previous.close()
        rig.start_driver()
        t0 = time.monotonic()
        assert rig.operator(OperatorOp.RESUME_MOTION).kind == "OPERATOR_RESUME_MOTION"
        rig.wait(
            lambda: (f := rig.state().flags) & RobotFlags.ARMED and not f & RobotFlags.PAUSED,
            "robot resumed, driver armed",
        )
        rig.wait(lambda: time.monotonic() > t0 + 0.3, "0.3 s after the resume")
        assert not moving_times(rig.record(t0)), "the resume ran a command nobody approved"
        rig.assert_follows(ramp(rig.state().q, 0.1))
    finally:
        rig.close()


@retried_on_stall
def test_the_driver_runs_end_to_end_in_firmware_simulation(tmp_path, key_file):
    rig = Rig(tmp_path, key_file, sim=True)
    try:
        assert rig.state().flags & RobotFlags.SIM_MODE
        q0 = rig.ready()
        rig.assert_follows(ramp(q0, 0.1))
        assert rig.state().flags & RobotFlags.SIM_MODE
    finally:
        rig.close()


# ----------------------------------------------------------------------------- refusals at start


# mecademicpy's connect loop (tools.socket_connect_loop) opens a new socket for every refused retry and
# closes only the last one: the others are collected unclosed, in this test only (nothing else is refused)
@pytest.mark.filterwarnings("ignore:Exception ignored in. <socket.socket:pytest.PytestUnraisableExceptionWarning")
def test_the_driver_fails_closed_when_no_robot_answers(tcp_port):
    from drivers.bus import LocalBus
    from drivers.meca500.driver import DriverConfig, Meca500Driver, RobotSetupError

    driver = Meca500Driver(DriverConfig(f"127.0.0.1:{tcp_port}", key=AuthKey.generate()), LocalBus())
    with pytest.raises(RobotSetupError, match=f"127.0.0.1:{tcp_port}"):
        driver.start()


def test_the_driver_node_refuses_a_robot_address_that_is_not_an_ip(spawn_node, key_file):
    node = spawn_node(CLI + ["meca500-driver", "--robot", "localhost:10000", *key_file.args], name="bad-driver")
    assert node.proc.wait(timeout=T) == 2
    assert "not an IP literal" in node.log()


def test_the_driver_node_refuses_to_run_without_a_deployment_key(spawn_node, tcp_port):
    node = spawn_node(
        CLI + ["meca500-driver", "--robot", f"127.0.0.1:{tcp_port}"], name="keyless-driver", env={"PCNL_KEY_FILE": ""}
    )
    assert node.proc.wait(timeout=T) == 2
    assert "no deployment key" in node.log()


class _StallingRig:
    """A stand-in rig whose driver reports MONITORING_STALE once."""

    def __init__(self) -> None:
        self.events: list[str] = []

    def n_events(self) -> int:
        return len(self.events)

    def events_since(self, since: int, kind: str | None = None) -> list[str]:
        return [e for e in self.events[since:] if kind is None or e == kind]


def test_a_run_spoilt_by_a_frozen_process_is_run_again_with_a_warning_not_an_error():
    rig = _StallingRig()
    _RIGS.append(rig)
    runs = []

    @retried_on_stall
    def claim():
        runs.append(1)
        if len(runs) == 1:
            rig.events.append("MONITORING_STALE")
            raise AssertionError("spoilt by the stall")
        return "held"

    try:
        # under the suite's own warning filters (warnings are errors but for StallRerun, shown in the summary)
        assert claim() == "held"
    finally:
        _RIGS.remove(rig)
    assert len(runs) == 2
