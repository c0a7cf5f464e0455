"""The arctangent joint-limit reparametrisation (eqs. 10-14)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik.reparam import UPS_MAX, clamp_inside, dtheta_dups, joint_to_ups, ups_to_joint

limits = st.tuples(st.floats(-4.0, 3.0), st.floats(0.05, 6.0)).map(lambda t: (t[0], t[0] + t[1]))


@settings(max_examples=300, deadline=None)
@given(lim=limits, frac=st.floats(1e-6, 1 - 1e-6))
def test_joint_to_ups_and_back_is_identity(lim, frac):
    lo, hi = lim
    theta = lo + frac * (hi - lo)
    assert ups_to_joint(joint_to_ups(theta, lo, hi), lo, hi) == pytest.approx(theta, abs=1e-9 * (hi - lo) + 1e-12)


@settings(max_examples=300, deadline=None)
@given(lim=limits, ups=st.floats(-UPS_MAX, UPS_MAX))
def test_every_ups_maps_strictly_inside_the_limits(lim, ups):
    lo, hi = lim
    theta = ups_to_joint(ups, lo, hi)
    assert lo < theta < hi


@settings(max_examples=300, deadline=None)
@given(lim=limits, ups=st.floats(-50.0, 50.0))
def test_derivative_matches_finite_differences(lim, ups):
    lo, hi = lim
    h = 1e-6 * max(1.0, abs(ups))
    fd = (ups_to_joint(ups + h, lo, hi) - ups_to_joint(ups - h, lo, hi)) / (2 * h)
    assert dtheta_dups(ups, lo, hi) == pytest.approx(fd, rel=1e-5, abs=1e-12)


def test_midpoint_maps_to_zero_and_slope_is_range_over_pi():
    assert joint_to_ups(0.5, -1.0, 2.0) == pytest.approx(0.0, abs=1e-15)
    assert dtheta_dups(0.0, -1.0, 2.0) == pytest.approx(3.0 / math.pi)


def test_joint_on_or_outside_a_limit_is_refused_but_clamp_moves_it_inside():
    with pytest.raises(ValueError, match="strictly inside"):
        joint_to_ups(1.0, -1.0, 1.0)
    t = clamp_inside(5.0, -1.0, 1.0)
    assert -1.0 < t < 1.0
    assert math.isfinite(joint_to_ups(t, -1.0, 1.0))


@settings(max_examples=200, deadline=None)
@given(
    J=st.lists(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), min_size=6, max_size=6),
    dd=st.lists(st.floats(1e-3, 2.0), min_size=6, max_size=6),
    e=st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6),
    mu=st.sampled_from([1e-6, 1e-4, 1e-2]),
)
def test_the_unrolled_damped_step_equals_the_numpy_formula_of_eqs_16_to_18(J, dd, e, mu):
    import numpy as np

    from ik.dls import dls_step, dls_step_reference

    fast = np.array(dls_step(J, dd, e, mu, 0.7))
    ref = np.array(dls_step_reference(J, dd, e, mu, 0.7))
    # Two correct solvers of A x = e differ by up to about eps * cond(A) relative; with a rank-deficient
    # J and mu = 1e-6, cond(A) reaches 1e7, so the allowance grows with it (and stays 1e-9 when A is tame).
    Jc = np.asarray(J) * np.asarray(dd)[None, :]
    cond = float(np.linalg.cond(Jc @ Jc.T + mu * np.eye(6)))
    scale = max(1.0, float(np.abs(ref).max()))
    np.testing.assert_allclose(fast, ref, rtol=1e-6, atol=max(1e-9, 100 * np.finfo(float).eps * cond) * scale)
