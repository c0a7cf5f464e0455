"""The Meca500 driver's pure logic: P controller under the speed limits, and the supervisor that
lets only fresh, ordered, in-limit approvals move the arm and latches every stop until the operator."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.auth import AuthKey
from drivers.meca500.controller import (
    NOT_ARMED,
    ControllerConfig,
    ErrorReport,
    Mode,
    MotionSupervisor,
    velocity_command,
)
from drivers.meca500.driver import DriverConfig, DriverConfigError, parse_robot_address
from drivers.wire import ApprovalAction, ApprovedCommand, JointRequest, Record, sender_id_for
from ik.params import DEFAULT_LIMITS, JOINT_SPEED_LIMITS_RAD_S

MS = 1_000_000  # ns
TWIN = sender_id_for("twin-node")
SESSION = 0x5E55
RESTARTED = 0x5E56


def approval(
    q,
    seq: int,
    t_ns: int,
    valid_for_s: float = 0.05,
    sender: int = TWIN,
    session: int = SESSION,
    action: int = ApprovalAction.MOVE,
) -> Record:
    return Record(
        ApprovedCommand.SCHEMA_ID, 2, sender, session, seq, t_ns, ApprovedCommand(tuple(q), seq, valid_for_s, action)
    )


def armed(**kw) -> MotionSupervisor:
    """A supervisor the operator has armed (the driver starts halted)."""
    kw.setdefault("staleness_s", 0.05)
    sup = MotionSupervisor(TWIN, **kw)
    sup.resume()
    return sup


joint = st.floats(-1.0, 1.0, allow_nan=False)
joints6 = st.tuples(joint, joint, joint, joint, joint, joint)


# ----------------------------------------------------------------------------- controller


def test_velocity_command_is_zero_on_target():
    q = (0.1, -0.2, 0.3, 0.0, 0.5, -1.0)
    assert velocity_command(q, q) == (0.0,) * 6


def test_small_errors_get_the_plain_proportional_law():
    cfg = ControllerConfig(kp_per_s=40.0)
    qd = velocity_command((0.0,) * 6, (0.001, 0, 0, 0, 0, -0.002), cfg)
    assert qd[0] == pytest.approx(0.04) and qd[5] == pytest.approx(-0.08)


@given(joints6, joints6, st.floats(0.05, 1.0), st.floats(1.0, 200.0))
def test_velocity_command_respects_speed_limits_and_keeps_direction(q, target, scale, kp):
    cfg = ControllerConfig(kp_per_s=kp, speed_scale=scale)
    qd = velocity_command(q, target, cfg)
    err = [t - m for m, t in zip(q, target, strict=True)]
    for v, e, lim in zip(qd, err, JOINT_SPEED_LIMITS_RAD_S, strict=True):
        assert abs(v) <= lim * scale * (1 + 1e-12)
        assert v == 0.0 or math.copysign(1, v) == math.copysign(1, e)
    # uniform scaling: qd is parallel to the error
    k = max(range(6), key=lambda i: abs(err[i]))
    if abs(err[k]) > 1e-9:
        ratio = qd[k] / err[k]
        assert all(abs(qd[i] - ratio * err[i]) <= 1e-9 for i in range(6))


def test_controller_config_rejects_nonsense():
    with pytest.raises(ValueError, match="kp_per_s"):
        ControllerConfig(kp_per_s=0.0)
    with pytest.raises(ValueError, match="speed_scale"):
        ControllerConfig(speed_scale=1.5)
    with pytest.raises(ValueError, match="non-finite"):
        velocity_command((0.0,) * 6, (math.nan, 0, 0, 0, 0, 0))


# ----------------------------------------------------------------------------- supervisor


def test_a_fresh_approval_starts_tracking_toward_its_target():
    sup = armed()
    v = sup.offer(approval((0.1, 0, 0, 0, 0, 0), 1, 1000 * MS), now_ns=1001 * MS)
    assert v.accepted and sup.mode is Mode.TRACKING
    step = sup.tick(1002 * MS, (0.0,) * 6)
    assert step.kind == "move" and step.qd[0] > 0 and step.qd[1:] == (0.0,) * 5


def test_nothing_is_commanded_before_any_approval():
    sup = armed()
    assert sup.tick(5 * MS, (0.0,) * 6).kind == "none"


@pytest.mark.parametrize(
    "record, now_ms, reason",
    [
        (approval((0.1,) * 6, 1, 1000 * MS), 1051, "stale"),  # older than the 50 ms staleness limit
        (approval((0.1,) * 6, 1, 1000 * MS, valid_for_s=0.010), 1011, "stale"),  # older than its own validity
        (approval((0.1,) * 6, 1, 1100 * MS), 1000, "from_future"),
        (approval((0.1,) * 6, 1, 1000 * MS, valid_for_s=0.0), 1000, "bad_validity"),
        (approval((3.2, 0, 0, 0, 0, 0), 1, 1000 * MS), 1001, "outside_limits"),
        (
            Record(JointRequest.SCHEMA_ID, 1, TWIN, SESSION, 1, 1000 * MS, JointRequest((0.1,) * 6)),
            1001,
            "wrong_schema",
        ),
        (approval((0.1,) * 6, 1, 1000 * MS, action=7), 1001, "bad_action"),
    ],
)
def test_bad_approvals_are_rejected_with_their_reason_and_never_tracked(record, now_ms, reason):
    sup = armed()
    v = sup.offer(record, now_ms * MS)
    assert not v.accepted and v.reason == reason and v.text
    assert sup.mode is Mode.WAITING and sup.rejected == {reason: 1}
    assert sup.tick(now_ms * MS, (0.0,) * 6).kind == "none"


def test_replayed_or_reordered_approvals_are_rejected():
    sup = armed()
    assert sup.offer(approval((0.1,) * 6, 5, 1000 * MS), 1000 * MS).accepted
    assert sup.offer(approval((0.2,) * 6, 5, 1001 * MS), 1001 * MS).reason == "replayed"
    assert sup.offer(approval((0.2,) * 6, 4, 1001 * MS), 1001 * MS).reason == "replayed"
    assert sup.target == (0.1,) * 6


def test_only_the_configured_approver_is_accepted():
    sup = armed()
    assert sup.offer(approval((0.1,) * 6, 1, 0, sender=sender_id_for("intruder")), 0).reason == "wrong_sender"
    assert sup.offer(approval((0.1,) * 6, 1, 0), 0).accepted


def test_a_stale_stream_stops_once_and_latches_until_the_operator_resumes():
    sup = armed(staleness_s=0.05)
    assert sup.offer(approval((0.1,) * 6, 1, 1000 * MS), 1000 * MS).accepted
    assert sup.tick(1049 * MS, (0.0,) * 6).kind == "move"
    stop = sup.tick(1051 * MS, (0.0,) * 6)
    assert stop.kind == "stop" and [e.kind for e in stop.events] == ["STALE_COMMAND"]
    assert sup.tick(1052 * MS, (0.0,) * 6).kind == "none"  # a stop is sent once
    # fresh approvals do not restart motion by themselves
    v = sup.offer(approval((0.2,) * 6, 2, 1060 * MS), 1060 * MS)
    assert not v.accepted and v.reason == "halted"
    assert sup.tick(1061 * MS, (0.0,) * 6).kind == "none"
    sup.resume()
    assert sup.mode is Mode.WAITING
    assert sup.offer(approval((0.2,) * 6, 3, 1070 * MS), 1070 * MS).accepted
    assert sup.tick(1071 * MS, (0.0,) * 6).kind == "move"


def test_a_fault_halts_and_a_second_fault_is_published_without_a_second_stop():
    sup = armed()
    sup.offer(approval((0.1,) * 6, 1, 0), 0)
    first = sup.halt("ROBOT_ERROR", 3005, "motion error")
    assert first.kind == "stop" and first.events[0].code == 3005
    assert sup.halt("ROBOT_ERROR", 3005, "motion error").events == ()
    second = sup.halt("CONNECTION_LOST", 0, "gone")
    assert second.kind == "none" and second.events[0].kind == "CONNECTION_LOST"


@settings(max_examples=200)
@given(st.lists(st.tuples(st.integers(0, 80), st.integers(-10, 80), st.booleans()), min_size=1, max_size=40))
def test_no_move_is_ever_commanded_past_the_latest_approval_validity(script):
    """Whatever arrives (ages, orders), a 'move' only happens while an accepted approval is still valid."""
    sup = armed(staleness_s=0.05)
    now = 0
    seq = 0
    latest_valid_until = None
    for dt_ms, age_ms, in_order in script:
        now += dt_ms * MS
        seq = seq + 1 if in_order else max(0, seq - 1)
        v = sup.offer(approval((0.05,) * 6, seq, now - age_ms * MS), now)
        if v.accepted:
            latest_valid_until = now - age_ms * MS + 50 * MS
        step = sup.tick(now, (0.0,) * 6)
        if step.kind == "move":
            assert latest_valid_until is not None and now <= latest_valid_until


# ----------------------------------------------------------------------------- driver config


@pytest.mark.parametrize("address", ["localhost", "192.168.0.100:0", "10.0.0.1:abc", "", "1.2.3.4:70000"])
def test_robot_addresses_must_be_an_ip_literal_with_a_valid_port(address):
    with pytest.raises(DriverConfigError, match="robot address"):
        parse_robot_address(address)


def test_robot_address_parses_ip_and_port():
    assert parse_robot_address("127.0.0.1:10100") == ("127.0.0.1", 10100)
    assert parse_robot_address("127.0.0.1") == ("127.0.0.1", None)


KEY = AuthKey.generate()


def test_driver_asks_for_1_to_4_ms_monitoring_only():
    with pytest.raises(DriverConfigError, match="monitoring_interval_s"):
        DriverConfig("127.0.0.1:1", monitoring_interval_s=0.015, key=KEY)
    assert DriverConfig("127.0.0.1:1", key=KEY).monitoring_interval_s == 0.002


def test_driver_default_limits_are_the_ik_params_limits():
    assert DriverConfig("127.0.0.1:1", key=KEY).limits is DEFAULT_LIMITS


def test_a_driver_without_a_deployment_key_refuses_to_run():
    with pytest.raises(DriverConfigError, match="no deployment key"):
        DriverConfig("127.0.0.1:1")


# ----------------------------------------------------------------------------- arming and sessions


def test_a_new_supervisor_is_halted_until_the_operator_resumes():
    sup = MotionSupervisor(TWIN)
    assert sup.mode is Mode.HALTED and sup.halt_reason == NOT_ARMED and not sup.armed
    v = sup.offer(approval((0.1,) * 6, 1, 1000 * MS), 1000 * MS)
    assert not v.accepted and v.reason == "halted"
    assert sup.tick(1001 * MS, (0.0,) * 6).kind == "none"
    sup.resume()
    assert sup.offer(approval((0.1,) * 6, 2, 1002 * MS), 1002 * MS).accepted


def test_after_arming_only_the_first_session_is_obeyed():
    sup = armed()
    assert sup.offer(approval((0.1,) * 6, 1, 1000 * MS), 1000 * MS).accepted
    v = sup.offer(approval((0.3,) * 6, 99, 1001 * MS, session=RESTARTED), 1001 * MS)
    assert not v.accepted and v.reason == "foreign_session"
    assert sup.target == (0.1,) * 6


def test_a_restarted_approver_is_obeyed_only_after_the_next_operator_resume():
    sup = armed()
    assert sup.offer(approval((0.1,) * 6, 1000, 1000 * MS), 1000 * MS).accepted
    assert sup.tick(1060 * MS, (0.0,) * 6).kind == "stop"  # the old twin died: its stream went stale
    # the restarted twin counts from 1 again: it is not locked out by the old counter, but it waits for the operator
    assert sup.offer(approval((0.2,) * 6, 1, 1100 * MS, session=RESTARTED), 1100 * MS).reason == "halted"
    sup.resume()
    assert sup.offer(approval((0.2,) * 6, 2, 1101 * MS, session=RESTARTED), 1101 * MS).accepted
    assert sup.offer(approval((0.1,) * 6, 1001, 1102 * MS), 1102 * MS).reason == "foreign_session"  # the old one, back


def test_the_approvers_stop_halts_at_once_and_latches():
    sup = armed()
    assert sup.offer(approval((0.1,) * 6, 1, 1000 * MS), 1000 * MS).accepted
    v = sup.offer(approval((0.1,) * 6, 2, 1001 * MS, action=ApprovalAction.STOP), 1001 * MS)
    assert v.accepted and v.reason == "stop" and v.step.kind == "stop" and v.step.events[0].kind == "STOPPED_BY_TWIN"
    assert sup.mode is Mode.HALTED
    assert sup.offer(approval((0.1,) * 6, 3, 1002 * MS), 1002 * MS).reason == "halted"


def test_a_stop_from_any_fresh_session_of_the_approver_is_obeyed_but_a_stale_or_foreign_one_is_not():
    sup = armed()
    assert sup.offer(approval((0.1,) * 6, 1, 1000 * MS), 1000 * MS).accepted
    assert (
        sup.offer(approval((0.1,) * 6, 1, 900 * MS, session=RESTARTED, action=ApprovalAction.STOP), 1001 * MS).reason
        == "stale"
    )
    assert (
        sup.offer(
            approval((0.1,) * 6, 1, 1001 * MS, sender=sender_id_for("rogue"), action=ApprovalAction.STOP), 1001 * MS
        ).reason
        == "wrong_sender"
    )
    assert sup.mode is Mode.TRACKING
    assert (
        sup.offer(approval((0.1,) * 6, 1, 1001 * MS, session=RESTARTED, action=ApprovalAction.STOP), 1001 * MS).reason
        == "stop"
    )
    assert sup.mode is Mode.HALTED


# ----------------------------------------------------------------------------- the error report


def test_the_error_event_carries_the_robots_code_when_the_flag_comes_before_the_message():
    rep = ErrorReport(wait_s=0.2)
    rep.on_flag(10.0)
    assert rep.due(10.01) is None  # the message is still on its way
    rep.on_message(3005, 10.02)
    ev = rep.due(10.03)
    assert ev.kind == "ROBOT_ERROR" and ev.code == 3005 and "3005" in ev.text
    assert rep.due(10.04) is None  # once per error


def test_the_error_event_carries_the_robots_code_when_the_message_comes_first():
    rep = ErrorReport()
    rep.on_message(1038, 5.0)
    rep.on_flag(5.001)
    assert rep.due(5.001).code == 1038


def test_an_error_without_a_message_is_reported_after_the_wait_as_code_unknown():
    rep = ErrorReport(wait_s=0.2)
    rep.on_flag(1.0)
    assert rep.due(1.19) is None
    ev = rep.due(1.21)
    assert ev.code == 0 and "no error code" in ev.text
    rep.clear()
    rep.on_flag(2.0)
    rep.on_message(3001, 2.0)
    assert rep.due(2.0).code == 3001  # a new error after the reset is reported again


def test_resume_while_tracking_does_not_cancel_the_stale_check():
    sup = armed(staleness_s=0.05)
    sup.offer(approval((0.1,) * 6, 1, 0), 0)
    sup.resume()
    assert sup.mode is Mode.TRACKING
    assert sup.tick(51 * MS, (0.0,) * 6).kind == "stop"


def test_a_fresh_approval_after_the_stream_went_stale_does_not_extend_it():
    """The driver was frozen past the staleness limit: the first approval it hears again must not
    keep the arm moving; its own tick then stops it, and only the operator resumes."""
    sup = armed(staleness_s=0.05)
    assert sup.offer(approval((0.1,) * 6, 1, 1000 * MS), 1000 * MS).accepted
    v = sup.offer(approval((0.2,) * 6, 2, 1100 * MS), 1100 * MS)  # 100 ms later: the stream was stale meanwhile
    assert not v.accepted and sup.target == (0.1,) * 6
    assert sup.tick(1100 * MS, (0.0,) * 6).kind == "stop"
    assert sup.offer(approval((0.2,) * 6, 3, 1101 * MS), 1101 * MS).reason == "halted"


def test_alternating_stop_causes_while_halted_are_each_published_once():
    sup = armed()
    sup.offer(approval((0.1,) * 6, 1, 0), 0)
    kinds = []
    for _ in range(100):
        for kind in ("MONITORING_STALE", "STOPPED_BY_TWIN"):
            kinds += [e.kind for e in sup.halt(kind, 0, "x").events]
    assert kinds == ["MONITORING_STALE", "STOPPED_BY_TWIN"]
    sup.resume()
    assert [e.kind for e in sup.halt("MONITORING_STALE", 0, "x").events] == ["MONITORING_STALE"]
