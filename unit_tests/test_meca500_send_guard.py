"""A velocity command whose approval ran out while it waited in mecademicpy's transmit queue is not sent,
nor one whose approval ran out between the guard's check and the write.

The vendor's client is driven against the mock Meca500 in this process. A frozen driver is
simulated deterministically with the guard's injected clock: the deadline is registered, the clock
is moved past it (as if the process had been stopped between the driver's own expiry check and the
client's transmit thread), and only then the command is handed to mecademicpy. A freeze after the
guard's check is simulated by a stall injected right after it, on a real clock.
"""

from __future__ import annotations

import os
import shutil
import socket
import sysconfig
import time

import mecademicpy.robot as mdr
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mecademicpy.tools import args_to_string

from drivers.meca500 import send_guard
from drivers.meca500.mock import MockMeca500
from drivers.meca500.send_guard import GuardedSocket, MotionSendGuard, _velocities, guarded_robot_class

T = 5.0


class FakeClock:
    def __init__(self) -> None:
        self.now_ns = 1_000_000_000

    def __call__(self) -> int:
        return self.now_ns


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def guard(clock) -> MotionSendGuard:
    return MotionSendGuard(clock_ns=clock)


@pytest.fixture
def mock():
    m = MockMeca500(monitoring_interval_s=0.005).start()
    yield m
    m.stop()


@pytest.fixture
def robot(mock, guard):
    r = guarded_robot_class(guard)()
    r.Connect(mock.address, timeout=T, disconnect_on_exception=False)
    r.ActivateRobot()
    r.WaitActivated(timeout=T)
    r.Home()
    r.WaitHomed(timeout=T)
    yield r
    r.Disconnect()


def sent_motion(mock) -> list[str]:
    return [line for _, line in mock.received if line.startswith("MoveJointsVel")]


def flush(robot) -> None:
    """Every command handed to mecademicpy before this has been written (or dropped): the transmit
    queue is FIFO and this request's answer comes back only after it was written."""
    robot.GetStatusRobot(synchronous_update=True, timeout=T)


def test_the_vendor_client_writes_its_command_socket_through_the_guard(robot):
    assert isinstance(robot._command_socket, GuardedSocket)


def test_a_velocity_command_whose_approval_expired_in_the_transmit_queue_is_not_sent(robot, mock, guard, clock):
    guard.expect(clock.now_ns + 10_000_000)
    clock.now_ns += 20_000_000  # frozen for 20 ms after the driver's own check
    robot.MoveJointsVel(20.0, 0, 0, 0, 0, 0)
    flush(robot)
    assert sent_motion(mock) == []
    assert guard.dropped_expired == 1


def test_a_velocity_command_within_its_approval_is_sent(robot, mock, guard, clock):
    guard.expect(clock.now_ns + 10 * 10**9)  # the write checks the real clock too: 10 s of it
    robot.MoveJointsVel(20.0, 0, 0, 0, 0, 0)
    flush(robot)
    assert len(sent_motion(mock)) == 1
    assert guard.dropped == 0


def test_a_stop_is_sent_however_late(robot, mock, guard, clock):
    guard.expect(None)
    clock.now_ns += 10**12
    robot.MoveJointsVel(0, 0, 0, 0, 0, 0)
    flush(robot)
    assert len(sent_motion(mock)) == 1


def test_a_velocity_command_the_driver_did_not_register_is_not_sent(robot, mock, guard):
    robot.MoveJointsVel(5.0, 0, 0, 0, 0, 0)
    flush(robot)
    assert sent_motion(mock) == []
    assert guard.dropped_unregistered == 1


def test_deadlines_pair_with_commands_in_order(guard, clock):
    now = clock.now_ns
    guard.expect(now - 1)  # expired
    guard.expect(None)  # a stop
    guard.expect(now + 10**9)  # valid
    assert not guard.clearance(b"MoveJointsVel(1,0,0,0,0,0)\0").send
    assert guard.clearance(b"MoveJointsVel(0,0,0,0,0,0)\0").send
    assert guard.clearance(b"MoveJointsVel(1,0,0,0,0,0)\0").send
    assert not guard.clearance(b"MoveJointsVel(1,0,0,0,0,0)\0").send  # nothing registered any more


def test_a_stop_registered_as_a_stop_cannot_carry_a_motion(guard):
    guard.expect(None)
    assert not guard.clearance(b"MoveJointsVel(1,0,0,0,0,0)\0").send


def test_other_commands_pass_untouched(guard):
    for line in (b"ActivateRobot\0", b"ResumeMotion\0", b"SetVelTimeout(0.05)\0", b"\0"):
        assert guard.clearance(line).send
    assert guard.dropped == 0


def test_reset_forgets_the_deadlines_of_a_closed_connection(guard, clock):
    guard.expect(clock.now_ns + 10**9)
    guard.reset()
    assert not guard.clearance(b"MoveJointsVel(1,0,0,0,0,0)\0").send


@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), min_size=6, max_size=6))
def test_the_guard_reads_velocities_as_mecademicpy_formats_them(values):
    data = f"MoveJointsVel({args_to_string(values)})\0".encode("ascii")
    parsed = _velocities(data)
    assert parsed is not None and len(parsed) == 6
    assert all((p == 0.0) == (v == 0.0) for p, v in zip(parsed, values, strict=True))


def test_unreadable_arguments_count_as_motion(guard, clock):
    guard.expect(clock.now_ns - 1)
    assert not guard.clearance(b"MoveJointsVel(x,0,0,0,0,0)\0").send


def test_the_guarded_class_is_the_vendor_robot():
    assert issubclass(guarded_robot_class(MotionSendGuard()), mdr.Robot)


# ---------------------------------------------------------------- the write's own check


MOTION = b"MoveJointsVel(1,0,0,0,0,0)\0"


@pytest.fixture
def socket_pair():
    a, b = socket.socketpair()
    b.setblocking(False)
    yield a, b
    a.close()
    b.close()


def received(sock) -> bytes:
    try:
        return sock.recv(1 << 16)
    except BlockingIOError:
        return b""


@pytest.fixture
def compiled():
    """The C call (drivers/meca500/_sendguard.c); it must be built wherever a C compiler exists."""
    if not send_guard.COMPILED:
        cc = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()
        if cc and shutil.which(cc[0]):
            pytest.fail("drivers.meca500._sendguard is not built although a C compiler exists")
        pytest.skip("no C compiler: only the Python fallback exists here")
    return "compiled"


@pytest.fixture(params=["compiled", "python"])
def write_path(request, monkeypatch):
    """Each implementation of the write's check in turn: the C call, and the Python fallback."""
    if request.param == "compiled":
        return request.getfixturevalue("compiled")
    monkeypatch.setattr(send_guard, "_sendguard", None)
    return request.param


def test_a_stall_between_the_guards_check_and_the_write_sends_nothing(socket_pair, write_path, monkeypatch):
    """The process frozen after the guard cleared the command (its deadline 5 ms away) and before the
    bytes reached the kernel: the write checks the deadline again and sends nothing."""
    a, b = socket_pair
    guard = MotionSendGuard()  # the real clock
    cleared = guard.clearance

    def cleared_then_frozen(data: bytes):
        c = cleared(data)
        time.sleep(0.02)  # the injected freeze (not a wait): 20 ms, past the deadline
        return c

    monkeypatch.setattr(guard, "clearance", cleared_then_frozen)
    guard.expect(time.monotonic_ns() + 5_000_000)
    GuardedSocket(a, guard).sendall(MOTION)
    assert received(b) == b""
    assert guard.expired_at_write == 1 and guard.dropped_expired == 1 and guard.sent == 0


def test_a_command_cleared_in_time_is_written_once_and_whole(socket_pair, write_path):
    a, b = socket_pair
    guard = MotionSendGuard()
    guard.expect(time.monotonic_ns() + 10 * 10**9)
    GuardedSocket(a, guard).sendall(MOTION)
    assert received(b) == MOTION
    assert guard.sent == 1 and guard.dropped == 0


def test_a_full_socket_buffer_waits_for_room_only_until_the_deadline(socket_pair, compiled):
    """The robot not reading (its buffer full): the command waits for room, and once its deadline has
    passed it is not written at all (the wait ends at the deadline; it never blocks for good)."""
    a, b = socket_pair
    a.setblocking(False)
    while True:  # fill the kernel's buffers
        try:
            a.send(b"x" * 4096)
        except BlockingIOError:
            break
    a.settimeout(2.0)  # a plain sendall would wait for room up to this (a failure, not a hang)
    guard = MotionSendGuard()
    guard.expect(time.monotonic_ns() + 30_000_000)
    GuardedSocket(a, guard).sendall(MOTION)
    assert guard.expired_at_write == 1 and guard.sent == 0
    drained = b""
    while chunk := received(b):
        drained += chunk
    assert MOTION not in drained and set(drained) == {ord("x")}


def test_the_compiled_write_refuses_a_passed_deadline_and_names_a_bad_descriptor(socket_pair, compiled):
    from drivers.meca500 import _sendguard

    a, b = socket_pair
    now = time.monotonic_ns()
    assert _sendguard.send_before(a.fileno(), MOTION, now - 1) == _sendguard.EXPIRED
    assert received(b) == b""
    assert _sendguard.send_before(a.fileno(), MOTION, now + 10 * 10**9) == len(MOTION)
    assert received(b) == MOTION
    with pytest.raises(OSError):
        _sendguard.send_before(-1, MOTION, now + 10 * 10**9)
