"""PotentialField: eqs. 20-25 exactly, the analytic gradient, the far field, the bound, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from haptics.field import FieldInputError, PotentialField, saturate, saturate_scalar

from .test_field_support import naive_terms, random_field

seeds = st.integers(0, 2**31 - 1)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 40))
def test_potential_and_damping_match_a_direct_evaluation_of_eqs_20_to_24(seed, n):
    rng = np.random.default_rng(seed)
    f = random_field(rng, n)
    x = rng.normal(size=3) * 0.005  # near the points: the naive form does not underflow here
    phi, dbar = naive_terms(f, x)
    assert f.potential(x) == pytest.approx(phi, rel=1e-9, abs=1e-12)
    assert f.damping_coefficient(x) == pytest.approx(dbar, rel=1e-9, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 40))
def test_raw_force_is_minus_gradient_minus_weighted_damping_times_velocity(seed, n):
    """Eq. 25 with Psi from eq. 24, the gradient by central differences of the direct Phi."""
    rng = np.random.default_rng(seed)
    f = random_field(rng, n)
    x = rng.normal(size=3) * 0.005
    v = rng.normal(size=3) * 0.05
    h = 1e-7
    fd = np.array([(naive_terms(f, x + h * e)[0] - naive_terms(f, x - h * e)[0]) / (2 * h) for e in np.eye(3)])
    expected = -fd - naive_terms(f, x)[1] * v
    np.testing.assert_allclose(f.raw_force(x, v), expected, rtol=1e-5, atol=1e-6 * (1 + np.abs(expected).max()))


@settings(max_examples=60, deadline=None)
@given(seed=seeds, n=st.integers(1, 60), scale=st.sampled_from([0.001, 0.01, 0.05]))
def test_analytic_gradient_matches_finite_differences_of_the_potential(seed, n, scale):
    rng = np.random.default_rng(seed)
    f = random_field(rng, n)
    x = rng.normal(size=3) * scale
    h = 1e-7
    fd = np.array([(f.potential(x + h * e) - f.potential(x - h * e)) / (2 * h) for e in np.eye(3)])
    g = f.gradient(x)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(g).max()))


def test_batch_evaluation_equals_point_by_point():
    rng = np.random.default_rng(3)
    f = random_field(rng, 25)
    xs = rng.normal(size=(7, 3)) * 0.01
    vs = rng.normal(size=(7, 3))
    batch = f.force(xs, vs)
    for k in range(7):
        np.testing.assert_allclose(batch[k], f.force(xs[k], vs[k]), rtol=1e-12, atol=1e-15)
    assert f.potential(xs).shape == (7,)
    assert f.gradient(xs).shape == (7, 3)


@pytest.mark.parametrize("distance_m", [0.2, 1.0, 30.0])
def test_far_field_stays_finite_and_tends_to_the_nearest_points_spring(distance_m):
    """Far away eq. 21 underflows (the naive ratio is 0/0); the normalised weights go to the
    nearest point, so grad Phi -> S_nearest (x - p_nearest) and Phi -> phi_nearest."""
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.001], [0.0, 0.0, -0.003]])
    f = PotentialField(pts, [300.0, 500.0, 700.0], 1e-3, [0.0, 0.01, 0.02], 2.0)
    x = np.array([0.0, 0.0, 0.001 + distance_m])  # nearest: point 1
    with np.errstate(all="ignore"):
        naive_phi, _ = naive_terms(f, x)
    assert math.isnan(naive_phi), "the naive evaluation should break down here (else this test shows nothing)"
    assert math.isfinite(f.potential(x))
    np.testing.assert_allclose(f.gradient(x), 500.0 * (x - pts[1]), rtol=1e-9)
    assert f.potential(x) == pytest.approx(0.01 + 0.5 * 500.0 * distance_m**2, rel=1e-9)
    assert f.damping_coefficient(x) == pytest.approx(2.0)
    assert np.all(np.isfinite(f.force(x, [1e3, -1e3, 0.0])))


@settings(max_examples=60, deadline=None)
@given(seed=seeds, log_dist=st.floats(-4, 3), log_speed=st.floats(-4, 4))
def test_force_never_exceeds_the_device_maximum(seed, log_dist, log_speed):
    rng = np.random.default_rng(seed)
    f = random_field(rng, 10, max_force_n=8.0)
    x = rng.normal(size=3)
    x *= 10.0**log_dist / np.linalg.norm(x)
    v = rng.normal(size=3) * 10.0**log_speed
    out = f.force(x, v)
    assert np.all(np.isfinite(out))
    assert np.linalg.norm(out) <= 8.0 * (1 + 1e-15)


@settings(max_examples=100, deadline=None)
@given(
    a=st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3),
    b=st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3),
    fmax=st.floats(0.5, 20.0),
)
def test_saturation_is_bounded_direction_preserving_and_1_lipschitz(a, b, fmax):
    fa, fb = np.array(a), np.array(b)
    sa, sb = saturate(fa, fmax), saturate(fb, fmax)
    assert np.linalg.norm(sa) <= fmax * (1 + 1e-15)
    assert np.linalg.norm(sa) <= np.linalg.norm(fa) + 1e-12
    if np.linalg.norm(fa) > 0:
        assert np.dot(sa, fa) == pytest.approx(np.linalg.norm(sa) * np.linalg.norm(fa), rel=1e-9)
    assert np.linalg.norm(sa - sb) <= np.linalg.norm(fa - fb) * (1 + 1e-9) + 1e-9
    np.testing.assert_allclose(saturate_scalar(*fa, fmax), sa, rtol=1e-12, atol=1e-12)


def test_saturation_is_nearly_identity_for_small_forces_and_monotone_in_magnitude():
    mags = np.linspace(0.0, 80.0, 801)
    out = np.linalg.norm(saturate(np.stack([mags, 0 * mags, 0 * mags], axis=1), 8.0), axis=1)
    assert np.all(np.diff(out) > 0)
    half = mags <= 4.0
    assert np.all(out[half] >= 0.984 * mags[half])
    assert out[-1] > 7.99


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(points=np.zeros((0, 3)), stiffness=1.0, sigma=1e-3), "empty"),
        (dict(points=np.array([[0.0, np.nan, 0.0]]), stiffness=1.0, sigma=1e-3), "points must be finite"),
        (dict(points=np.zeros((2, 2)), stiffness=1.0, sigma=1e-3), r"shape \(N, 3\)"),
        (dict(points=np.zeros((2, 3)), stiffness=1.0, sigma=0.0), "sigma must be > 0"),
        (dict(points=np.zeros((2, 3)), stiffness=1.0, sigma=-1e-3), "sigma must be > 0"),
        (dict(points=np.zeros((2, 3)), stiffness=-1.0, sigma=1e-3), "stiffness must be >= 0"),
        (dict(points=np.zeros((2, 3)), stiffness=[1.0, 2.0, 3.0], sigma=1e-3), "one value per point"),
        (dict(points=np.zeros((2, 3)), stiffness=1.0, sigma=[1e-3]), "sigma must be a scalar or have one value"),
        (dict(points=np.zeros((2, 3)), stiffness=1.0, sigma=1e-3, phi0=[0.0, np.inf]), "phi0 must be finite"),
        (dict(points=np.zeros((2, 3)), stiffness=1.0, sigma=1e-3, damping=-2.0), "damping must be >= 0"),
        (dict(points=np.zeros((2, 3)), stiffness=1.0, sigma=1e-3, max_force_n=0.0), "max_force_n"),
    ],
)
def test_bad_parameters_raise_a_value_error_that_says_what_is_wrong(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PotentialField(**kwargs)


def test_bad_queries_raise_a_value_error():
    f = PotentialField(np.zeros((2, 3)), 1.0, 1e-3)
    with pytest.raises(FieldInputError, match="finite"):
        f.force([np.nan, 0.0, 0.0])
    with pytest.raises(FieldInputError, match="shape"):
        f.potential([0.0, 0.0])
    with pytest.raises(FieldInputError, match="same shape"):
        f.force(np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(FieldInputError, match="finite"):
        f.force(np.zeros(3), [0.0, np.inf, 0.0])


def test_haptics_imports_no_devices_middleware_or_scene_code():
    import subprocess
    import sys

    code = (
        "import sys, haptics, haptics.defaults, haptics.bake, haptics.baked, haptics.field_file, haptics.demos, "
        "haptics.profile; "
        "bad = [m for m in ('pybullet', 'zenoh', 'twin', 'trimesh', 'fcl', 'drivers') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
