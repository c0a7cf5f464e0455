"""Forward kinematics and the analytic task Jacobian of the Meca500 (eqs. 1-9)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik import DEFAULT_LIMITS, Meca500
from ik.kinematics import frame_poses
from ik.params import MDH, TOOL_ALPHA_RAD, ZERO_POSE_FLANGE_M

from .conftest import random_q_in_limits


def _rotx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rotz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def independent_fk(q, tool_length):
    """Product of elementary MDH matrices, written independently of ik.kinematics."""
    T = np.eye(4)
    for i, row in enumerate(MDH):
        T = (
            T
            @ _rotx(row.alpha_rad)
            @ _trans(row.a_m, 0, 0)
            @ _rotz(q[i] + row.theta_offset_rad)
            @ _trans(0, 0, row.d_m)
        )
    flange = T.copy()
    tip = T @ _rotx(TOOL_ALPHA_RAD) @ _trans(0, 0, -tool_length)
    return flange, tip


q_strategy = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(
    lambda u: (
        DEFAULT_LIMITS.lower_array + (np.array(u) + 1) / 2 * (DEFAULT_LIMITS.upper_array - DEFAULT_LIMITS.lower_array)
    )
)


def test_zero_pose_flange_is_the_documented_meca500_zero_pose(robot):
    np.testing.assert_allclose(robot.flange(np.zeros(6))[:3, 3], ZERO_POSE_FLANGE_M, atol=1e-12)


def test_tool_tip_is_tool_length_from_the_flange_perpendicular_to_its_axis(robot):
    q = np.array([0.2, -0.3, 0.4, 0.5, -0.6, 0.7])
    F = robot.flange(q)
    tip = robot.tip(q)
    assert np.linalg.norm(tip - F[:3, 3]) == pytest.approx(robot.tool_length, abs=1e-12)
    assert abs(np.dot(tip - F[:3, 3], F[:3, 2])) < 1e-12  # perpendicular to the flange (z6) axis


@settings(max_examples=200, deadline=None)
@given(q=q_strategy)
def test_fk_matches_an_independent_product_of_mdh_matrices(q):
    robot = Meca500(tool_length=0.150)
    flange, tip = independent_fk(q, 0.150)
    np.testing.assert_allclose(robot.flange(q), flange, atol=1e-12)
    np.testing.assert_allclose(robot.tip(q), tip[:3, 3], atol=1e-12)
    frames = robot.frames(q)
    assert len(frames) == 8
    np.testing.assert_allclose(frames[6], flange, atol=1e-12)
    np.testing.assert_allclose(frames[7][:3, 3], tip[:3, 3], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(q=q_strategy)
def test_frames_are_the_one_scalar_fk_chain_and_every_frame_matches_the_independent_product(q):
    robot = Meca500(tool_length=0.150)
    frames = robot.frames(q)
    # bit for bit the chain the IK and the gate use (frames 0..6; the tool-tip frame is checked below)
    for T, (R, o) in zip(frames[:7], frame_poses(q.tolist()), strict=True):
        assert T[:3, :3].ravel().tolist() == list(R) and T[:3, 3].tolist() == list(o)
        assert T[3].tolist() == [0.0, 0.0, 0.0, 1.0]
    T = np.eye(4)
    for i, row in enumerate(MDH):
        T = (
            T
            @ _rotx(row.alpha_rad)
            @ _trans(row.a_m, 0, 0)
            @ _rotz(q[i] + row.theta_offset_rad)
            @ _trans(0, 0, row.d_m)
        )
        np.testing.assert_allclose(frames[i + 1], T, atol=1e-12)
    _, tip = independent_fk(q, 0.150)
    np.testing.assert_allclose(frames[7], tip, atol=1e-12)
    np.testing.assert_allclose(frames[7][:3, 3], robot.tip(q), atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(q=q_strategy, d=st.floats(0.0, 0.15))
def test_point_on_tool_lies_on_the_shaft_at_distance_d(q, d):
    robot = Meca500()
    p = robot.point_on_tool(q, d)
    o6 = robot.flange(q)[:3, 3]
    np.testing.assert_allclose(p, o6 + d * robot.tool_axis(q), atol=1e-12)


def test_analytic_jacobian_matches_finite_differences_at_random_configurations(robot):
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(200):
        q = random_q_in_limits(rng)
        dc = rng.uniform(0.0, robot.tool_length)
        J = robot.task_jacobian(q, dc)
        Jfd = np.empty((6, 6))
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            Jfd[:, i] = (robot.task(q + dq, dc) - robot.task(q - dq, dc)) / (2 * h)
        np.testing.assert_allclose(J, Jfd, atol=1e-8)


def test_task_jacobian_has_rank_five_because_roll_about_the_tool_is_free(robot):
    rng = np.random.default_rng(3)
    q = random_q_in_limits(rng, margin_fraction=0.2)
    s = np.linalg.svd(robot.task_jacobian(q, 0.05), compute_uv=False)
    assert s[4] > 1e-4 and s[5] < 1e-9


@pytest.mark.parametrize(
    "bad", [np.zeros(5), np.zeros((6, 1)), [0, 0, 0, 0, 0, float("nan")], [0, 0, 0, float("inf"), 0, 0]]
)
def test_fk_rejects_wrong_shape_or_non_finite_joints(robot, bad):
    with pytest.raises(ValueError, match="q"):
        robot.tip(bad)


@pytest.mark.parametrize("length", [0.0, -0.1, float("nan")])
def test_tool_length_must_be_positive(length):
    with pytest.raises(ValueError, match="tool_length"):
        Meca500(tool_length=length)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-3.0, 3.0)] * 6), min_size=1, max_size=300))
def test_remembered_frame_poses_are_the_chains_own_for_every_q_however_many_were_asked(qs):
    """The shared FK memo (the gate, the teleoperation and the observers ask for the same q) gives
    exactly what the chain computes, for lists, tuples and arrays, past its size too."""
    from ik.kinematics import cached_frame_poses, frame_poses

    for q in qs:
        want = frame_poses(q)
        assert cached_frame_poses(q) == want
        assert cached_frame_poses(list(q)) == want
        assert cached_frame_poses(np.array(q)) == want


@settings(max_examples=60, deadline=None)
@given(st.tuples(*[st.floats(-3.0, 3.0)] * 6))
def test_the_tip_as_a_tuple_is_the_tip_of_the_chain_and_refuses_what_tip_refuses(q):
    robot = Meca500()
    got = robot.tip_xyz(q)
    assert type(got) is tuple and len(got) == 3
    np.testing.assert_allclose(got, robot.tip(q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(robot.tip_xyz(np.array(q)), robot.tip(np.array(q)), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        robot.tip_xyz((*q[:5], float("nan")))


@settings(max_examples=200, deadline=None)
@given(q=q_strategy)
def test_the_wrist_reach_is_the_law_of_cosines_of_the_elbow_alone_and_never_beyond_the_stretch(q):
    """The shoulder-to-wrist distance depends on joint 3 only (the table has no shoulder offset), it is
    the independent product's wrist centre (frame 4), and it peaks at the stretched arm."""
    from ik.kinematics import (
        ELBOW_STRETCH_Q3_RAD,
        SHOULDER_M,
        WRIST_REACH_MAX_M,
        wrist_reach_limit_m,
        wrist_reach_m,
    )

    T = np.eye(4)
    for i, row in enumerate(MDH[:4]):  # frame 4, where joints 4-6 meet
        link = _rotx(row.alpha_rad) @ _trans(row.a_m, 0, 0) @ _rotz(q[i] + row.theta_offset_rad)
        T = T @ link @ _trans(0, 0, row.d_m)
    wrist = T[:3, 3]
    assert wrist_reach_m(q) == pytest.approx(float(np.linalg.norm(wrist - np.array(SHOULDER_M))), abs=1e-12)
    bend = abs(math.remainder(q[2] - ELBOW_STRETCH_Q3_RAD, 2 * math.pi))
    assert wrist_reach_m(q) == pytest.approx(wrist_reach_limit_m(bend), abs=1e-12)
    assert wrist_reach_m(q) <= WRIST_REACH_MAX_M + 1e-12
    stretched = list(q)
    stretched[2] = ELBOW_STRETCH_Q3_RAD
    assert wrist_reach_m(stretched) == pytest.approx(WRIST_REACH_MAX_M, abs=1e-12)


@pytest.mark.parametrize("bad", [-0.1, 3.2, float("nan")])
def test_a_reach_limit_needs_an_elbow_margin_between_zero_and_pi(bad):
    from ik.kinematics import wrist_reach_limit_m

    with pytest.raises(ValueError, match="elbow_margin_rad"):
        wrist_reach_limit_m(bad)
