"""Falcon kinematics against falcon-protocol.md section 4.7, plus round trips and derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.falcon import kinematics as kin

IK_VECTORS = [
    ((0, 0, 0.075), (-18.3195,) * 3, (-1463.43,) * 3),
    ((0, 0, 0.110), (16.1880,) * 3, (-516.32,) * 3),
    ((0, 0, 0.125), (27.7093,) * 3, (-200.10,) * 3),
    ((0, 0, 0.1346), (34.9981,) * 3, (-0.05,) * 3),
    ((0, 0, 0.150), (47.2433,) * 3, (336.03,) * 3),
    ((0, 0, 0.175), (73.4648,) * 3, (1055.72,) * 3),
    ((0.03, 0, 0.11), (26.6885, -1.2173, 33.9661), (-228.12, -994.03, -28.38)),
    ((0, 0.03, 0.11), (-0.9032, 25.5434, 34.7745), (-985.41, -259.55, -6.19)),
    ((-0.03, -0.03, 0.11), (38.2011, 39.6410, -7.1521), (87.86, 127.38, -1156.92)),
    ((0.02, -0.01, 0.12), (35.5680, 11.4925, 30.3487), (15.59, -645.20, -127.66)),
]

FK_VECTORS = [
    ((0, 0, 0), (0, 0, 0.134602)),
    ((-516, -516, -516), (0, 0, 0.110015)),
    ((336, 336, 336), (0, 0, 0.149999)),
    ((-228, -994, -28), (0.030011, 0.000007, 0.110005)),
    ((88, 127, -1157), (-0.029984, -0.030011, 0.109996)),
    ((1000, -500, 200), (0.035258, -0.046108, 0.129327)),
]

# position, force, libnifalcon as shipped (Jacobian bug), corrected Jacobian
FORCE_VECTORS = [
    ((0, 0, 0.11), (0, 0, 1), (-323, -323, -323), (-241, -241, -241)),
    ((0, 0, 0.11), (1, 0, 0), (-154, 527, -372), (-154, 527, -372)),
    ((0, 0, 0.11), (0, 1, 0), (519, -125, -393), (519, -125, -393)),
    ((0, 0, 0.11), (0, 0, -10), (3239,) * 3, (2418,) * 3),
    ((0, 0, 0.11), (5, -3, 2), (-2980, 2365, -1328), (-2816, 2529, -1163)),
    ((0, 0, 0.1346), (0, 0, 1), (-311,) * 3, (-249,) * 3),
    ((0.02, -0.01, 0.12), (0, 0, -10), (1921, 4537, 2632), (1545, 3649, 2117)),
    ((0.02, -0.01, 0.12), (5, -3, 2), (-3330, 1578, -1458), (-3127, 2057, -1180)),
]

ball = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: 0.05 < math.hypot(*v) <= 1.0)


def in_ball(v, radius=0.04):
    return np.array(kin.WORKSPACE_CENTER_M) + radius * np.asarray(v)


@pytest.mark.parametrize("pos, theta_deg, enc", IK_VECTORS)
def test_inverse_kinematics_matches_reference_angles_and_encoder_counts(pos, theta_deg, enc):
    legs = kin.inverse_kinematics(pos)
    np.testing.assert_allclose(np.degrees(legs.theta1), theta_deg, atol=1e-4)
    np.testing.assert_allclose(kin.position_to_encoders(pos), enc, atol=0.01)


def test_shin_angle_on_the_z_axis_is_91_068_degrees_for_every_leg():
    for z in (0.075, 0.11, 0.175):
        np.testing.assert_allclose(np.degrees(kin.inverse_kinematics((0, 0, z)).theta3), 91.068, atol=1e-3)


def test_encoder_to_angle_conversion_matches_reference_examples():
    np.testing.assert_allclose(
        np.degrees(kin.encoder_to_theta([0, 1000, -1000])), [35.0, 71.43466, -1.43466], atol=1e-5
    )
    assert kin.DEG_PER_COUNT == pytest.approx(0.036434659, abs=1e-9)
    np.testing.assert_allclose(
        kin.theta_to_encoder(kin.encoder_to_theta([-1463, 0, 1055])), [-1463, 0, 1055], atol=1e-9
    )


@pytest.mark.parametrize("enc, expected", FK_VECTORS)
def test_forward_kinematics_finds_the_exact_solution_from_integer_encoders(enc, expected):
    r = kin.ForwardKinematics().solve_encoders(enc)
    assert r.converged and r.residual_rad < 1e-9
    np.testing.assert_allclose(r.position_m, expected, atol=1.5e-6)  # reference rounds to 1e-6 m


def test_home_position_is_encoder_zero():
    r = kin.forward_kinematics(kin.encoder_to_theta([0, 0, 0]))
    np.testing.assert_allclose(r.position_m, (0, 0, 0.1346), atol=5e-4)


@settings(max_examples=150, deadline=None)
@given(ball)
def test_fk_inverts_ik_anywhere_in_the_40mm_ball(v):
    p = in_ball(v)
    r = kin.ForwardKinematics().solve(kin.arm_angles(p))
    assert r.converged and r.residual_rad < 1e-9
    np.testing.assert_allclose(r.position_m, p, atol=1e-8)


def test_warm_started_fk_tracks_a_moving_grip_in_one_or_two_newton_steps():
    fk = kin.ForwardKinematics()
    cold = fk.solve(kin.arm_angles((0.01, 0.0, 0.12)))
    its = []
    for i in range(1, 200):
        p = np.array([0.01 + 0.02 * math.sin(i / 30), 0.015 * math.cos(i / 40), 0.12 + 0.01 * math.sin(i / 25)])
        r = fk.solve(kin.arm_angles(p))
        assert r.converged
        np.testing.assert_allclose(r.position_m, p, atol=1e-8)
        its.append(r.iterations)
    # the first call jumps 15 mm; after that each 1 kHz-sized step needs few Newton steps
    assert max(its[1:]) <= 3
    assert np.median(its) <= 2 < cold.iterations


def test_fk_of_unreachable_angles_reports_failure_and_keeps_the_last_position():
    fk = kin.ForwardKinematics()
    good = fk.solve(kin.arm_angles((0.0, 0.0, 0.12)))
    bad = fk.solve([3.0, -3.0, 3.0])
    assert not bad.converged
    np.testing.assert_array_equal(bad.position_m, good.position_m)


@settings(max_examples=60, deadline=None)
@given(ball)
def test_angle_jacobian_matches_finite_differences_of_the_ik(v):
    p = in_ball(v)
    m = kin.angle_jacobian(p)
    h = 1e-7
    fd = np.column_stack([(kin.arm_angles(p + h * e) - kin.arm_angles(p - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(m, fd, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(kin.jacobian(p) @ m, np.eye(3), atol=1e-9)


def test_corrected_third_column_at_the_reference_point():
    # section 4.5: 13.785 rad/m at (0, 0, 0.11), libnifalcon's buggy column gives 10.29
    np.testing.assert_allclose(kin.angle_jacobian((0, 0, 0.11))[:, 2], 13.785, atol=1e-3)
    assert _buggy_m((0, 0, 0.11))[0, 2] == pytest.approx(10.29, abs=0.01)


def _buggy_m(p):
    """libnifalcon's Jacobian as shipped: third column sin(theta2)*sin(theta2)/D (its known bug)."""
    legs = kin.inverse_kinematics(p)
    rows = []
    for i in range(3):
        t1, t2, t3 = legs.theta1[i], legs.theta2[i], legs.theta3[i]
        d = -kin.A * math.sin(t3) * (math.sin(t1) * math.cos(t2) - math.sin(t2) * math.cos(t1))
        cp, sp = math.cos(kin.PHI[i]), math.sin(kin.PHI[i])
        rows.append(
            [
                (cp * math.cos(t2) * math.sin(t3) - sp * math.cos(t3)) / d,
                (sp * math.cos(t2) * math.sin(t3) + cp * math.cos(t3)) / d,
                math.sin(t2) * math.sin(t2) / d,
            ]
        )
    return np.array(rows)


@pytest.mark.parametrize("pos, force, shipped, corrected", FORCE_VECTORS)
def test_force_to_motor_commands_matches_reference_with_the_corrected_jacobian(pos, force, shipped, corrected):
    mc = kin.motor_commands(pos, force, max_force_n=100.0)
    assert mc.commands == corrected
    assert not mc.force_limited and not mc.command_limited
    # the same arithmetic with libnifalcon's column reproduces the "as shipped" vector
    tau = np.linalg.inv(_buggy_m(pos)).T @ np.asarray(force, float)
    assert tuple(int(-10000 * t) for t in tau) == shipped


def test_positive_z_force_gives_negative_commands():
    assert all(c < 0 for c in kin.motor_commands((0, 0, 0.12), (0, 0, 2)).commands)


def test_force_above_the_safe_maximum_is_scaled_to_it_keeping_direction():
    mc = kin.motor_commands((0.01, 0.0, 0.12), (30.0, -40.0, 0.0))
    assert mc.force_limited
    assert np.linalg.norm(mc.force_n) == pytest.approx(kin.DEFAULT_MAX_FORCE_N)
    np.testing.assert_allclose(mc.force_n / np.linalg.norm(mc.force_n), [0.6, -0.8, 0.0])


def test_commands_beyond_4095_are_scaled_together_preserving_direction():
    pos, force = (0.02, -0.01, 0.12), (0, 0, -20)
    free = kin.motor_commands(pos, force, max_force_n=100.0, max_command=32767)
    mc = kin.motor_commands(pos, force, max_force_n=100.0)
    assert mc.command_limited and max(abs(c) for c in mc.commands) in (4094, 4095)
    ratio = np.array(mc.commands) / np.array(free.commands)
    np.testing.assert_allclose(ratio, ratio[0], atol=1e-3)


@settings(max_examples=80, deadline=None)
@given(ball, st.tuples(*[st.floats(-8, 8)] * 3))
def test_force_from_commands_inverts_the_force_mapping(v, force):
    p = in_ball(v, 0.035)
    f = np.asarray(force)
    if np.linalg.norm(f) > 8.0:
        f = f * (8.0 / np.linalg.norm(f))
    mc = kin.motor_commands(p, f, max_command=32767)
    back = kin.force_from_commands(p, mc.commands)
    # truncation to whole counts costs at most 1 count per motor
    bound = np.abs(kin.angle_jacobian(p).T).sum(axis=1) / kin.COUNTS_PER_NM
    assert np.all(np.abs(back - mc.force_n) <= bound + 1e-12)


@pytest.mark.parametrize("bad", [(0, 0, 0.5), (0.2, 0, 0.1), (0.1, 0.1, 0.3)])
def test_unreachable_position_raises_out_of_workspace(bad):
    with pytest.raises(kin.OutOfWorkspace, match="no"):
        kin.inverse_kinematics(bad)


@pytest.mark.parametrize("bad", [(math.nan, 0, 0.1), (0, 0), "abc"])
def test_non_finite_or_misshapen_input_is_refused(bad):
    with pytest.raises((kin.KinematicsError, ValueError)):
        kin.inverse_kinematics(bad)
    with pytest.raises(kin.KinematicsError):
        kin.motor_commands((0, 0, 0.12), (math.inf, 0, 0))
