"""The device -> workspace mapping: default placement, inverse, forces, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.falcon.mapping import DEFAULT_MAPPING, MappingError, WorkspaceMapping, parse_axes

vec = st.tuples(*[st.floats(-0.2, 0.2)] * 3)


def test_default_maps_the_falcon_box_around_the_phantom_entry():
    m = DEFAULT_MAPPING
    np.testing.assert_allclose(m.to_workspace((0, 0, 0.125)), (0.18, 0.0, 0.16))
    corners = np.array([[x, y, z] for x in (-0.06, 0.06) for y in (-0.06, 0.06) for z in (0.075, 0.175)])
    ws = np.array([m.to_workspace(c) for c in corners])
    lo, hi = ws.min(axis=0), ws.max(axis=0)
    # covers the phantom's footprint (x 0.16..0.20, y -0.05..0.05) and its top (entry at z ~0.14)
    assert lo[0] < 0.16 and hi[0] > 0.20 and lo[1] < -0.05 and hi[1] > 0.05 and lo[2] < 0.10 < 0.14 < hi[2]


def test_default_axes_push_in_goes_forward_right_goes_minus_y_lift_goes_up():
    m, c = DEFAULT_MAPPING, np.array([0, 0, 0.125])
    d = 0.01
    np.testing.assert_allclose(m.to_workspace(c + [0, 0, -d]) - m.to_workspace(c), [1.5 * d, 0, 0], atol=1e-15)
    np.testing.assert_allclose(m.to_workspace(c + [d, 0, 0]) - m.to_workspace(c), [0, -1.5 * d, 0], atol=1e-15)
    np.testing.assert_allclose(m.to_workspace(c + [0, d, 0]) - m.to_workspace(c), [0, 0, 1.5 * d], atol=1e-15)
    assert np.linalg.det(m.rotation) == pytest.approx(1.0)


@settings(max_examples=100, deadline=None)
@given(vec, st.permutations([0, 1, 2]), st.tuples(*[st.sampled_from([-1, 1])] * 3), st.floats(0.1, 10))
def test_to_device_inverts_to_workspace_for_any_signed_permutation(p, axes, signs, scale):
    m = WorkspaceMapping(scale=scale, axes=tuple(axes), signs=signs, offset_m=(0.1, -0.2, 0.3))
    np.testing.assert_allclose(m.to_device(m.to_workspace(p)), p, atol=1e-12)
    np.testing.assert_allclose(m.force_to_workspace(m.force_to_device(p)), p, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(vec, vec)
def test_forces_rotate_like_velocities_so_power_directions_agree(f_ws, v_dev):
    m = DEFAULT_MAPPING
    f_dev = m.force_to_device(f_ws)
    v_ws = m.velocity_to_workspace(v_dev)
    # F_dev . v_dev == F_ws . v_ws / scale:
    # a force along a workspace direction is felt along the matching device direction
    assert np.dot(f_dev, v_dev) == pytest.approx(np.dot(f_ws, v_ws) / m.scale, abs=1e-12)


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"scale": 0.0}, "scale"),
        ({"scale": float("nan")}, "scale"),
        ({"axes": (0, 0, 1)}, "permutation"),
        ({"signs": (1, 0, -1)}, "signs"),
        ({"offset_m": (0, 0)}, "offset_m"),
        ({"force_scale": -1.0}, "force_scale"),
    ],
)
def test_invalid_mapping_is_refused_with_the_bad_field_named(kw, message):
    with pytest.raises(MappingError, match=message):
        WorkspaceMapping(**kw)


def test_mapping_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT_MAPPING.scale = 2.0


def test_axis_spec_parses_and_rejects_nonsense():
    assert parse_axes("-z,-x,+y") == (DEFAULT_MAPPING.axes, DEFAULT_MAPPING.signs)
    assert parse_axes("x,y,z") == ((0, 1, 2), (1, 1, 1))
    for bad in ("x,y", "x,x,z", "x,y,w", "--x,y,z"):
        with pytest.raises(MappingError):
            parse_axes(bad)
