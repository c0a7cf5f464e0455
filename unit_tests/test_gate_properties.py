"""Hypothesis properties of the safety gate on the default scene."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from twin.meshtools import inside

from .gate_support import (
    across_port,
    collar_geometry,
    port_to_stone_path,
    scene_solver,
    shaft_reach_in_collar,
    upward_faces,
)

STONES = ("stone_upper", "stone_middle", "stone_lower")
NOGO = ("renal_artery", "renal_vein", "colon", "pleura")
N_PATH = 60


@pytest.fixture(scope="module")
def ik(default_scene):
    return scene_solver(default_scene)


@pytest.fixture(scope="module")
def paths(default_scene, ik):
    return {s: port_to_stone_path(ik, default_scene, s, N_PATH) for s in STONES}


@pytest.fixture(scope="module")
def faces(default_scene):
    return {n: upward_faces(default_scene.nogo[n].mesh, 0.5) for n in NOGO}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    stone=st.sampled_from(STONES),
    k=st.integers(0, N_PATH - 3),
    f_from=st.floats(0.0, 1.0),
    f_to=st.floats(0.0, 1.0),
)
def test_random_steps_along_safe_paths_from_the_port_to_each_stone_are_accepted(
    default_scene, safety_gate, paths, stone, k, f_from, f_to
):
    path = paths[stone]
    q_from = path[k] + f_from * (path[k + 1] - path[k])
    q_to = path[k + 1] + f_to * (path[k + 2] - path[k + 1])
    v = safety_gate.check(q_from, q_to, rcm_point=default_scene.port.center_m, period_s=0.05)
    assert v.ok, v.reasons
    assert v.surface_angle_deg is None or v.surface_angle_deg >= 20.0


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.sampled_from(NOGO),
    pick=st.floats(0.0, 1.0, exclude_max=True),
    depth_m=st.floats(0.0001, 0.003),
    tilt=st.tuples(st.floats(-0.25, 0.25), st.floats(-0.25, 0.25)),
)
def test_random_perturbations_pushing_the_tip_into_a_nogo_structure_are_rejected(
    default_scene, safety_gate, ik, faces, name, pick, depth_m, tilt
):
    centres, normals = faces[name]
    i = int(pick * len(centres))
    n = normals[i]
    # Approach direction: the inward normal, tilted by up to ~14 degrees.
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    u = -n + tilt[0] * e1 + tilt[1] * e2
    u /= np.linalg.norm(u)
    tip_target = centres[i] - depth_m * n
    r = ik.solve(tip_target, tip_target - 0.06 * u, default_scene.home_q)
    _, tip = safety_gate.tool_points(r.q)
    # Whatever configuration the IK found, the property is about it: its tip is inside.
    assume(bool(inside(default_scene.nogo[name].mesh, [tip])[0]))
    v = safety_gate.check(r.q, r.q)
    assert not v.ok
    assert f"COLLISION_NOGO:{name}" in v.codes
    assert v.min_clearance_m == 0.0
    # And a step that ends there from anywhere (here: from home, slowly) is rejected too.
    assert not safety_gate.check(default_scene.home_q, r.q, period_s=10.0).ok
    assert math.isfinite(v.check_time_s)


def test_every_pose_and_step_of_the_port_to_stone_paths_is_accepted_through_the_collar_bore(
    default_scene, safety_gate, paths
):
    """The normal insertion, shaft through the port centre: never a collar contact, though the
    path to the upper stone (about 50 degrees off the port axis) passes close to the bore's top edge."""
    port = default_scene.port.center_m
    bore = collar_geometry(default_scene)[2]
    for stone, path in paths.items():
        for k, q in enumerate(path):
            v = safety_gate.check_pose(q, rcm_point=port)
            assert v.ok, (stone, k, v.reasons)
            if k:
                v = safety_gate.check(path[k - 1], q, rcm_point=port, period_s=0.05)
                assert v.ok, (stone, k, v.reasons)
    root, tip = safety_gate.tool_points(paths["stone_upper"][-1])
    assert 0.0 < bore - shaft_reach_in_collar(default_scene, root, tip, safety_gate.tool_radius_m) < 0.0005


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    tilt_deg=st.floats(0.0, 35.0),
    azimuth=st.floats(0.0, 2 * math.pi),
    past_wall_m=st.floats(-0.001, 0.001),
)
def test_a_shaft_line_through_the_collar_is_rejected_exactly_when_its_side_cuts_the_wall(
    default_scene, safety_gate, ik, tilt_deg, azimuth, past_wall_m
):
    """Lines tilted toward any side and shifted so that their side reaches ``past_wall_m`` beyond the
    bore wall at the collar's top face (negative: clear of it); no rcm. The brute-force sampled
    shaft is the reference; lines within 0.1 mm of the wall are left out (sampling resolution)."""
    c, n, bore, _, top, _ = collar_geometry(default_scene)
    d0 = across_port(default_scene)
    e0 = np.cross(n, d0)
    d = math.cos(azimuth) * d0 + math.sin(azimuth) * e0
    th = math.radians(tilt_deg)
    r = safety_gate.tool_radius_m
    u = math.cos(th) * n + math.sin(th) * d
    x_top = -(bore + past_wall_m - r / math.cos(th))  # centre-line offset along d at the top face
    tip = c + (x_top + (0.02 - top) * math.tan(th)) * d + 0.02 * n  # 20 mm under the skin
    res = ik.solve(tip, tip - 0.06 * u, default_scene.home_q)
    assume(res.converged)
    root, tip_q = safety_gate.tool_points(res.q)
    reach = shaft_reach_in_collar(default_scene, root, tip_q, r, n_len=500, n_ang=360)
    assume(reach is not None and abs(reach - bore) > 1e-4)
    v = safety_gate.check_pose(res.q)
    assert ("COLLISION_PORT" in v.codes) == (reach > bore), (reach - bore, v.reasons)
