"""The mock Meca500's status-first motion error: the order of its messages, over a bare socket.

``inject_motion_error_status_first`` (fault line ``motion_error_status_first CODE [DELAY_S]``)
pushes the ``[2007]`` status with es=1 at once and the ``[CODE][text]`` message ``DELAY_S``
later: the order in which a client that reads the code at the first sign of an error finds none.
"""

from __future__ import annotations

import socket
import time

import pytest

from drivers.meca500.mock import FaultServer, MockMeca500, fault_request

T = 5.0  # seconds: the timeout of every wait in this module


class RawClient:
    """NUL-framed text over a bare socket; ``read`` skips the cyclic monitoring stream ([22xx])."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=T)
        self.buf = b""
        assert self.read().startswith("[3000][Connected to Meca500")

    def send(self, line: str) -> None:
        self.sock.sendall(line.encode("ascii") + b"\0")

    def read(self, timeout_s: float = T) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" not in self.buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError("no message from the mock")
                self.sock.settimeout(left)
                try:
                    chunk = self.sock.recv(4096)
                except TimeoutError as exc:
                    raise TimeoutError("no message from the mock") from exc
                if not chunk:
                    raise ConnectionError("mock closed the connection")
                self.buf += chunk
            msg, self.buf = self.buf.split(b"\0", 1)
            text = msg.decode("ascii")
            if not text.startswith("[22"):
                return text

    def read_until(self, prefix: str) -> list[str]:
        seen = []
        while True:
            msg = self.read()
            seen.append(msg)
            if msg.startswith(prefix):
                return seen

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def mock():
    m = MockMeca500(monitoring_interval_s=0.005).start()
    yield m
    m.stop()


@pytest.fixture
def homed(mock):
    """A raw client with control-port status pushes on, the robot activated and homed."""
    c = RawClient(mock.port)
    c.send("SetCtrlPortMonitoring(1)")
    c.send("ActivateRobot")
    c.send("Home")
    c.read_until("[2002]")
    assert c.read() == "[2007][1,1,0,0,0,1,1]"
    yield c
    c.close()


def test_status_first_error_pushes_the_error_status_before_the_error_message(mock, homed):
    t0 = time.monotonic()
    mock.inject_motion_error_status_first(3026, "Robot stopped (injected).", delay_s=0.05)
    first = homed.read()
    t_status = time.monotonic()
    second = homed.read()
    t_message = time.monotonic()
    assert first == "[2007][1,1,0,1,1,1,1]"  # es=1 (and paused): nothing else came before it
    assert second == "[3026][Robot stopped (injected).]"
    assert t_status - t0 < 0.04 <= t_message - t0
    assert mock.status()[3] == 1 and mock.arm.error_code == 3026


def test_status_first_error_message_is_not_sent_once_the_error_was_reset(mock, homed):
    mock.inject_motion_error_status_first(3026, delay_s=0.2)
    assert homed.read() == "[2007][1,1,0,1,1,1,1]"
    homed.send("ResetError")
    seen = homed.read_until("[2005]")
    assert all(not m.startswith("[3026]") for m in seen)
    homed.send("GetStatusRobot")
    assert homed.read_until("[2007]")[-1] == "[2007][1,1,0,0,1,1,1]"
    with pytest.raises(TimeoutError):
        while True:  # nothing but status answers until well after the held message was due
            assert not homed.read(timeout_s=0.3).startswith("[3026]")


def test_status_first_error_stops_the_arm_at_once(mock, homed):
    homed.send("SetVelTimeout(1)")
    homed.send("MoveJointsVel(20,0,0,0,0,0)")
    deadline = time.monotonic() + T
    while mock.joints_deg()[0] < 1.0:
        assert time.monotonic() < deadline, "the arm did not start moving"
        time.sleep(0.005)
    mock.inject_motion_error_status_first(3026, delay_s=0.05)
    q = mock.joints_deg()[0]
    time.sleep(0.02)
    assert mock.joints_deg()[0] == q  # hard stop with the status push, not with the message


def test_the_fault_server_offers_the_status_first_error(mock, homed):
    server = FaultServer(mock, 0)
    try:
        assert fault_request(server.port, "motion_error_status_first 3026 0.03")["ok"] is True
        assert homed.read() == "[2007][1,1,0,1,1,1,1]"
        assert homed.read().startswith("[3026][")
        assert fault_request(server.port, "motion_error_status_first x")["ok"] is False
    finally:
        server.close()


def test_the_motion_record_read_through_the_fault_server_is_the_mocks_own_bit_for_bit(mock, homed):
    """``fetch_motion_record`` (one float64 buffer on the wire, not a JSON list per sample) gives every
    tick of the window, its time and joints exactly as the mock holds them."""
    from drivers.meca500.mock import fetch_motion_record
    from twin.rig import wait_until

    since = time.monotonic()
    homed.send("MoveJoints(10,0,0,0,0,0)")
    wait_until(lambda: mock.joints_deg()[0] > 9.9, T, "the move done")  # the window holds all of it
    server = FaultServer(mock, 0)
    try:
        rows = fetch_motion_record(server.port, since)
        want = [(t, q) for t, q, _ in mock.motion_record(since)]
    finally:
        server.close()
    assert rows.shape[1] == 7 and len(rows) > 100
    n = min(len(rows), len(want))  # the mock ticked on between the two reads
    assert [(r[0], tuple(r[1:])) for r in rows[:n].tolist()] == want[:n]
    assert len({tuple(r[1:]) for r in rows.tolist()}) > 1, "the window holds motion"


def test_the_fault_server_gives_the_commands_the_mock_received_since_a_time(mock, homed):
    from drivers.meca500.mock.faults import fetch_received
    from twin.rig import wait_until

    since = time.monotonic()
    homed.send("MoveJointsVel(1,0,0,0,0,0)")
    homed.send("MoveJointsVel(0,0,0,0,0,0)")
    wait_until(lambda: mock.received[-1][1] == "MoveJointsVel(0,0,0,0,0,0)", T, "both commands received")
    server = FaultServer(mock, 0)
    try:
        got = fetch_received(server.port, since)
        later = fetch_received(server.port, time.monotonic() + 1.0)
    finally:
        server.close()
    assert [line for _, line in got] == ["MoveJointsVel(1,0,0,0,0,0)", "MoveJointsVel(0,0,0,0,0,0)"]
    assert all(t >= since for t, _ in got)
    assert later == []
