"""The RCM-constrained inverse kinematics (eqs. 10-18) and its failure modes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik import DEFAULT_LIMITS, MODIFIED_LIMITS, Meca500, RcmSolver
from ik.tracking import FIG5_ENTRY_M, UPRIGHT_GUESS_Q

from .conftest import random_q_in_limits

ENTRY = np.array(FIG5_ENTRY_M)


def shaft_distance(robot, q, point):
    """Independent check: distance from ``point`` to the tool segment, from FK."""
    a = robot.flange(q)[:3, 3]
    b = robot.tip(q)
    t = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0, 1)
    return float(np.linalg.norm(point - (a + t * (b - a))))


def test_phase3_round_trip_reaches_random_reachable_targets(robot, solver):
    rng = np.random.default_rng(11)
    n, ok = 100, 0
    for _ in range(n):
        q_true = random_q_in_limits(rng, margin_fraction=0.1)
        dc = rng.uniform(0.02, 0.14)
        tip, rcm = robot.tip(q_true), robot.point_on_tool(q_true, dc)
        res = solver.solve(tip, rcm, q_true + rng.normal(0.0, 0.2, 6))
        if res.converged:
            ok += 1
            assert np.linalg.norm(robot.tip(res.q) - tip) < 1e-6
            assert shaft_distance(robot, res.q, rcm) < 1e-6
            assert res.tip_error < 1e-6 and res.rcm_error < 1e-6
    assert ok >= 90, f"only {ok}/{n} round trips converged"


def test_phase1_keeps_the_tool_vertical_with_the_tip_down(robot, solver):
    rng = np.random.default_rng(12)
    for _ in range(30):
        target = ENTRY + rng.uniform([-0.03, -0.03, 0.0], [0.03, 0.03, 0.06])
        res = solver.solve_free(target, UPRIGHT_GUESS_Q)
        assert res.converged, res
        np.testing.assert_allclose(robot.tip(res.q), target, atol=1e-6)
        np.testing.assert_allclose(robot.tool_axis(res.q), [0, 0, -1], atol=1e-5)


def test_cold_solve_from_the_zero_pose_mostly_succeeds_thanks_to_the_step_bound(robot, solver):
    rng = np.random.default_rng(13)
    n = 60
    ok = sum(
        solver.solve(robot.tip(q), robot.point_on_tool(q, 0.08), np.zeros(6)).converged
        for q in (random_q_in_limits(rng, margin_fraction=0.1) for _ in range(n))
    )
    unbounded = RcmSolver(robot, max_task_step_m=10.0)
    rng = np.random.default_rng(13)
    ok_unbounded = sum(
        unbounded.solve(robot.tip(q), robot.point_on_tool(q, 0.08), np.zeros(6)).converged
        for q in (random_q_in_limits(rng, margin_fraction=0.1) for _ in range(n))
    )
    assert ok >= 0.7 * n
    assert ok > ok_unbounded


def test_a_cold_solve_from_zero_with_restarts_reaches_at_least_99_percent_of_targets(robot, solver):
    """As bench/bench_ik.py defines cold (q = 0, tip and the tool point 80 mm from frame 6 of a random
    in-limit configuration), with other targets than the bench's: solve_cold restarts from its seeds."""
    rng = np.random.default_rng(14)
    n, ok, single = 300, 0, 0
    for _ in range(n):
        q = random_q_in_limits(rng, margin_fraction=0.1)
        tip, c = robot.tip(q), robot.point_on_tool(q, 0.08)
        single += solver.solve(tip, c, np.zeros(6)).converged
        r = solver.solve_cold(tip, c, np.zeros(6))
        if r.converged:
            ok += 1
            assert np.linalg.norm(robot.tip(r.q) - tip) < 1e-6 and shaft_distance(robot, r.q, c) < 1e-6
            assert DEFAULT_LIMITS.contains(r.q, strict=True)
    assert ok >= 0.99 * n, f"{ok}/{n} cold solves converged"
    assert ok > single  # the restarts are what makes the difference


def test_a_cold_solve_that_converges_from_its_start_is_the_plain_solve(robot):
    a, b = RcmSolver(robot), RcmSolver(robot)
    q = np.array([0.2, 0.3, -0.2, 0.1, 0.4, 0.0])
    tip, c = robot.tip(q), robot.point_on_tool(q, 0.08)
    ra, rb = a.solve(tip, c, q + 0.05), b.solve_cold(tip, c, q + 0.05)
    assert ra.converged and rb.converged and ra.iterations == rb.iterations
    assert np.array_equal(ra.q, rb.q)


def test_a_cold_solve_of_an_unreachable_target_tries_every_seed_and_returns_its_best_effort(solver):
    far = [1.0, 1.0, 1.0]
    r = solver.solve_cold(far, [0.95, 0.95, 0.97], max_restarts=3, max_iterations=50)
    assert not r.converged and r.iterations == 4 * 50
    assert DEFAULT_LIMITS.contains(r.q, strict=True)
    plain = solver.solve(far, [0.95, 0.95, 0.97], np.zeros(6), max_iterations=50)
    assert r.tip_error**2 + r.rcm_error**2 <= plain.tip_error**2 + plain.rcm_error**2


def test_the_seed_configurations_are_fixed_and_inside_the_limits():
    from ik.rcm import COLD_SEEDS, seed_configurations

    seeds = seed_configurations(MODIFIED_LIMITS)
    assert len(seeds) == COLD_SEEDS and seeds == seed_configurations(MODIFIED_LIMITS)
    assert all(MODIFIED_LIMITS.contains(np.array(q), strict=True) for q in seeds)
    assert len({tuple(q) for q in seeds}) == COLD_SEEDS


def test_tracking_one_millimetre_steps_converges_in_a_few_iterations(robot, solver):
    start = ENTRY - [0.0, 0.0, 0.01]  # 10 mm inserted: the two task points are well apart
    q = solver.solve(start, ENTRY, solver.solve_free(ENTRY + [0, 0, 0.01], UPRIGHT_GUESS_Q).q).q
    path = [start + np.array([0.0005 * math.sin(i / 10), 0.0003 * i, -0.0008 * i]) for i in range(1, 60)]
    steps = np.linalg.norm(np.diff(np.array(path), axis=0), axis=1)
    assert steps.max() <= 1.0e-3
    for target in path:
        res = solver.solve(target, ENTRY, q)
        assert res.converged and res.iterations <= 4, res
        assert res.tip_error < 1e-5 and res.rcm_error < 1e-5
        q = res.q


wild = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    tip=st.tuples(wild, wild, wild),
    rcm=st.tuples(wild, wild, wild),
    q0=st.lists(st.floats(-10, 10), min_size=6, max_size=6),
)
def test_returned_joints_are_strictly_inside_the_limits_whatever_the_target(tip, rcm, q0):
    for limits in (DEFAULT_LIMITS, MODIFIED_LIMITS):
        res = RcmSolver(Meca500(), limits, max_iterations=40).solve(tip, rcm, q0)
        assert np.all(np.isfinite(res.q))
        assert limits.contains(res.q, strict=True)
        assert math.isfinite(res.tip_error) and math.isfinite(res.rcm_error)


def test_unreachable_targets_return_best_effort_without_converging(solver):
    far = solver.solve([1.0, 1.0, 1.0], ENTRY, UPRIGHT_GUESS_Q)
    assert not far.converged and far.tip_error > 0.5
    too_deep = solver.solve(ENTRY - [0, 0, 0.2], ENTRY, UPRIGHT_GUESS_Q)  # deeper than the 150 mm tool
    assert not too_deep.converged
    assert DEFAULT_LIMITS.contains(too_deep.q)


def test_a_start_on_or_outside_the_limits_is_moved_inside(robot, solver):
    q0 = np.array(DEFAULT_LIMITS.upper) + 0.5
    res = solver.solve_free(ENTRY, q0, max_iterations=1)
    assert DEFAULT_LIMITS.contains(res.q)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(tip_target=[np.nan, 0, 0]), "tip_target"),
        (dict(tip_target=[0, 0]), "tip_target"),
        (dict(rcm_point=[0, np.inf, 0]), "rcm_point"),
        (dict(rcm_point=np.zeros((3, 1))), "rcm_point"),
        (dict(q0=[0, 0, 0, 0, 0]), "q0"),
        (dict(q0=[0, 0, 0, 0, 0, np.nan]), "q0"),
        (dict(q0="abcdef"), "q0"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_argument(solver, kwargs, name):
    args = dict(tip_target=ENTRY - [0, 0, 0.03], rcm_point=ENTRY, q0=UPRIGHT_GUESS_Q)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        solver.solve(**args)


def test_solve_free_rejects_bad_inputs_by_name(solver):
    with pytest.raises(ValueError, match="tip_target"):
        solver.solve_free([0.1, np.nan, 0.1], UPRIGHT_GUESS_Q)
    with pytest.raises(ValueError, match="q0"):
        solver.solve_free(ENTRY, [0.0] * 7)


@pytest.mark.parametrize(
    "kw", [dict(mu=0.0), dict(k=-1.0), dict(tol_m=float("nan")), dict(max_iterations=0), dict(free_height_m=0.2)]
)
def test_solver_settings_are_validated(robot, kw):
    with pytest.raises(ValueError):
        RcmSolver(robot, **kw)
