"""Teleoperation phases (section 4.4), the sheath-like shaping of the operator's target, and the follow
mode (CRTK-style states, clutch, relative scaled mapping)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik import RcmSolver
from twin.teleop import (
    SCALE_MAX,
    SCALE_MIN,
    AlignMode,
    FollowConfig,
    FollowConfigError,
    FollowMode,
    FollowState,
    Phase,
    ScaleChangeRefused,
    ScaleOutOfRange,
    Teleop,
    Transition,
    TransitionRefused,
    clutch_hold_force,
)
from twin.trainee import SimulatedTrainee, TraineeParams


@pytest.fixture
def teleop(default_scene):
    return Teleop(RcmSolver(default_scene.robot(), default_scene.limits), default_scene.port.center_m, period_s=0.002)


def walk(teleop, q, target, ticks, press_at=None):
    """Step the teleop toward a fixed target, following every request; returns the last q."""
    for i in range(ticks):
        step = teleop.step(target, q, button_pressed=(i == press_at))
        assert step.q_request is not None, step
        q = step.q_request
    return q


def test_engaging_far_from_the_port_is_refused_and_stays_free(teleop, default_scene):
    step = teleop.step(default_scene.port.center_m + [0, 0, 0.03], default_scene.home_q, button_pressed=True)
    assert step.event.startswith("ENGAGE_REFUSED") and teleop.phase is Phase.FREE


def test_engaging_at_the_port_records_the_tip_as_the_entry_and_keeps_the_shaft_through_it(teleop, default_scene):
    robot = default_scene.robot()
    port = default_scene.port.center_m
    q = walk(teleop, default_scene.home_q, port, 600)  # 30 mm at <= 50 mm/s
    assert np.linalg.norm(robot.tip(q) - port) < 1e-4
    q = walk(teleop, q, port, 1, press_at=0)
    assert teleop.phase is Phase.RCM
    np.testing.assert_allclose(teleop.entry, robot.tip(q), atol=1e-4)
    stone = default_scene.stone_centers["stone_lower"]
    q = walk(teleop, q, stone, 3000)
    a, b = robot.flange(q)[:3, 3], robot.tip(q)
    drift = np.linalg.norm(np.cross(b - a, teleop.entry - a)) / np.linalg.norm(b - a)
    assert drift < 1e-4
    assert np.linalg.norm(b - stone) < 1e-3


def test_at_the_entry_a_sideways_target_only_pushes_the_tool_along_its_axis(teleop, default_scene):
    robot = default_scene.robot()
    port = default_scene.port.center_m
    q = walk(teleop, default_scene.home_q, port, 600)
    q = walk(teleop, q, port, 1, press_at=0)
    axis = robot.tool_axis(q)
    tip0 = robot.tip(q)
    sideways = port + np.cross(axis, [1.0, 0, 0]) * 0.02 + axis * 0.001
    q1 = walk(teleop, q, sideways, 1)
    move = robot.tip(q1) - tip0
    lateral = move - np.dot(move, axis) * axis
    assert np.linalg.norm(lateral) < 1e-6  # zero depth: no pivoting
    assert np.dot(move, axis) > 0  # it did go in


def test_release_is_refused_while_inserted_and_allowed_back_at_the_entry(teleop, default_scene):
    port = default_scene.port.center_m
    q = walk(teleop, default_scene.home_q, port, 600)
    q = walk(teleop, q, port, 1, press_at=0)
    axis = default_scene.robot().tool_axis(q)
    q = walk(teleop, q, port + 0.01 * axis, 400)
    step = teleop.step(port + 0.01 * axis, q, button_pressed=True)
    assert step.event.startswith("RELEASE_REFUSED") and teleop.phase is Phase.RCM
    q = walk(teleop, step.q_request, port, 400)
    assert teleop.step(port, q, button_pressed=True).event == "RELEASED"
    assert teleop.phase is Phase.FREE and teleop.entry is None


@pytest.mark.parametrize("bad", [[np.nan, 0, 0], [0, 0], [np.inf, 0, 0]])
def test_a_bad_target_requests_nothing(teleop, default_scene, bad):
    step = teleop.step(bad, default_scene.home_q)
    assert step.q_request is None and step.event == "BAD_TARGET"


def test_the_tip_never_moves_faster_than_the_speed_cap(teleop, default_scene):
    robot = default_scene.robot()
    q = default_scene.home_q
    tip = robot.tip(q)
    q1 = walk(teleop, q, tip + [0.05, 0, 0], 1)
    assert np.linalg.norm(robot.tip(q1) - tip) == pytest.approx(teleop.max_tip_speed_m_s * teleop.period_s, rel=1e-3)


def test_the_simulated_trainee_presses_once_and_is_pushed_by_the_haptic_force():
    a = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], TraineeParams(seed=3))
    b = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], TraineeParams(seed=3))
    presses = sum(a.button_pressed(t) for t in np.arange(0, a.end_time_s, 0.01))
    assert presses == 1
    dt = 0.002
    for i in range(1000):
        xa = a.step(i * dt, dt, (0.0, 0.0, 0.0))
        xb = b.step(i * dt, dt, (2.0, 0.0, 0.0))
    assert xb[0] - xa[0] == pytest.approx(2.0 / TraineeParams().hand_stiffness_n_m, rel=0.1)


# --------------------------------------------------------------------------- follow mode, clutch and scale

finite_m = st.floats(-0.5, 0.5, allow_nan=False, allow_infinity=False)
point = st.tuples(finite_m, finite_m, finite_m).map(np.array)
DT = 0.002


def followed(config: FollowConfig | None = None, grip=(0.0, 0.0, 0.0), tip=(0.1, 0.0, 0.1)) -> FollowMode:
    """A follow mode handed over with the grip at ``grip`` and the tip at ``tip`` (HOLD: no catch-up)."""
    f = FollowMode(dataclasses.replace(config or FollowConfig(), align_mode=AlignMode.HOLD))
    f.enable()
    t = 0.0
    while f.state is FollowState.ALIGNING:
        f.update(grip, tip, False, t)
        t += DT
        assert t < 1.0
    return f


def test_the_states_are_named_after_the_crtk_operating_states():
    assert {s.name: s.crtk for s in FollowState} == {
        "DISABLED": "DISABLED",
        "ALIGNING": "ENABLED",
        "FOLLOWING": "ENABLED",
        "CLUTCHED": "PAUSED",
        "FAULT": "FAULT",
    }


def test_every_transition_of_the_follow_mode():
    f = FollowMode(FollowConfig(align_mode=AlignMode.HOLD, still_s=0.1))
    tip, grip = np.array([0.1, 0.0, 0.1]), np.zeros(3)
    assert f.state is FollowState.DISABLED and f.update(grip, tip, False, 0.0).target_m is None
    u = f.enable()
    assert (u.previous, u.state, u.transition) == (FollowState.DISABLED, FollowState.ALIGNING, Transition.ENABLE)
    assert f.enable() is None  # already enabled
    transitions = [f.update(grip, tip, False, k * DT).transition for k in range(60)]
    assert transitions.count(Transition.GRIP_STILL) == 1 and f.state is FollowState.FOLLOWING
    u = f.update(grip, tip, True, 1.0)
    assert (u.previous, u.state, u.transition) == (FollowState.FOLLOWING, FollowState.CLUTCHED, Transition.CLUTCH_PRESS)
    u = f.update(grip, tip, False, 1.1)
    assert (u.state, u.transition) == (FollowState.FOLLOWING, Transition.CLUTCH_RELEASE)
    u = f.disable()
    assert (u.previous, u.state, u.transition) == (FollowState.FOLLOWING, FollowState.DISABLED, Transition.DISABLE)
    assert f.disable() is None
    f.enable()
    u = f.update(grip, tip, True, 2.0)  # the clutch pressed while aligning
    assert (u.previous, u.state, u.transition) == (FollowState.ALIGNING, FollowState.CLUTCHED, Transition.CLUTCH_PRESS)
    u = f.fault("the measured arm diverged")
    assert (u.previous, u.state, u.transition) == (FollowState.CLUTCHED, FollowState.FAULT, Transition.FAULT)
    assert f.fault("again") is None and f.disable() is None  # only RESET leaves FAULT
    with pytest.raises(TransitionRefused, match="reset it first"):
        f.enable()
    assert f.update(grip, tip, True, 3.0).target_m is None and f.state is FollowState.FAULT
    u = f.reset()
    assert (u.previous, u.state, u.transition) == (FollowState.FAULT, FollowState.DISABLED, Transition.RESET)
    assert f.reset() is None


@pytest.mark.parametrize("state", [FollowState.DISABLED, FollowState.ALIGNING, FollowState.FOLLOWING])
def test_a_fault_is_reached_from_every_state(state):
    f = followed() if state is FollowState.FOLLOWING else FollowMode()
    if state is FollowState.ALIGNING:
        f.enable()
    assert f.state is state
    assert f.fault("x").state is FollowState.FAULT


def test_aligning_waits_for_a_still_grip():
    f = FollowMode(FollowConfig(align_mode=AlignMode.HOLD, still_s=0.1, still_m=5e-4))
    f.enable()
    tip = np.array([0.1, 0.0, 0.1])
    for k in range(200):  # the grip moves 10 mm/s: 2e-5 m per tick, but it never stays within 0.5 mm for 0.1 s
        assert f.update([k * 2e-5 * 2, 0.0, 0.0], tip, False, k * DT).target_m is None
    assert f.state is FollowState.ALIGNING


def test_catch_up_alignment_brings_the_tip_to_the_grip_before_it_hands_over():
    f = FollowMode(FollowConfig())  # CATCH_UP, the default
    f.enable()
    grip, tip = np.array([0.2, 0.0, 0.15]), np.array([0.18, 0.0, 0.16])
    u = f.update(grip, tip, False, 0.0)
    np.testing.assert_allclose(u.target_m, grip)  # before the first hand-over: the grip itself
    for k in range(1, 200):
        assert f.update(grip, tip, False, k * DT).state is FollowState.ALIGNING  # the tip is not there yet
    assert f.update(grip, grip + 1e-4, False, 0.99).state is FollowState.ALIGNING  # 0.17 mm off: not yet
    u = f.update(grip, grip + 1e-5, False, 1.0)
    assert u.transition is Transition.GRIP_STILL
    np.testing.assert_allclose(u.target_m, grip + 1e-5)  # the first target is the tip: no jump


@settings(max_examples=200, deadline=None)
@given(g0=point, t0=point, moves=st.lists(point, min_size=1, max_size=5), scale=st.floats(SCALE_MIN, SCALE_MAX))
def test_following_is_relative_to_the_engagement_and_scaled(g0, t0, moves, scale):
    f = followed(FollowConfig(scale=scale), grip=g0, tip=t0)
    assert f.state is FollowState.FOLLOWING
    for g in moves:
        u = f.update(g, t0 + 0.01, False, 5.0)  # wherever the tip is now: the target is the mapping's
        np.testing.assert_allclose(u.target_m, t0 + scale * (g - g0), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(g0=point, t0=point, g_clutch=point, g_release=point, tip_release=point, after=point)
def test_a_clutch_holds_and_its_release_re_anchors_with_no_jump(g0, t0, g_clutch, g_release, tip_release, after):
    f = followed(grip=g0, tip=t0)
    u = f.update(g_clutch, t0, True, 5.0)
    assert u.state is FollowState.CLUTCHED and u.target_m is None
    np.testing.assert_allclose(f.clutch_point_m, g_clutch)
    assert f.update(g_release, t0, True, 5.1).target_m is None  # the grip repositions, the arm holds
    u = f.update(g_release, tip_release, False, 5.2)
    assert u.transition is Transition.CLUTCH_RELEASE
    np.testing.assert_allclose(u.target_m, tip_release)  # the first target after the release is the tip
    u = f.update(after, tip_release, False, 5.3)
    np.testing.assert_allclose(u.target_m, tip_release + (after - g_release), atol=1e-12)


def test_the_scale_changes_only_while_clutched_or_disabled():
    f = FollowMode()
    assert f.set_scale(0.5) == 0.5  # DISABLED
    f.enable()
    with pytest.raises(ScaleChangeRefused, match="ALIGNING"):
        f.set_scale(1.0)
    f = followed()
    with pytest.raises(ScaleChangeRefused, match="FOLLOWING") as e:
        f.set_scale(0.5)
    assert e.value.state is FollowState.FOLLOWING and f.scale == 1.0
    f.update([0.0, 0.0, 0.0], [0.1, 0.0, 0.1], True, 5.0)
    assert f.set_scale(0.25) == 0.25  # CLUTCHED
    u = f.update([0.01, 0.0, 0.0], [0.1, 0.0, 0.1], False, 5.1)  # release: re-anchored at the new scale
    u = f.update([0.03, 0.0, 0.0], [0.1, 0.0, 0.1], False, 5.2)
    np.testing.assert_allclose(u.target_m, [0.1 + 0.25 * 0.02, 0.0, 0.1])
    f.fault("x")
    with pytest.raises(ScaleChangeRefused, match="FAULT"):
        f.set_scale(1.0)


@pytest.mark.parametrize("bad", [0.09, 2.01, 0.0, -1.0, math.nan, math.inf, True, "1"])
def test_a_scale_out_of_range_is_refused_in_every_state(bad):
    with pytest.raises(ScaleOutOfRange):
        FollowMode().set_scale(bad)
    with pytest.raises(FollowConfigError, match="scale"):
        FollowConfig(scale=bad)


def test_a_scale_change_while_disabled_keeps_the_expected_pose_of_the_last_grip():
    f = followed(grip=(0.0, 0.0, 0.0), tip=(0.1, 0.0, 0.1))
    f.update([0.02, 0.0, 0.0], [0.12, 0.0, 0.1], False, 5.0)
    f.disable()
    before = f.expected_tip(np.array([0.02, 0.0, 0.0]))
    f.set_scale(2.0)
    np.testing.assert_allclose(f.expected_tip(np.array([0.02, 0.0, 0.0])), before)


@settings(max_examples=200, deadline=None)
@given(grip=point, clutch=point, k=st.floats(0.0, 100.0), fmax=st.floats(0.0, 2.0))
def test_the_clutch_hold_force_pulls_toward_the_clutch_point_and_is_bounded(grip, clutch, k, fmax):
    f = clutch_hold_force(grip, clutch, k, fmax)
    assert np.linalg.norm(f) <= fmax + 1e-12
    assert np.dot(f, clutch - grip) >= 0.0
    np.testing.assert_allclose(clutch_hold_force(clutch, clutch, k, fmax), 0.0)


def test_while_clutched_the_field_is_off_and_only_the_gentle_hold_is_felt():
    f = followed(FollowConfig(hold_stiffness_n_m=20.0, hold_max_n=0.5))
    assert f.hold_force([0.0, 0.0, 0.0]) is None  # following: the loop renders the field
    f.update([0.0, 0.0, 0.0], [0.1, 0.0, 0.1], True, 5.0)
    np.testing.assert_allclose(f.hold_force([0.01, 0.0, 0.0]), [-0.2, 0.0, 0.0])
    np.testing.assert_allclose(np.linalg.norm(f.hold_force([0.1, 0.0, 0.0])), 0.5)


@pytest.mark.parametrize(
    "bad",
    [dict(still_s=0.0), dict(still_m=math.nan), dict(align_radius_m=-1.0), dict(hold_max_n=-0.1), dict(align_mode="x")],
)
def test_bad_follow_settings_are_refused_by_name(bad):
    with pytest.raises(FollowConfigError, match=next(iter(bad))):
        FollowConfig(**bad)


def handed_over(teleop, q, t=0.0):
    """Operate with the grip held at the tip until the follow mode hands over; returns the time."""
    teleop.follow.enable()
    tip = teleop.solver.robot.tip(q)
    while teleop.follow.state is not FollowState.FOLLOWING:
        s = teleop.operate(tip, q, t)
        assert s.q_request is not None or s.follow.transition is not None
        t += DT
        assert t < 1.0
    return t


def operate_to(teleop, q, grip, t, ticks, clutch=False, press_at=None):
    for i in range(ticks):
        s = teleop.operate(grip, q, t, entry_pressed=(i == press_at), clutch_held=clutch)
        t += DT
        if s.q_request is not None:
            q = s.q_request
    return q, t


@pytest.mark.parametrize("phase", [Phase.FREE, Phase.RCM])
def test_a_clutch_in_each_phase_holds_the_arm_and_the_release_hands_back_without_a_jump(teleop, default_scene, phase):
    robot = default_scene.robot()
    port = default_scene.port.center_m
    q = walk(teleop, default_scene.home_q, port, 600)  # to the port (the absolute path of the procedure)
    if phase is Phase.RCM:
        q = walk(teleop, q, port, 1, press_at=0)
    assert teleop.phase is phase
    t = handed_over(teleop, q)
    axis = robot.tool_axis(q)
    grip0 = robot.tip(q)
    q, t = operate_to(teleop, q, grip0 + 0.004 * axis, t, 100)  # 4 mm along the tool (in, or down outside)
    tip_clutch = robot.tip(q)
    s = teleop.operate(grip0 + 0.004 * axis, q, t, clutch_held=True)
    assert s.follow.state is FollowState.CLUTCHED and s.q_request is None and s.ik_converged and not s.event
    for k in range(50):  # the grip goes back 20 mm while clutched: nothing is requested
        s = teleop.operate(grip0 - 0.02 * axis * k / 49, q, t + k * DT, clutch_held=True)
        assert s.q_request is None
    t += 50 * DT
    s = teleop.operate(grip0 - 0.02 * axis, q, t, clutch_held=False)
    assert s.follow.transition is Transition.CLUTCH_RELEASE
    np.testing.assert_allclose(robot.tip(s.q_request), tip_clutch, atol=1e-4)  # no jump at the release
    q, t = operate_to(teleop, s.q_request, grip0 - 0.02 * axis + 0.003 * axis, t + DT, 100)
    np.testing.assert_allclose(robot.tip(q), tip_clutch + 0.003 * axis, atol=2e-4)  # relative to the release
    assert teleop.phase is phase  # the procedure's phase is the clutch's business no more than before


def test_the_entry_button_keeps_its_rule_while_the_follow_mode_holds(teleop, default_scene):
    port = default_scene.port.center_m
    q = walk(teleop, default_scene.home_q, port, 600)
    teleop.follow.enable()
    s = teleop.operate(port, q, 0.0, entry_pressed=True, clutch_held=True)
    assert s.event == "ENGAGED" and teleop.phase is Phase.RCM and s.q_request is None


def test_a_tick_shorter_than_the_period_moves_the_tip_proportionally_less(teleop, default_scene):
    robot = default_scene.robot()
    q = default_scene.home_q
    tip = robot.tip(q)
    s = teleop.step(tip + [0.05, 0, 0], q, dt_s=0.001)
    assert np.linalg.norm(robot.tip(s.q_request) - tip) == pytest.approx(teleop.max_tip_speed_m_s * 0.001, abs=1e-6)


def _circle_laps(teleop, scene, laps: int) -> np.ndarray:
    """The tip led round the mock hand's circle (20 mm, 5 s a lap) in the free phase, a perfect arm;
    the joints after every lap."""
    from drivers.falcon.mapping import DEFAULT_MAPPING
    from drivers.falcon.node import CIRCLE_PERIOD_S, CIRCLE_RADIUS_M

    teleop.follow.enable()  # ALIGNING: the tip catches up with the grip (a circling grip is never still)
    q = np.asarray(scene.home_q, dtype=float)
    w, r, per_lap = 2 * math.pi / CIRCLE_PERIOD_S, CIRCLE_RADIUS_M, round(CIRCLE_PERIOD_S / teleop.period_s)
    after = []
    for i in range(laps * per_lap + 1):
        t = i * teleop.period_s
        grip = DEFAULT_MAPPING.to_workspace([r * math.sin(w * t), r * (1 - math.cos(w * t)), 0.125])
        step = teleop.operate(grip, q, t)
        assert step.q_request is not None, f"the IK failed at {t:.3f} s"
        q = np.asarray(step.q_request)
        if i % per_lap == 0:
            after.append(q)
    return np.array(after)


def test_a_tip_led_round_a_closed_path_brings_the_joints_back_lap_after_lap(default_scene):
    """The teleoperation IK has the scene's home pose as its rest posture: over ten laps of a circle the
    joints return to where the first lap left them (six laps). The paper's IK alone (no rest posture) is not
    cyclic: the free roll winds joints 4 and 6 up a little every lap (the soak's arm flipped to another
    configuration after some 55 laps)."""
    from twin.teleop import teleop_solver

    port = default_scene.port.center_m
    with_rest = _circle_laps(
        Teleop(teleop_solver(default_scene.robot(), default_scene.limits, default_scene.home_q), port),
        default_scene,
        6,
    )
    alone = _circle_laps(Teleop(RcmSolver(default_scene.robot(), default_scene.limits), port), default_scene, 6)
    assert np.max(np.abs(with_rest[-1] - with_rest[1])) < 2e-3
    assert np.max(np.abs(alone[-1] - alone[1])) > 0.03  # the drift the rest posture removes (0.07 rad)


def _speeds_within(q_from, q_to, dt_s, fraction) -> bool:
    from ik.params import JOINT_SPEED_LIMITS_RAD_S

    step = np.abs(np.asarray(q_to) - np.asarray(q_from))
    return bool(np.all(step <= fraction * np.array(JOINT_SPEED_LIMITS_RAD_S) * dt_s * (1 + 1e-9)))


@pytest.mark.parametrize("shift_m", [(0, 0.01, 0), (0, 0, -0.01), (0, 0.03, 0), (0, 0.05, -0.02), (0.02, 0.02, 0)])
def test_a_grip_beyond_the_arms_reach_slides_the_tool_along_the_edge_and_follows_again_when_it_comes_back(
    default_scene, shift_m
):
    """The mock hand's circle moved up or out by some millimetres asks for tips the arm cannot reach with a
    vertical tool. Before the reach limit the arm stretched (joint 3 at -1.264 rad, the elbow singularity),
    the IK then failed for up to 14 s at a time (the soak's rig restarts: from the stretch a tip that must
    come back inward cannot) and the steps on the way asked for 20 rad/s, which the gate refuses. Now every
    tick requests a step, within half the joints' speed limits, the wrist never passes the reach limit, and
    a grip brought back within reach is followed again."""
    from drivers.falcon.mapping import DEFAULT_MAPPING
    from drivers.falcon.node import CIRCLE_PERIOD_S, CIRCLE_RADIUS_M
    from ik.kinematics import ELBOW_STRETCH_Q3_RAD, wrist_reach_m
    from twin.teleop import ELBOW_MARGIN_RAD, JOINT_SPEED_FRACTION, teleop_solver

    robot = default_scene.robot()
    teleop = Teleop(teleop_solver(robot, default_scene.limits, default_scene.home_q), default_scene.port.center_m)
    teleop.follow.enable()  # ALIGNING, catching up: the circling grip is never still
    q = np.asarray(default_scene.home_q, dtype=float)
    w, r, dt = 2 * math.pi / CIRCLE_PERIOD_S, CIRCLE_RADIUS_M, teleop.period_s
    edge = 0
    ticks = round(1.5 * CIRCLE_PERIOD_S / dt)
    for i in range(ticks):
        t = i * dt
        grip = DEFAULT_MAPPING.to_workspace(np.array([r * math.sin(w * t), r * (1 - math.cos(w * t)), 0.125]) + shift_m)
        step = teleop.operate(grip, q, t)
        assert step.q_request is not None, f"held at {t:.3f} s: {step.event}"
        assert _speeds_within(q, step.q_request, dt, JOINT_SPEED_FRACTION), f"too fast at {t:.3f} s"
        q = np.asarray(step.q_request)
        assert wrist_reach_m(q.tolist()) <= teleop.reach_limit_m + 1e-6
        assert q[2] - ELBOW_STRETCH_Q3_RAD >= ELBOW_MARGIN_RAD - 1e-3
        edge += step.event.startswith("REACH_LIMIT")
    assert edge > 0, "the grip never went beyond the reach: the case tests nothing"
    home_tip = robot.tip(default_scene.home_q)
    far = float(np.linalg.norm(robot.tip(q) - home_tip))
    back = round(far / teleop.max_tip_speed_m_s / dt) + 250
    for i in range(back):
        step = teleop.operate(home_tip, q, ticks * dt + i * dt)
        assert step.q_request is not None, step.event
        q = np.asarray(step.q_request)
    assert np.linalg.norm(robot.tip(q) - home_tip) < 1e-5


def test_a_step_too_fast_for_the_joints_is_shortened_to_their_speed_fraction(default_scene):
    robot = default_scene.robot()
    teleop = Teleop(RcmSolver(robot, default_scene.limits), default_scene.port.center_m, joint_speed_fraction=0.01)
    q = np.asarray(default_scene.home_q, dtype=float)
    tip = robot.tip(q)
    step = teleop.step(tip + [0.0, 0.0, 0.01], q)
    assert step.q_request is not None and _speeds_within(q, step.q_request, teleop.period_s, 0.01)
    moved = float(np.linalg.norm(robot.tip(step.q_request) - tip))
    assert 0 < moved < 0.5 * teleop.max_tip_speed_m_s * teleop.period_s  # shorter than the speed cap's step


class _JumpingSolver:
    """A solver whose answers are 0.2 rad away on joint 1 whatever the target: a branch jump."""

    def __init__(self, solver):
        self.robot, self._solver = solver.robot, solver

    def solve_free(self, target, q0):
        r = self._solver.solve_free(target, q0)
        return dataclasses.replace(r, q=np.asarray(q0, dtype=float) + [0.2, 0, 0, 0, 0, 0])


def test_a_step_that_stays_too_fast_when_shortened_is_taken_in_part_at_the_speed_fraction(default_scene):
    from twin.teleop import JOINT_SPEED_FRACTION

    solver = _JumpingSolver(RcmSolver(default_scene.robot(), default_scene.limits))
    teleop = Teleop(solver, default_scene.port.center_m)
    q = np.asarray(default_scene.home_q, dtype=float)
    step = teleop.step(default_scene.robot().tip(q) + [0.0, 0.0, 0.001], q)
    assert step.event.startswith("SPEED_LIMIT:") and step.event.endswith("taken in part")
    assert _speeds_within(q, step.q_request, teleop.period_s, JOINT_SPEED_FRACTION)
    dq = np.asarray(step.q_request) - q
    assert dq[0] == pytest.approx(JOINT_SPEED_FRACTION * 150 * math.pi / 180 * teleop.period_s) and not dq[1:].any()


def test_a_measured_pose_off_the_vertical_is_brought_back_at_the_speed_fraction_not_held(default_scene):
    """After a re-base the twin teleoperates from the measured arm, which may be a little off what the IK
    holds (here joint 5 by 0.2 degrees: the tool tilted). The free phase's first solve corrects the tilt at
    once; the shortened tip step cannot make that slower, so the correction is taken in part, every tick,
    until the tool is vertical again (the soak's rigs held for good when it was refused instead)."""
    from twin.teleop import JOINT_SPEED_FRACTION, teleop_solver

    robot = default_scene.robot()
    teleop = Teleop(teleop_solver(robot, default_scene.limits, default_scene.home_q), default_scene.port.center_m)
    q = np.asarray(default_scene.home_q, dtype=float) + [0, 0, 0, 0, math.radians(0.2), 0]
    target = robot.tip(q)
    partial = 0
    for _ in range(50):
        step = teleop.step(target, q)
        assert step.q_request is not None and _speeds_within(q, step.q_request, teleop.period_s, JOINT_SPEED_FRACTION)
        partial += step.event.startswith("SPEED_LIMIT:")
        q = np.asarray(step.q_request)
    assert partial > 0
    np.testing.assert_allclose(robot.tool_axis(q), [0.0, 0.0, -1.0], atol=1e-6)


def test_in_the_rcm_phase_a_step_that_would_stretch_the_arm_past_its_reach_is_held(teleop, default_scene):
    from ik.kinematics import wrist_reach_m

    port = default_scene.port.center_m
    q = walk(teleop, default_scene.home_q, port, 600)
    q = walk(teleop, q, port, 1, press_at=0)
    assert teleop.phase is Phase.RCM
    q = walk(teleop, q, port + [0.0, 0.0, -0.03], 700)  # 30 mm in
    teleop.reach_limit_m = wrist_reach_m(np.asarray(q).tolist()) + 5e-4  # the edge half a millimetre away
    held = 0
    for _ in range(600):  # the tip toward the robot: the shaft pivots, the wrist moves out
        step = teleop.step(port + [-0.04, 0.0, -0.03], q)
        if step.q_request is None:
            assert step.event.startswith("REACH_LIMIT:")
            held += 1
            continue
        q = step.q_request
        assert wrist_reach_m(np.asarray(q).tolist()) <= teleop.reach_limit_m + 1e-4 + 1e-9
    assert held > 0


@settings(max_examples=300, deadline=None)
@given(
    expected=st.tuples(*[st.floats(-0.3, 0.4)] * 3),
    limit=st.floats(0.2, 0.26),
    k=st.floats(0.0, 500.0),
    fmax=st.floats(0.0, 5.0),
)
def test_the_reach_wall_is_zero_within_the_reach_and_a_bounded_spring_back_beyond_it(expected, limit, k, fmax):
    from ik.kinematics import SHOULDER_M
    from twin.teleop import reach_wall_force

    tip, wrist = np.array([0.19, -0.03, 0.17]), np.array([0.12, -0.02, 0.32])  # the home pose's, roughly
    f = np.array(reach_wall_force(expected, tip, wrist, limit, k, fmax))
    radial = wrist + np.asarray(expected) - tip - np.asarray(SHOULDER_M)
    excess = float(np.linalg.norm(radial)) - limit
    if excess <= 0:
        assert not f.any()
        return
    assert np.linalg.norm(f) == pytest.approx(min(k * excess, fmax), rel=1e-9, abs=1e-12)
    if np.linalg.norm(f) > 1e-9:
        np.testing.assert_allclose(f / np.linalg.norm(f), -radial / np.linalg.norm(radial), atol=1e-9)


def test_the_rcm_phase_has_no_reach_wall(teleop, default_scene):
    port = default_scene.port.center_m
    q = walk(teleop, default_scene.home_q, port, 600)
    q = walk(teleop, q, port, 1, press_at=0)
    teleop.follow.enable()
    teleop.reach_limit_m = 0.1  # every wrist beyond it
    step = teleop.operate(port + [0.0, 0.0, -0.001], q, 0.0)
    assert teleop.phase is Phase.RCM and step.wall_force_n == (0.0, 0.0, 0.0)


def _gate_collar(scene):
    """The gate's own exact collar check (twin.gate.geometry), the judge of COLLISION_PORT."""
    from twin.gate.geometry import CollarCheck, CollarTube

    port = scene.port
    tube = CollarTube.from_mesh(scene.port_mesh.mesh, port.center_m, port.axis, port.radius_m)
    return CollarCheck(tube, scene.tool_length_m, 0.5 * scene.tool_diameter_m)


def _direction(tilt_rad, azimuth_rad, axis):
    n = np.asarray(axis, dtype=float)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    side = math.cos(azimuth_rad) * a + math.sin(azimuth_rad) * b
    return math.cos(tilt_rad) * n + math.sin(tilt_rad) * side


@settings(max_examples=400, deadline=None)
@given(
    tilt=st.floats(0.0, 1.2),
    azimuth=st.floats(-math.pi, math.pi),
    off=st.tuples(st.floats(-0.003, 0.003), st.floats(-0.003, 0.003)),
    depth=st.floats(0.001, 0.12),
)
def test_a_shaft_the_bore_calls_clear_never_cuts_into_the_collar_by_the_gates_own_check(
    default_scene, tilt, azimuth, off, depth
):
    """The RCM phase's bore (twin.teleop.Bore) is conservative against the gate's exact collar check:
    whatever it lets the target shaping keep, the gate does not refuse for COLLISION_PORT. Pivots anywhere
    the entry button accepts (within 3 mm of the port centre on the skin)."""
    from twin.teleop import Bore

    bore = Bore.of_port(default_scene.port, default_scene.tool_diameter_m)
    n = np.asarray(default_scene.port.axis)
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    pivot = np.asarray(default_scene.port.center_m) + off[0] * a + off[1] * np.cross(n, a)
    u = _direction(tilt, azimuth, n)
    if bore.clear(pivot.tolist(), u.tolist()):
        root = pivot - (default_scene.tool_length_m - depth) * u
        assert _gate_collar(default_scene).penetration(root.tolist(), u.tolist()) is None


def test_the_bore_allows_the_tilt_the_collar_allows_on_the_axis_within_its_margin(default_scene):
    """On the axis the bore is exact: the largest clear tilt is where the shaft's edge meets the bore on
    the collar's top face, less the 0.1 mm margin (about 49.7 degrees on the default port)."""
    from twin.teleop import Bore

    bore = Bore.of_port(default_scene.port, default_scene.tool_diameter_m)
    pivot = list(default_scene.port.center_m)
    lo, hi = 0.0, 1.4
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if bore.clear(pivot, _direction(mid, 0.3, bore.axis).tolist()) else (lo, mid)
    h, r, R = bore.collar_length_m, bore.tool_radius_m, bore.radius_m - bore.margin_m
    assert h * math.tan(lo) + r / math.cos(lo) == pytest.approx(R, abs=1e-9)
    root = np.asarray(pivot) - 0.1 * _direction(lo + 0.01, 0.3, bore.axis)
    assert _gate_collar(default_scene).penetration(root.tolist(), _direction(lo + 0.01, 0.3, bore.axis).tolist())


@settings(max_examples=200, deadline=None)
@given(tilt=st.floats(0.0, 1.4), azimuth=st.floats(-math.pi, math.pi), depth=st.floats(0.001, 0.12))
def test_a_target_past_the_bore_is_brought_back_into_it_at_the_same_depth_and_azimuth(
    default_scene, tilt, azimuth, depth
):
    """Its offset across the port axis is shortened (never lengthened), its depth along the axis kept:
    the tool stays at the steepest tilt the bore allows at the depth the trainee asks for. A sideways
    motion at the entry therefore does not push the tool in."""
    from twin.teleop import Bore

    bore = Bore.of_port(default_scene.port, default_scene.tool_diameter_m)
    pivot = np.asarray(default_scene.port.center_m)
    n = np.asarray(bore.axis)
    target = pivot + depth * _direction(tilt, azimuth, bore.axis)
    shaped = bore.within(pivot, target)
    d, e = target - pivot, shaped - pivot
    assert np.dot(e, n) == pytest.approx(np.dot(d, n), abs=1e-12)
    assert bore.clear(pivot.tolist(), (e / np.linalg.norm(e)).tolist())
    if bore.clear(pivot.tolist(), (d / np.linalg.norm(d)).tolist()):
        np.testing.assert_array_equal(shaped, target)
    else:
        a_d, a_e = d - np.dot(d, n) * n, e - np.dot(e, n) * n
        assert np.linalg.norm(a_e) < np.linalg.norm(a_d)
        if np.linalg.norm(a_e) > 1e-9:  # the same azimuth
            np.testing.assert_allclose(a_e / np.linalg.norm(a_e), a_d / np.linalg.norm(a_d), atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(tilt=st.floats(math.pi / 2, math.pi), azimuth=st.floats(-math.pi, math.pi), depth=st.floats(0.001, 0.12))
def test_a_target_out_of_the_body_is_never_shaped_into_it(default_scene, tilt, azimuth, depth):
    """A target at or above the entry (the trainee pulling the tool out, with any sideways part) is left as
    it is: tilting it 'back into the bore' would turn pulling out into pushing in."""
    from twin.teleop import Bore

    bore = Bore.of_port(default_scene.port, default_scene.tool_diameter_m)
    pivot = np.asarray(default_scene.port.center_m)
    target = pivot + depth * _direction(tilt, azimuth, bore.axis)
    np.testing.assert_array_equal(bore.within(pivot, target), target)


def test_in_the_rcm_phase_pulling_the_tool_out_sideways_takes_it_out(teleop, default_scene):
    from twin.teleop import Bore

    robot = default_scene.robot()
    port = default_scene.port.center_m
    teleop.bore = Bore.of_port(default_scene.port, default_scene.tool_diameter_m)
    q = walk(teleop, default_scene.home_q, port, 600)
    q = walk(teleop, q, port, 1, press_at=0)
    q = walk(teleop, q, port + [0.0, 0.0, -0.02], 500)  # 20 mm in
    q = walk(teleop, q, port + [0.01, 0.0, 0.02], 1500)  # out and to the side
    assert robot.tip(q)[2] > port[2]  # out of the body


def test_a_trainee_heading_for_the_upper_stone_slides_along_the_bore_instead_of_being_refused_by_the_collar(
    default_scene, safety_gate, world
):
    """The upper stone is reached with a steep tool; the simulated trainee tilts it at a shallow depth.
    Before the bore shaping the gate refused 1812 steps (COLLISION_PORT) and the tool stuck at 50 degrees;
    now the target is brought back into the bore, nothing is refused and the stone is reached."""
    from twin.rehearsal import run_rehearsal

    r = run_rehearsal(default_scene, safety_gate, world, None, "stone_upper", haptics=False, rate_hz=250.0)
    assert r.reject_codes.get("COLLISION_PORT", 0) == 0, r.reject_codes
    assert r.score.reached_goal
