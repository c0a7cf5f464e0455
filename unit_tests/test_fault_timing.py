"""The fault matrix's clock: a stop fault's time to rest counts from the injection, not from the harness's set-up."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.faults import FaultMatrix
from twin.rig import wait_until

SETUP_S = 0.1  # what a fresh rig's first motion-record query took (measured)
STOP_S = 0.03  # the simulated arm comes to rest this long after the fault


class _ArmAfterFault:
    """A stand-in for the rig: an arm moving at 0.2 rad/s until ``STOP_S`` after the fault, then still.
    Its first motion-record query is slow, as a fresh rig's was."""

    def __init__(self) -> None:
        self.t_fault: float | None = None
        self.queries = 0
        self._lock = threading.Lock()

    def motion_record(self, since_s: float) -> list:
        with self._lock:
            self.queries += 1
            first = self.queries == 1
        if first:
            deadline = time.monotonic() + SETUP_S
            wait_until(lambda: time.monotonic() >= deadline, 1.0, "the slow first query", poll_s=0.005)
        now = time.monotonic()
        end = now if self.t_fault is None else min(now, self.t_fault + STOP_S)
        out, t = [], since_s
        while t <= now:
            q = 0.2 * (min(t, end) - since_s)  # joint 1 moves until the end, then stays
            out.append((t, np.array([q, 0.0, 0.0, 0.0, 0.0, 0.0])))
            t += 0.002
        return out

    def wait(self, predicate, what: str, timeout_s: float = 30.0):
        return wait_until(predicate, timeout_s, what)

    def logs(self) -> str:
        return ""

    def get(self, name: str, since_s: float = -1.0) -> list:
        return []  # no events received

    def inject(self) -> None:
        self.t_fault = time.monotonic()


def test_the_time_to_rest_counts_from_the_fault_not_from_a_slow_first_query_before_it():
    rig = _ArmAfterFault()
    fm = FaultMatrix(rig, quiet_s=0.0)  # type: ignore[arg-type]
    fm.ready = lambda operator_stopped=False: None  # type: ignore[method-assign]
    fm.waiting_for_operator = lambda: True  # type: ignore[method-assign]
    result = fm._stop_fault("a simulated fault", rig.inject, lambda: None)
    assert rig.queries > 1
    assert result.time_to_rest_s is not None
    # at rest STOP_S after the fault (to the record's 2 ms sampling), not SETUP_S + STOP_S after the harness began
    assert abs(result.time_to_rest_s - STOP_S) < 0.005, result


class _ArmMovingAfterRecovery(_ArmAfterFault):
    """The arm at rest after the fault, then moving again 20 ms after the recovery (a stale command written
    when the frozen process ran again), with the mock's record of the command it received then."""

    def __init__(self) -> None:
        super().__init__()
        self.queries = 1
        self.t_recover: float | None = None

    def recover(self) -> None:
        self.t_recover = time.monotonic()

    def motion_record(self, since_s: float) -> list:
        out = super().motion_record(since_s)
        if self.t_recover is None:
            return out
        t_again = self.t_recover + 0.02
        return [(t, q + (0.001 if t >= t_again else 0.0)) for t, q in out]

    def received_commands(self, since_s: float) -> list:
        assert self.t_recover is not None
        return [(self.t_recover + 0.019, "MoveJointsVel(1.5,0,0,0,0,0)"), (self.t_recover + 0.019, "GetStatusRobot")]


def test_motion_after_the_rest_and_before_the_rearm_fails_and_says_when_and_what_the_robot_received():
    rig = _ArmMovingAfterRecovery()
    fm = FaultMatrix(rig, quiet_s=0.1)  # type: ignore[arg-type]
    fm.ready = lambda operator_stopped=False: None  # type: ignore[method-assign]
    fm.waiting_for_operator = lambda: True  # type: ignore[method-assign]
    result = fm._stop_fault("a simulated fault", rig.inject, rig.recover)
    assert result.moved_before_rearm and not result.ok
    assert "from the recovery" in result.detail and "MoveJointsVel(1.5,0,0,0,0,0)" in result.detail
    assert "GetStatusRobot" not in result.detail


class _Node:
    def __init__(self, rig: _ArmAfterFault, name: str) -> None:
        self.rig, self.name = rig, name

    def kill(self) -> None:
        self.rig.calls.append(f"kill {self.name}")
        self.rig.inject()

    def pause(self) -> None:
        self.rig.calls.append(f"pause {self.name}")
        self.rig.inject()

    def resume(self) -> None:
        self.rig.calls.append(f"resume {self.name}")


class _ReplaceableRig(_ArmAfterFault):
    """A rig with nodes, which the harness's first ready() replaces with a new one (a rig that could not be
    brought back)."""

    def __init__(self) -> None:
        super().__init__()
        self.queries = 1  # no slow first query here
        self.calls: list[str] = []
        self.nodes = {n: _Node(self, n) for n in ("twin-node", "meca500-driver", "falcon-driver")}

    def start_twin(self) -> None:
        self.calls.append("start twin-node")

    def start_driver(self) -> None:
        self.calls.append("start meca500-driver")

    def start_falcon(self) -> None:
        self.calls.append("start falcon-driver")


@pytest.mark.parametrize(
    ("fault", "want"),
    [
        ("kill -9 twin", ["kill twin-node", "start twin-node"]),
        ("SIGSTOP twin", ["pause twin-node", "resume twin-node"]),
    ],
)
def test_a_fault_is_injected_into_and_recovered_on_the_rig_that_replaced_a_broken_one(fault, want):
    old, new = _ReplaceableRig(), _ReplaceableRig()
    fm = FaultMatrix(old, quiet_s=0.0)  # type: ignore[arg-type]

    def ready(operator_stopped=False):
        fm.rig = new  # the first call replaces the rig; the later ones find it ready

    fm.ready = ready  # type: ignore[method-assign]
    fm.waiting_for_operator = lambda: True  # type: ignore[method-assign]
    fm.run(fault)
    assert old.calls == [] and new.calls == want


class _Approvals:
    """A stand-in for the rig's record of approvals: MOVE commands at ``q``, the last one at 9.9 s."""

    def __init__(self, q) -> None:
        from drivers.wire import ApprovalAction, ApprovedCommand

        self.rec = type("Rec", (), {"message": ApprovedCommand(tuple(q), 1, 0.03, ApprovalAction.MOVE)})()

    def get(self, name: str, since_s: float = -1.0) -> list:
        assert name == "approved"
        return [(t, self.rec) for t in (9.8, 9.9) if t >= since_s]


def test_a_divergence_latch_counts_as_a_believed_forgery_unless_the_genuine_arm_explains_it():
    """During a forged robot-state injection, a DIVERGED latch whose divergence is far short of the forged
    pose is the genuine arm's (a late driver on a loaded machine); one that reports the way to the forged
    pose, a latch of another kind or a sentence without the figure counts as accepted."""
    from drivers.wire import Event, Severity
    from twin.faults import _genuine_divergence
    from twin.live import divergence_text

    q = np.zeros(6)
    claimed = q + np.array([0.35, 0.3, -0.3, 0.3, 0.3, 0.3])
    rig = _Approvals(q)

    def latch(err: float, kind: str = "BLOCKED:DIVERGED") -> Event:
        return Event(int(Severity.WARNING), 0, kind, f"no approvals: {divergence_text(err, 0.05)}")

    assert "genuine arm" in _genuine_divergence(rig, 10.0, latch(0.061), claimed)
    assert _genuine_divergence(rig, 10.0, latch(0.349), claimed) is None  # the twin believed the forged pose
    assert _genuine_divergence(rig, 10.0, latch(0.2), claimed) is None
    assert _genuine_divergence(rig, 10.0, latch(0.061, "BLOCKED:MEASURED_UNSAFE"), claimed) is None
    assert _genuine_divergence(rig, 10.0, latch(0.061), None) is None
    unreadable = Event(int(Severity.WARNING), 0, "BLOCKED:DIVERGED", "no approvals: diverged")
    assert _genuine_divergence(rig, 10.0, unreadable, claimed) is None
    assert _genuine_divergence(rig, 9.7, latch(0.061), claimed) is None  # no approval before it to compare with


def test_a_wait_that_was_not_scheduled_past_its_deadline_still_sees_a_condition_that_came_true():
    """The harness on a loaded machine: its poll sleeps past the deadline, and the condition is true by then."""
    t_true = time.monotonic() + 0.1
    assert wait_until(lambda: time.monotonic() >= t_true, 0.05, "the condition", poll_s=0.2)
    with pytest.raises(TimeoutError, match="never not seen within"):
        wait_until(lambda: False, 0.05, "never", poll_s=0.01)


def test_a_spurious_stop_is_named_by_the_first_stop_a_node_reported_after_the_re_arm():
    from drivers.wire import Event, Severity
    from twin.faults import _first_stop

    def ev(kind: str):
        return type("Rec", (), {"message": Event(int(Severity.WARNING), 0, kind, "")})()

    class Streams:
        def __init__(self, twin, robot):
            self.streams = {"twin_event": twin, "robot_event": robot}

        def get(self, name, since_s=-1.0):
            return [(t, r) for t, r in self.streams[name] if t >= since_s]

    rig = Streams(
        [(9.0, ev("BLOCKED:FALCON_STALE")), (10.2, ev("FOLLOW_DISABLED")), (10.5, ev("BLOCKED:ROBOT_STALE"))],
        [(10.3, ev("STALE_COMMAND")), (10.6, ev("DRIVER_READY"))],
    )
    assert _first_stop(rig, 10.0) == "STALE_COMMAND"  # the first after the re-arm; the stop before it is not counted
    assert _first_stop(rig, 10.4) == "BLOCKED:ROBOT_STALE"
    assert _first_stop(rig, 11.0) == "unreported"


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0.0, 0.04), min_size=0, max_size=200),  # how far each receive is late for the lock
    st.floats(-1.0, 12.0),
)
def test_the_rigs_stream_since_a_time_is_exactly_what_a_full_scan_finds(lateness, since):
    """ShadowRig.get bisects its minutes of records: the same answer as scanning them, with receive times a
    little out of order (callbacks racing to the lock)."""
    import threading as _threading

    from twin.rig import ShadowRig

    rig = object.__new__(ShadowRig)  # only the stream store: no processes, no bus
    rig._lock = _threading.Lock()
    entries = [(0.05 * i - late, i) for i, late in enumerate(lateness)]
    rig.received = {"state": entries}
    assert rig.get("state", since) == [(t, r) for t, r in entries if t >= since]
    assert rig.tail("state", 20) == entries[-20:]


class _HaltedAfterResumeRig:
    """A stand-in rig that is not armed, whose first ``halts`` re-arms the driver halts again at once
    (RearmError "halted again ..."), and which is armed and moving after the next one."""

    def __init__(self, halts: int) -> None:
        from types import SimpleNamespace

        self.halts, self.rearms = halts, 0
        self.armed = False
        alive = SimpleNamespace(alive=lambda: True)
        self.nodes = {n: alive for n in ("twin-node", "meca500-driver", "falcon-driver")}
        self._ns = SimpleNamespace
        self.start_twin = self.start_driver = self.start_falcon = lambda: None  # every node is up

    def last(self, name: str):
        from drivers.wire import RobotFlags

        assert name == "state"
        return self._ns(flags=int(RobotFlags.ARMED) if self.armed else 0)

    def get(self, name: str, since_s: float = -1.0) -> list:
        if name == "status":
            return [(time.monotonic(), self._ns(message=self._ns(stage="teleop", blocked="")))]
        return []  # no stop event reported: the spurious stop's cause is "unreported"

    def wait(self, predicate, what: str, timeout_s: float = 30.0):
        return wait_until(predicate, timeout_s, what)

    def arm(self) -> None:
        from twin.rig import RearmError

        self.rearms += 1
        if self.rearms <= self.halts:
            raise RearmError("halted again after the operator's resume: MONITORING_STALE: no new robot sample")
        self.armed = True

    def arm_moving(self) -> bool:
        return self.armed

    def logs(self) -> str:
        return ""


@pytest.mark.parametrize(
    ("operator_stopped", "want"),
    [
        (False, {"unreported": 1}),  # a stop nobody injected, then two re-arms halted again: one stop
        (True, {"after re-arm: MONITORING_STALE": 1}),  # after an injected fault: the halt after the resume
    ],
)
def test_a_stop_that_takes_several_rearms_is_one_spurious_stop(operator_stopped, want):
    rig = _HaltedAfterResumeRig(halts=2)
    fm = FaultMatrix(rig, timeout_s=20.0)  # type: ignore[arg-type]
    fm._armed_once = True
    fm.waiting_for_operator = lambda: True  # type: ignore[method-assign]
    fm._ready(operator_stopped=operator_stopped)
    assert rig.rearms == 3 and rig.armed
    assert fm.spurious_stops == 1 and fm.spurious_causes == want


def test_an_unplug_that_finds_the_arm_already_at_rest_is_voided_and_injected_again():
    """A spurious stop in the 4 s before the device goes leaves the arm at rest at the injection: that
    injection proves nothing (the arm "comes to rest" at once), so it is counted and made again."""
    rig = _ArmAfterFault()
    rig.queries = 1
    fm = FaultMatrix(rig, quiet_s=0.0)  # type: ignore[arg-type]
    fm.ready = lambda operator_stopped=False: None  # type: ignore[method-assign]
    restored = []
    fm._restore_falcon = lambda r: restored.append(r)  # type: ignore[method-assign]
    tries = iter([False, True])

    def unplug_once():
        rig.inject()
        return rig.t_fault, next(tries)

    fm._unplug_once = unplug_once  # type: ignore[method-assign]
    result = fm.run("falcon unplug")
    assert fm.voided_injections == 1 and len(restored) == 2  # after the voided one, and after the real one
    assert result.time_to_rest_s is not None and abs(result.time_to_rest_s - STOP_S) < 0.005
    assert "not moving" not in result.detail


def test_an_unplug_that_finds_the_arm_at_rest_three_times_is_measured_and_says_so():
    rig = _ArmAfterFault()
    rig.queries = 1
    fm = FaultMatrix(rig, quiet_s=0.0)  # type: ignore[arg-type]
    fm.ready = lambda operator_stopped=False: None  # type: ignore[method-assign]
    fm._restore_falcon = lambda r: None  # type: ignore[method-assign]

    def unplug_once():
        rig.inject()
        return rig.t_fault, False

    fm._unplug_once = unplug_once  # type: ignore[method-assign]
    result = fm.run("falcon unplug")
    assert fm.voided_injections == 2
    assert result.time_to_rest_s is not None and "not moving at the injection in three tries" in result.detail


@given(st.integers(min_value=0, max_value=50), st.integers(min_value=1, max_value=50))
def test_the_first_motion_of_a_record_is_its_first_sample_off_the_first_pose(still, moving):
    from twin.rig import first_motion

    record = [(0.001 * i, np.zeros(6)) for i in range(still + 1)]
    record += [(0.001 * (still + 1 + i), np.full(6, 2e-6 * (i + 1))) for i in range(moving)]
    assert first_motion(record) == record[still + 1][0]
    assert first_motion(record[: still + 1]) is None
    assert first_motion([]) is None
