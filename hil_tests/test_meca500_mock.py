"""The official mecademicpy client drives the mock Meca500 exactly as it drives a robot.

Every test connects a real ``mecademicpy.robot.Robot`` to an in-process :class:`MockMeca500`
on 127.0.0.1 (a fresh mock per test: robot state persists across connections, as on a robot).
Every wait has a timeout.
"""

from __future__ import annotations

import math
import socket
import time

import mecademicpy.robot as mdr
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mecademicpy.robot_classes import MecademicException

from drivers.meca500.mock import MockMeca500
from hil_tests.conftest import wait_until as _wait_until
from ik.params import DEFAULT_LIMITS, JOINT_ACCEL_LIMITS_RAD_S2, JOINT_SPEED_LIMITS_RAD_S

pytestmark = pytest.mark.hil

T = 5.0  # seconds: the timeout of every wait in this module


def wait_until(predicate, timeout_s: float = T, what: str = "condition"):
    return _wait_until(predicate, timeout_s, what)


def steady(read, window_s: float = 0.03):
    """A predicate for :func:`wait_until`: the value ``read()`` returns once it has stayed the same for
    ``window_s`` (frames already in flight have arrived and nothing newer follows), else None."""
    since: dict = {}

    def settled():
        value, now = read(), time.monotonic()
        if since.get("value") != value:
            since.update(value=value, t=now)
            return None
        return value if now - since["t"] >= window_s else None

    return settled


@pytest.fixture
def mock():
    m = MockMeca500(monitoring_interval_s=0.005).start()
    yield m
    m.stop()


@pytest.fixture
def connect(mock):
    robots: list[mdr.Robot] = []

    def _connect(**kw) -> mdr.Robot:
        r = mdr.Robot()
        kw.setdefault("disconnect_on_exception", False)
        r.Connect(mock.address, timeout=2.0, **kw)
        robots.append(r)
        return r

    yield _connect
    for r in robots:
        try:
            r.Disconnect()
        except Exception:  # broad on purpose: already disconnected
            pass


@pytest.fixture
def ready(connect):
    """A connected, activated and homed robot."""
    r = connect()
    r.ActivateRobot()
    r.WaitActivated(timeout=T)
    r.Home()
    r.WaitHomed(timeout=T)
    return r


def test_client_connects_and_reads_the_advertised_identity(connect):
    r = connect()
    info = r.GetRobotInfo()
    assert info.model == "Meca500" and info.version.major == 10 and info.version.minor == 3
    assert r.IsConnected()
    st_ = r.GetStatusRobot(synchronous_update=True, timeout=T)
    assert not st_.activation_state and not st_.error_status


def test_activate_and_home_complete_through_status_pushes(ready):
    s = ready.GetStatusRobot(synchronous_update=True, timeout=T)
    assert s.activation_state and s.homing_state and not s.pause_motion_status


def test_move_joints_then_wait_idle_reaches_the_target(ready, mock):
    ready.SetJointVel(100)
    ready.MoveJoints(10.0, -20.0, 30.0, 0.0, 20.0, 45.0)
    ready.WaitIdle(timeout=T)
    got = ready.GetRtTargetJointPos(synchronous_update=True, timeout=T)
    assert got == pytest.approx([10.0, -20.0, 30.0, 0.0, 20.0, 45.0], abs=1e-6)
    assert mock.joints_deg() == pytest.approx(got, abs=1e-6)


def test_a_checkpoint_is_reached_only_after_the_moves_before_it(ready, mock):
    ready.SetJointVel(50)
    ready.MoveJoints(30.0, 0, 0, 0, 0, 0)
    cp = ready.SetCheckpoint(7)
    ready.MoveJoints(0, 0, 0, 0, 0, 0)
    cp.wait(timeout=T)
    assert mock.joints_deg()[0] == pytest.approx(30.0, abs=0.5)  # at the first target, not yet back
    ready.WaitIdle(timeout=T)
    assert mock.joints_deg()[0] == pytest.approx(0.0, abs=1e-6)


def test_motion_respects_the_joint_speed_limit(ready, mock):
    ready.SetJointVel(100)
    ready.MoveJoints(90.0, 0, 0, 0, 0, 0)
    ready.WaitIdle(timeout=T)
    peak = max(abs(qd[0]) for _, _, qd in mock.motion_record())
    assert 0.5 * JOINT_SPEED_LIMITS_RAD_S[0] < peak <= JOINT_SPEED_LIMITS_RAD_S[0] * (1 + 1e-9)


def test_velocity_mode_moves_while_refreshed_and_stops_by_its_timeout(ready, mock):
    ready.SetVelTimeout(0.05)
    for _ in range(30):
        ready.MoveJointsVel(20.0, 0, 0, 0, 0, 0)
        time.sleep(0.01)  # the command stream's pace: refreshed at 100 Hz for 0.3 s
    ready.WaitIdle(timeout=T)  # eob only comes once the timeout stopped the joints
    assert mock.joints_deg()[0] > 3.0  # about 20 deg/s for 0.3 s
    t_last_cmd = max(t for t, line in mock.received if line.startswith("MoveJointsVel"))
    moving = [t for t, _, qd in mock.motion_record() if any(qd)]
    # the robot's own bound: the velocity timeout, then the deceleration at the accel limit
    decel_s = math.radians(20.0) / JOINT_ACCEL_LIMITS_RAD_S2[0]
    assert t_last_cmd + 0.05 <= moving[-1] <= t_last_cmd + 0.05 + decel_s + 0.005


def test_joint_limit_violation_raises_in_the_client_and_reset_error_clears_it(ready):
    ready.MoveJoints(0, 120.0, 0, 0, 0, 0)  # J2 upper limit is 90 deg
    with pytest.raises(mdr.InterruptException):
        ready.WaitIdle(timeout=T)
    s = ready.GetStatusRobot(synchronous_update=True, timeout=T)
    assert s.error_status and s.pause_motion_status
    ready.MoveJoints(1.0, 0, 0, 0, 0, 0)  # refused with 1011 while in error
    with pytest.raises(mdr.InterruptException):
        ready.WaitIdle(timeout=T)
    ready.ResetError()
    ready.WaitErrorReset(timeout=T)
    ready.ResumeMotion()
    ready.WaitMotionResumed(timeout=T)
    ready.MoveJoints(1.0, 0, 0, 0, 0, 0)
    ready.WaitIdle(timeout=T)
    assert ready.GetRtTargetJointPos(synchronous_update=True, timeout=T)[0] == pytest.approx(1.0, abs=1e-6)


def test_an_injected_motion_error_puts_the_client_in_error(ready, mock):
    ready.MoveJoints(60.0, 0, 0, 0, 0, 0)
    wait_until(lambda: mock.joints_deg()[0] > 0.5, what="the move under way")
    mock.inject_motion_error(3005)
    with pytest.raises(mdr.InterruptException):
        ready.WaitIdle(timeout=T)
    assert ready.GetStatusRobot(synchronous_update=True, timeout=T).error_status
    q = mock.joints_deg()[0]
    time.sleep(0.05)  # a time window: a joint still moving would move within it
    assert mock.joints_deg()[0] == q  # hard stop: nothing moves in error


def test_clear_motion_discards_pending_checkpoints_without_hanging(ready):
    ready.SetJointVel(5)
    ready.MoveJoints(100.0, 0, 0, 0, 0, 0)
    cp = ready.SetCheckpoint(42)
    ready.ClearMotion()
    with pytest.raises(mdr.InterruptException, match="discarded"):
        cp.wait(timeout=T)
    ready.WaitMotionCleared(timeout=T)
    assert ready.GetStatusRobot(synchronous_update=True, timeout=T).pause_motion_status


def test_move_pose_and_move_lin_reach_the_requested_pose(ready):
    ready.SetJointVel(100)
    ready.MovePose(200.0, 0.0, 300.0, 0.0, 90.0, 0.0)
    ready.WaitIdle(timeout=T)
    assert ready.GetRtTargetCartPos(synchronous_update=True, timeout=T) == pytest.approx(
        [200, 0, 300, 0, 90, 0], abs=1e-2
    )
    ready.MoveLin(200.0, 40.0, 260.0, 0.0, 90.0, 0.0)
    ready.WaitIdle(timeout=T)
    assert ready.GetRtTargetCartPos(synchronous_update=True, timeout=T)[:3] == pytest.approx([200, 40, 260], abs=1e-2)


def test_an_unreachable_pose_is_an_error(ready):
    ready.MovePose(2000.0, 0.0, 300.0, 0.0, 90.0, 0.0)
    with pytest.raises(mdr.InterruptException):
        ready.WaitIdle(timeout=T)
    assert ready.GetStatusRobot(synchronous_update=True, timeout=T).error_status


def test_sim_mode_is_reported_and_motion_still_runs(connect, mock):
    r = connect()
    r.ActivateSim()
    r.WaitSimActivated(timeout=T)
    r.ActivateRobot()
    r.WaitActivated(timeout=T)
    r.Home()
    r.WaitHomed(timeout=T)
    assert r.GetStatusRobot(synchronous_update=True, timeout=T).simulation_mode
    r.MoveJoints(5.0, 0, 0, 0, 0, 0)
    r.WaitIdle(timeout=T)
    assert mock.joints_deg()[0] == pytest.approx(5.0, abs=1e-6)


def test_the_joint_limits_the_client_reads_are_the_ik_params_limits(connect):
    r = connect()
    for i in range(6):
        lo, hi = r.GetModelJointLimits(i + 1)
        assert lo == pytest.approx(math.degrees(DEFAULT_LIMITS.lower[i]), abs=1e-5)
        assert hi == pytest.approx(math.degrees(DEFAULT_LIMITS.upper[i]), abs=1e-5)


def test_reconnect_after_a_sudden_disconnect_finds_the_robot_state(ready, connect, mock):
    ready.MoveJoints(3.0, 0, 0, 0, 0, 0)
    ready.WaitIdle(timeout=T)
    mock.drop_connection()
    wait_until(lambda: not ready.IsConnected(), what="client noticing the disconnect")
    r2 = connect()
    s = r2.GetStatusRobot(synchronous_update=True, timeout=T)
    assert s.activation_state and s.homing_state
    assert r2.GetRtTargetJointPos(synchronous_update=True, timeout=T)[0] == pytest.approx(3.0, abs=1e-6)
    assert mock.connections == 2


def test_a_second_connection_is_refused_while_one_is_held(ready, mock):
    other = mdr.Robot()
    try:
        with pytest.raises(MecademicException):
            other.Connect(mock.address, timeout=2.0, disconnect_on_exception=False)
    finally:
        other.Disconnect()
    assert ready.IsConnected()


def test_reply_latency_makes_a_short_client_timeout_expire(ready, mock):
    assert ready.GetJointVel(timeout=1.0) > 0
    mock.faults.reply_latency_s = 0.4
    with pytest.raises(MecademicException):
        ready.GetStatusRobot(synchronous_update=True, timeout=0.1)
    mock.faults.reply_latency_s = 0.0


def test_frozen_monitoring_stops_the_client_timestamps_and_on_resumes_them(ready, mock):
    def ts():
        return ready.GetRtTargetJointPos(include_timestamp=True, synchronous_update=False).timestamp

    wait_until(lambda: ts() > 0, what="first cyclic data")
    mock.faults.monitoring = "freeze"
    frozen = wait_until(steady(ts), what="the client timestamp settled")
    time.sleep(0.05)  # a time window of ten monitoring intervals: an advancing stream would advance within it
    assert ts() == frozen
    mock.faults.monitoring = "on"
    wait_until(lambda: ts() > frozen, what="timestamps advancing again")


def test_dropped_monitoring_stops_cyclic_data(ready, mock):
    def ts():
        return ready.GetRtTargetJointPos(include_timestamp=True, synchronous_update=False).timestamp

    wait_until(lambda: ts() > 0, what="first cyclic data")
    mock.faults.monitoring = "drop"
    last = wait_until(steady(ts), what="the client timestamp settled")
    time.sleep(0.05)  # a time window of ten monitoring intervals: a live stream would advance within it
    assert ts() == last


# ----------------------------------------------------------------------------- malformed input


class RawClient:
    """A bare socket speaking NUL-framed text, to send what mecademicpy never would."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=T)
        self.buf = b""
        assert self.read().startswith("[3000][Connected to Meca500")

    def send(self, raw: bytes) -> None:
        self.sock.sendall(raw + b"\0")

    def read(self) -> str:
        deadline = time.monotonic() + T
        while b"\0" not in self.buf:
            if time.monotonic() > deadline:
                raise TimeoutError("no reply from the mock")
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("mock closed the connection")
            self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return msg.decode("ascii")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw(mock):
    c = RawClient(mock.port)
    yield c
    c.close()


@pytest.mark.parametrize(
    "line, code",
    [
        (b"MoveJoints(\xff\xfe)", "1001"),
        (b"Fly(1,2,3)", "1001"),
        (b"__init__", "1001"),
        (b"MoveJoints(1,2,3)", "1003"),
        (b"MoveJoints(nan,0,0,0,0,0)", "1003"),
        (b"SetJointVel(inf)", "1003"),
        (b"SetJointVel(fast)", "1003"),
        (b"SetJointVel(500)", "1003"),
        (b"MoveJoints(1,2", "1002"),
        (b"GetStatusRobot)", "1002"),
    ],
)
def test_malformed_commands_get_the_robot_error_reply_and_the_server_lives_on(raw, line, code):
    raw.send(line)
    assert raw.read().startswith(f"[{code}][")
    raw.send(b"GetStatusRobot")
    assert raw.read() == "[2007][0,0,0,0,0,1,1]"


def test_motion_before_activation_is_refused_as_not_activated(raw):
    raw.send(b"MoveJoints(0,0,0,0,0,0)")
    assert raw.read().startswith("[1005][")
    raw.send(b"SetCheckpoint(9)")
    assert raw.read().startswith("[1005][") and raw.read() == "[3040][9]"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(min_size=1, max_size=60).filter(lambda b: b"\0" not in b and b"\n" not in b))
def test_random_bytes_never_crash_the_server(raw, junk):
    raw.send(junk)
    raw.send(b"SyncCmdQueue(77)")
    # whatever the junk produced (an error reply or nothing), the sync reply still comes, in order
    for _ in range(5):
        msg = raw.read()
        if msg == "[2097][77]":
            break
        assert msg.startswith("[1")  # only error replies before it
    else:
        pytest.fail("no SyncCmdQueue reply after junk input")


def test_refuse_connections_fault_turns_every_client_away(mock):
    mock.faults.refuse_connections = True
    r = mdr.Robot()
    try:
        with pytest.raises(MecademicException):
            r.Connect(mock.address, timeout=2.0, disconnect_on_exception=False)
    finally:
        r.Disconnect()
    assert mock.connections == 0


def test_the_fault_server_rejects_requests_it_does_not_know(mock):
    from drivers.meca500.mock import FaultServer, fault_request

    srv = FaultServer(mock, 0)
    try:
        assert fault_request(srv.port, "explode now") == {"ok": False, "error": "unknown fault request 'explode now'"}
        assert not fault_request(srv.port, "latency soon")["ok"]
        assert fault_request(srv.port, "latency 0.01")["ok"] is True
        assert mock.faults.reply_latency_s == 0.01
    finally:
        srv.close()


def test_clear_motion_of_a_move_already_under_way_still_reaches_end_of_block(ready):
    """The race seen once in CI: the motion had started before ClearMotion arrived."""
    ready.SetJointVel(5)
    ready.MoveJoints(100.0, 0, 0, 0, 0, 0)
    wait_until(
        lambda: abs(ready.GetRtTargetJointPos(synchronous_update=True, timeout=T)[0]) > 0.05, what="the move under way"
    )
    cp = ready.SetCheckpoint(43)
    ready.ClearMotion()
    with pytest.raises(mdr.InterruptException, match="discarded"):
        cp.wait(timeout=T)
    ready.WaitMotionCleared(timeout=T)
    ready.ResumeMotion()
    ready.MoveJoints(0, 0, 0, 0, 0, 0)
    ready.WaitIdle(timeout=30)


# ----------------------------------------------------------------------------- activate and home back to back


def test_vendor_activate_and_home_without_waiting_between_ends_activated_and_homed(connect):
    """``Robot.ActivateAndHome()`` sends Home right after ActivateRobot; the robot queues it."""
    r = connect()
    r.ActivateAndHome()
    r.WaitHomed(timeout=T)
    s = r.GetStatusRobot(synchronous_update=True, timeout=T)
    assert s.activation_state and s.homing_state and not s.error_status


def test_home_sent_during_activation_answers_activated_then_homed_in_that_order(raw):
    raw.send(b"SetCtrlPortMonitoring(1)")
    raw.send(b"ActivateRobot")
    raw.send(b"Home")
    events: list[str] = []
    deadline = time.monotonic() + T
    while len(events) < 6:  # every reply and push up to the hs=1 push, none of them an error
        assert time.monotonic() < deadline, f"not all replies within {T} s; saw {events}"
        msg = raw.read()
        if not msg.startswith("[22"):  # skip the cyclic monitoring stream
            events.append(msg)
    assert events == [
        "[2096][1]",
        "[2007][0,0,0,0,0,1,1]",
        "[2000][Motors activated.]",
        "[2007][1,0,0,0,0,1,1]",
        "[2002][Homing done.]",
        "[2007][1,1,0,0,0,1,1]",
    ]


def test_home_before_any_activate_robot_is_still_refused_as_not_activated(raw):
    raw.send(b"Home")
    assert raw.read().startswith("[1005][")
