"""A velocity command whose approval ran out while it waited in mecademicpy's transmit queue is not sent.

The vendor's client is driven against the mock Meca500 in this process. A frozen driver is
simulated deterministically with the guard's injected clock: the deadline is registered, the clock
is moved past it (as if the process had been stopped between the driver's own expiry check and the
client's transmit thread), and only then the command is handed to mecademicpy.
"""

from __future__ import annotations

import mecademicpy.robot as mdr
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mecademicpy.tools import args_to_string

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
    guard.expect(clock.now_ns + 10_000_000)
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
    assert not guard.admit(b"MoveJointsVel(1,0,0,0,0,0)\0")
    assert guard.admit(b"MoveJointsVel(0,0,0,0,0,0)\0")
    assert guard.admit(b"MoveJointsVel(1,0,0,0,0,0)\0")
    assert not guard.admit(b"MoveJointsVel(1,0,0,0,0,0)\0")  # nothing registered any more


def test_a_stop_registered_as_a_stop_cannot_carry_a_motion(guard):
    guard.expect(None)
    assert not guard.admit(b"MoveJointsVel(1,0,0,0,0,0)\0")


def test_other_commands_pass_untouched(guard):
    for line in (b"ActivateRobot\0", b"ResumeMotion\0", b"SetVelTimeout(0.05)\0", b"\0"):
        assert guard.admit(line)
    assert guard.dropped == 0


def test_reset_forgets_the_deadlines_of_a_closed_connection(guard, clock):
    guard.expect(clock.now_ns + 10**9)
    guard.reset()
    assert not guard.admit(b"MoveJointsVel(1,0,0,0,0,0)\0")


@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), min_size=6, max_size=6))
def test_the_guard_reads_velocities_as_mecademicpy_formats_them(values):
    data = f"MoveJointsVel({args_to_string(values)})\0".encode("ascii")
    parsed = _velocities(data)
    assert parsed is not None and len(parsed) == 6
    assert all((p == 0.0) == (v == 0.0) for p, v in zip(parsed, values, strict=True))


def test_unreadable_arguments_count_as_motion(guard, clock):
    guard.expect(clock.now_ns - 1)
    assert not guard.admit(b"MoveJointsVel(x,0,0,0,0,0)\0")


def test_the_guarded_class_is_the_vendor_robot():
    assert issubclass(guarded_robot_class(MotionSendGuard()), mdr.Robot)
