"""Teleoperation phases (section 4.4) and the sheath-like shaping of the operator's target."""

from __future__ import annotations

import numpy as np
import pytest

from ik import RcmSolver
from twin.teleop import Phase, Teleop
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
