"""The simulated trainee population calibrated to the paper's Table 3 (twin.trainee, twin.training.cohort)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from twin.trainee import SimulatedTrainee, TraineeParams, TraineeParamsError
from twin.training.cohort import (
    PAPER_TABLE3,
    STUDY_RATE_HZ,
    UNCALIBRATED_POPULATION,
    CohortError,
    TraineePopulation,
    TrialGeometry,
    band_check,
    fast_group_scores,
    load_calibration,
    params_for_trial,
    practice_before,
    score_path,
    simulate_hand_path,
    trial_plan,
)


@pytest.fixture(scope="module")
def geometry(default_scene):
    return TrialGeometry.from_scene(default_scene)


@pytest.fixture(scope="module")
def calibration():
    return load_calibration()


def test_the_calibrated_group1_is_inside_the_papers_one_sd_band_on_every_criterion(geometry, calibration):
    population, doc = calibration
    cohort = doc["cohort"]
    scores = fast_group_scores(
        population, geometry, trainees=cohort["trainees"], trials=cohort["trials"], seed=cohort["seed"]
    )
    check = band_check(scores, "group1")
    assert check.trials == 2 * cohort["trainees"]
    assert check.ok, check.describe()
    # the stored record is the same check: the calibration is reproducible
    for row in check.rows:
        assert row.sim_mean == pytest.approx(doc["band_check"][row.criterion]["sim_mean"], rel=1e-9)


def test_the_band_check_fails_for_the_uncalibrated_model(geometry):
    """Today's default trainee (TraineeParams()), six of them: far too quick and far too smooth."""
    plan = trial_plan("group1", 5)
    scores = []
    for seed in range(6):
        for t in plan[-2:]:
            path = simulate_hand_path(params_for_trial(TraineeParams(seed=seed), plan, t.trial_index), geometry)
            scores.append(score_path(path, STUDY_RATE_HZ, geometry.stone_m))
    check = band_check(scores, "group1")
    assert not check.ok
    assert "mean_deviation_m" in check.failures()
    assert "mean_acceleration_m_s2" in check.failures()


def test_the_uncalibrated_population_is_todays_default_trainee():
    p = UNCALIBRATED_POPULATION.sample(1, 0)[0]
    d = TraineeParams(seed=p.seed)
    for f in dataclasses.fields(TraineeParams):
        a, b = getattr(p, f.name), getattr(d, f.name)
        assert np.allclose(a, b, rtol=1e-12), f.name


def test_a_default_trainee_has_no_hesitation_no_corrections_and_learns_nothing():
    p = TraineeParams(seed=3)
    a = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], p)
    b = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], dataclasses.replace(p, practice_trials=4))
    assert len(a.segments) == 2 and a.skill == 1.0
    assert a.press_time_s == pytest.approx(a.segments[0].duration + p.dwell_s)
    for t in np.linspace(0, a.end_time_s, 50):
        assert np.array_equal(a.error(t), b.error(t))


def test_practice_shrinks_the_imperfections_and_haptic_trials_teach_more():
    p = TraineeParams(seed=1, learning_rate_per_trial=0.2, haptic_learning_gain=0.5, wander_amplitude_m=0.003)
    plan3 = trial_plan("group3", 5)
    plan1 = trial_plan("group1", 5)
    assert practice_before(p, plan1, 4) == 3.0
    assert practice_before(p, plan3, 4) == 4.5  # three haptic training trials, 1.5 each
    assert params_for_trial(p, plan3, 4).skill_factor() == pytest.approx(0.8**4.5)
    fresh = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], p)
    trained = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], dataclasses.replace(p, practice_trials=3))
    t = 2.0  # on the way to the port, away from it: the wander is all there
    assert np.linalg.norm(trained.error(t)) < np.linalg.norm(fresh.error(t))


def test_corrections_near_the_kidney_add_movements_and_pauses():
    base = TraineeParams(seed=2)
    p = dataclasses.replace(base, corrections_near_kidney=2, aim_error_fraction=0.2, hesitation_s=1.5)
    a = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], base)
    b = SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], p)
    assert len(b.segments) == len(a.segments) + 2
    assert np.allclose(b.segments[-1].end, [0.01, 0, 0.1])  # the last movement aims true
    assert b.end_time_s > a.end_time_s + 3.0


def test_the_haptic_compliance_scales_the_push_of_the_force():
    def pushed(compliance: float) -> float:
        p = TraineeParams(seed=3, haptic_compliance=compliance)
        a, b = (SimulatedTrainee([0, 0, 0.2], [0, 0, 0.17], [0.01, 0, 0.1], p) for _ in range(2))
        for i in range(1000):
            xa = a.step(i * 0.002, 0.002, (0.0, 0.0, 0.0))
            xb = b.step(i * 0.002, 0.002, (2.0, 0.0, 0.0))
        return float(xb[0] - xa[0])

    assert pushed(0.5) == pytest.approx(0.5 * pushed(1.0), rel=1e-6)
    assert pushed(0.0) == 0.0


@pytest.mark.parametrize(
    "change, name",
    [
        ({"speed_m_s": 0.0}, "speed_m_s"),
        ({"reaction_delay_s": -0.1}, "reaction_delay_s"),
        ({"learning_rate_per_trial": 1.0}, "learning_rate_per_trial"),
        ({"corrections_near_kidney": -1}, "corrections_near_kidney"),
        ({"tremor_frequency_hz": math.nan}, "tremor_frequency_hz"),
        ({"wander_period_s": (3.0, 1.0)}, "wander_period_s"),
    ],
)
def test_a_trainee_parameter_out_of_its_domain_is_refused_by_name(change, name):
    with pytest.raises(TraineeParamsError, match=name):
        TraineeParams(**change)


def test_the_protocol_is_the_papers():
    assert [t.haptics for t in trial_plan("group1", 5)] == [False] * 5
    assert [t.haptics for t in trial_plan("group2", 5)] == [True] * 5
    assert [t.haptics for t in trial_plan("group3", 5)] == [True, True, True, False, False]
    assert [t.phase for t in trial_plan("group3", 5)] == ["train"] * 3 + ["test"] * 2
    with pytest.raises(CohortError, match="unknown group"):
        trial_plan("group4", 5)


def test_a_population_draws_the_same_cohort_for_a_seed_and_round_trips_as_json(calibration):
    population, _ = calibration
    a, b = population.sample(4, 7), population.sample(6, 7)
    assert a == b[:4]
    assert population.sample(4, 8) != a
    assert TraineePopulation.from_json(population.to_json()) == population
    with pytest.raises(CohortError, match="at least one trainee"):
        population.sample(0, 0)


def test_the_papers_table_is_in_si_units():
    assert PAPER_TABLE3["group1"]["path_length_m"] == (0.25765, 0.06492)
    assert PAPER_TABLE3["group3"]["targeting_accuracy_m"] == (0.72e-3, 0.94e-3)


@pytest.mark.parametrize("f_hz", [0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0])
def test_with_a_half_second_window_no_wiggle_gives_the_papers_deviation_at_its_acceleration(f_hz):
    """Why the study scores the deviation with a window of seconds (docs/cohort.md): with the assessment's
    0.5 s default, a wiggle large enough for the paper's group-1 deviation band (>= 1.31 mm) always has a
    mean acceleration far above its band (<= 31.2 mm/s^2)."""
    dt = 1.0 / STUDY_RATE_HZ
    t = np.arange(0, 40, dt)
    for amp in np.geomspace(2e-4, 2e-2, 12):
        xi = np.stack([0.004 * t, amp * np.sin(2 * np.pi * f_hz * t), np.zeros_like(t)], axis=1)
        s = score_path(xi, STUDY_RATE_HZ, xi[-1], sg_window_s=0.5)
        if s.mean_deviation_m >= 1.31e-3:
            assert s.mean_acceleration_m_s2 > 31.2e-3


def test_the_polyline_distance_of_the_deviation_is_exact():
    """twin.assessment's pruned closest-point search equals trying every segment."""
    from twin.assessment import _closest_on_polyline, idealised_path

    def brute(points, line):
        a, ab = line[:-1], np.diff(line, axis=0)
        den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
        out = []
        for p in points:
            t = np.clip(np.einsum("ij,ij->i", p - a, ab) / den, 0, 1)
            out.append(np.sqrt(np.min(np.sum((a + t[:, None] * ab - p) ** 2, axis=1))))
        return np.array(out)

    rng = np.random.default_rng(5)
    cases = [np.cumsum(rng.normal(0, 1e-4, (400, 3)), axis=0), rng.normal(0, 1e-3, (200, 3))]
    for x in cases:
        for line in (idealised_path(x, 0.02, 1.0), rng.normal(0, 1e-3, (150, 3)), x[:2]):
            assert np.allclose(_closest_on_polyline(x, line), brute(x, line), rtol=0, atol=1e-15)


def test_the_fast_path_scores_as_the_full_rehearsal_when_the_gate_approves_every_step(
    default_scene, safety_gate, world, geometry, calibration
):
    """The calibration's fast path (the trainee model alone) against the study's trial (IK, gate, arm)."""
    from twin.rehearsal import run_rehearsal

    population, _ = calibration
    plan = trial_plan("group1", 5)
    params = params_for_trial(population.sample(2, 0)[1], plan, 5)  # group1-t02's last trial in the study
    full = run_rehearsal(
        default_scene,
        safety_gate,
        world,
        None,
        "stone_lower",
        haptics=False,
        rate_hz=STUDY_RATE_HZ,
        trainee_params=params,
    )
    assert full.rejected == 0
    a = score_path(full.tip_m, STUDY_RATE_HZ, geometry.stone_m)
    b = score_path(simulate_hand_path(params, geometry), STUDY_RATE_HZ, geometry.stone_m)
    assert a.t_tot_s == pytest.approx(b.t_tot_s, abs=0.5)
    for name in ("path_length_m", "mean_velocity_m_s", "mean_deviation_m"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=0.05), name
    assert a.mean_acceleration_m_s2 == pytest.approx(b.mean_acceleration_m_s2, rel=0.15)
    assert a.targeting_accuracy_m < 2e-3 and b.targeting_accuracy_m < 2e-3
