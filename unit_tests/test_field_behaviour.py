"""What the user feels: the force leads back to the path, a funnel to the port, a tube in
the kidney, a slight pull toward the target (paper section 3, stiffness profile)."""

from __future__ import annotations

import numpy as np
import pytest

from haptics.field import FieldInputError, PotentialField
from haptics.profile import StiffnessProfile, signed_arc_from_port

from .test_field_support import GEOMETRY, PROFILE, line_field, straight_path


@pytest.fixture(scope="module")
def field():
    return line_field()


def _lateral_points(z_values_m, offsets_m, seed=0):
    rng = np.random.default_rng(seed)
    xs = []
    for z in z_values_m:
        for d in offsets_m:
            a = rng.uniform(0, 2 * np.pi)
            xs.append([d * np.cos(a), d * np.sin(a), z])
    return np.array(xs)


def test_force_points_back_toward_the_path_within_the_region_of_influence(field):
    """From 2 to 10 mm off the path, everywhere but the last 5 mm of its ends, the force is
    within 45 deg of the direction to the nearest path point."""
    x = _lateral_points(np.linspace(-0.055, 0.055, 45), [0.002, 0.003, 0.005, 0.0075, 0.010])
    f = field.force(x)
    to_path = -x * np.array([1.0, 1.0, 0.0])
    cos = np.sum(f * to_path, axis=1) / np.linalg.norm(f, axis=1) / np.linalg.norm(to_path, axis=1)
    angles = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert angles.max() < 45.0, f"largest angle {angles.max():.1f} deg at {x[np.argmax(angles)]}"


@pytest.mark.parametrize("z_m", [0.005, 0.0, -0.005, -0.015])
def test_force_magnitude_grows_with_the_distance_from_the_path_near_the_port(field, z_m):
    d = np.linspace(0.0005, 0.020, 40)
    x = np.stack([d, np.zeros_like(d), np.full_like(d, z_m)], axis=1)
    mag = np.linalg.norm(field.force(x), axis=1)
    assert np.all(np.diff(mag) > 0)
    assert mag[-1] > 5.0 * mag[0]


def _lateral_stiffness(field, z_m, offset_m=0.003):
    x = np.array([[offset_m, 0.0, z_m]])
    return -field.force(x)[0, 0] / offset_m


def test_stiffness_profile_is_a_funnel_outside_then_highest_in_tissue_then_a_lower_tube_in_the_kidney(field):
    outside = [_lateral_stiffness(field, z) for z in (0.050, 0.035, 0.025, 0.015, 0.005)]
    tissue = [_lateral_stiffness(field, z) for z in (-0.005, -0.012, -0.018)]
    kidney = [_lateral_stiffness(field, z) for z in (-0.035, -0.045, -0.055)]
    assert np.all(np.diff(outside) > 0), outside  # rising toward the port
    assert outside[0] == pytest.approx(PROFILE.far_n_per_m, rel=0.1)
    assert outside[-1] == pytest.approx(PROFILE.port_n_per_m * 0.875 + PROFILE.far_n_per_m * 0.125, rel=0.1)
    np.testing.assert_allclose(tissue, PROFILE.port_n_per_m, rtol=0.05)
    np.testing.assert_allclose(kidney, PROFILE.kidney_n_per_m, rtol=0.05)
    assert max(kidney) < min(tissue)


@pytest.mark.parametrize("z_m", [0.030, 0.010, -0.010, -0.045])
def test_on_the_path_a_slight_pull_leads_toward_the_target(field, z_m):
    f = field.force(np.array([0.0, 0.0, z_m]))
    assert f[2] == pytest.approx(-PROFILE.pull_n, rel=0.2)  # the target is at -z
    assert np.hypot(f[0], f[1]) < 1e-9


def test_profile_points_follow_the_signed_arc_length_from_the_port():
    path = straight_path()
    s = signed_arc_from_port(path, GEOMETRY)
    np.testing.assert_allclose(s, -path[:, 2], atol=1e-12)  # port at z = 0, axis -z
    f = line_field()
    np.testing.assert_allclose(f.phi0, PROFILE.pull_n * f.points[:, 2], atol=1e-12)


def test_damping_follows_velocity_against_the_motion(field):
    x = np.array([0.0, 0.0, -0.010])
    v = np.array([0.05, 0.0, 0.0])
    df = field.raw_force(x, v) - field.raw_force(x)
    np.testing.assert_allclose(df, -PROFILE.damping_n_s_per_m * v, rtol=1e-9)


def test_demonstrations_that_do_not_enter_through_the_port_are_rejected():
    with pytest.raises(FieldInputError, match="never crosses the port plane"):
        PotentialField.from_demonstrations([straight_path(0.06, 0.01)], GEOMETRY)
    with pytest.raises(FieldInputError, match="starts at or inside"):
        PotentialField.from_demonstrations([straight_path(-0.01, -0.05)], GEOMETRY)
    with pytest.raises(FieldInputError, match="no demonstrations"):
        PotentialField.from_demonstrations([], GEOMETRY)
    with pytest.raises(ValueError, match="funnel_length_m"):
        StiffnessProfile(funnel_length_m=0.0)


def test_default_field_from_the_committed_demonstrations_follows_the_scene(default_scene):
    from haptics.defaults import DEFAULT_DEMOS_DIR
    from haptics.demos import load_demonstrations
    from twin.meshtools import inside

    demos = load_demonstrations(DEFAULT_DEMOS_DIR)
    f = PotentialField.from_demonstrations(demos, default_scene)
    assert f.provenance["demo_checksums"] == tuple(d.checksum for d in demos)
    port = default_scene.port.center_m
    depth = (f.points - port) @ default_scene.port.axis
    in_kidney = inside(default_scene.kidney.mesh, f.points)
    assert np.all(f.stiffness[(depth > 1e-4) & in_kidney] == PROFILE.kidney_n_per_m)
    assert np.all(f.stiffness[(depth > 1e-4) & ~in_kidney] == PROFILE.port_n_per_m)
    outside = depth < -1e-4
    assert np.all(f.stiffness[outside] < PROFILE.port_n_per_m)
    assert np.all(f.stiffness[outside] >= PROFILE.far_n_per_m)
    assert np.any(in_kidney) and np.any(outside)
    # Points 4 mm beside the paths inside the kidney are pushed back toward the nearest path point.
    pts = f.points
    rng = np.random.default_rng(7)
    sel = rng.choice(np.nonzero((depth > 0.005) & in_kidney)[0], 40, replace=False)
    for i in sel:
        nrm = rng.normal(size=3)
        tangent = pts[min(i + 1, len(pts) - 1)] - pts[max(i - 1, 0)]
        nrm -= nrm @ tangent / (tangent @ tangent) * tangent
        x = pts[i] + 0.004 * nrm / np.linalg.norm(nrm)
        nearest = pts[np.argmin(np.linalg.norm(pts - x, axis=1))]
        fx = f.force(x)
        cosang = fx @ (nearest - x) / np.linalg.norm(fx) / np.linalg.norm(nearest - x)
        assert cosang > np.cos(np.radians(45.0))
