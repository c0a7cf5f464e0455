"""Adversarial tests of the safety gate on the default scene: each asserts the reason code."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ik.params import JOINT_SPEED_LIMITS_RAD_S
from twin.gate import GateConfig, SafetyGate, Verdict
from twin.meshtools import inside, segment_crossings

from .gate_support import (
    across_port,
    approach,
    collar_geometry,
    scene_solver,
    shaft_reach_in_collar,
    through_port,
    tilted_line_at_collar_wall,
    upward_faces,
)


@pytest.fixture(scope="module")
def scene(default_scene):
    return default_scene


@pytest.fixture(scope="module")
def ik(scene):
    return scene_solver(scene)


@pytest.fixture(scope="module")
def exact_gate(scene):
    """A gate with no no-go margin: contact itself is the threshold."""
    return SafetyGate(scene, GateConfig(nogo_margin_m=0.0))


@pytest.fixture(scope="module")
def stone_pose(scene, ik):
    """Tip at the lower stone, shaft through the port (an accepted pose)."""
    return through_port(ik, scene, scene.stone_centers["stone_lower"], scene.home_q)


def _port_axis_depths(scene):
    """Depths along the port axis: (inside the collecting system, 3 mm past its far wall while
    still in the kidney, 3 mm past the kidney's far wall), from the meshes themselves."""
    p, down = scene.port.center_m, scene.port.axis
    cs = [c.distance_m for c in segment_crossings(scene.collecting_system.mesh, p, p + 0.2 * down)]
    k = [c.distance_m for c in segment_crossings(scene.kidney.mesh, p, p + 0.2 * down)]
    assert len(cs) >= 2 and len(k) == 2, "the port axis must cross the collecting system and the kidney"
    assert cs[1] + 0.003 < k[1]
    return 0.5 * (cs[0] + cs[1]), cs[1] + 0.003, k[1] + 0.003, cs[1]


def _nogo_probe(scene, ik, name, depth_m):
    """q with the tool along the inward normal of an upper face of ``name``, tip ``depth_m`` inside
    (negative: outside). Returns (q, tip target)."""
    c, n = upward_faces(scene.nogo[name].mesh, 0.5)
    i = int(np.argmin(np.linalg.norm(c[:, :2] - scene.port.center_m[:2], axis=1)))
    tip = c[i] - depth_m * n[i]
    return approach(ik, tip, -n[i], scene.home_q), tip


# ------------------------------------------------------------------ accepted baselines


def test_home_and_the_three_stone_poses_through_the_port_are_accepted(scene, ik, safety_gate):
    assert safety_gate.check(scene.home_q, scene.home_q).ok
    for name, centre in scene.stone_centers.items():
        q = through_port(ik, scene, centre, scene.home_q)
        v = safety_gate.check(q, q, rcm_point=scene.port.center_m)
        assert v.ok, (name, v.reasons)
        assert v.surface_angle_deg is not None and v.surface_angle_deg >= 20.0
        assert v.samples_checked == 1 and v.check_time_s > 0


# ------------------------------------------------------------------ no-go structures


@pytest.mark.parametrize("name", ["renal_artery", "renal_vein", "colon", "pleura"])
def test_tip_0_3_mm_inside_each_nogo_structure_is_rejected_with_its_name(scene, ik, exact_gate, safety_gate, name):
    q, tip = _nogo_probe(scene, ik, name, 0.0003)
    assert inside(scene.nogo[name].mesh, [tip])[0]
    for gate in (exact_gate, safety_gate):
        v = gate.check_pose(q)
        assert not v.ok
        assert f"COLLISION_NOGO:{name}" in v.codes
        assert v.min_clearance_m == 0.0
    others = [c for c in v.codes if c.startswith("COLLISION_NOGO:") and c != f"COLLISION_NOGO:{name}"]
    assert others == []


@pytest.mark.parametrize("name", ["renal_artery", "pleura"])
def test_nogo_threshold_is_the_configured_margin(scene, ik, exact_gate, safety_gate, name):
    code = f"COLLISION_NOGO:{name}"
    q_out, _ = _nogo_probe(scene, ik, name, -0.0003)  # 0.3 mm clear
    v = exact_gate.check_pose(q_out)
    assert code not in v.codes
    assert 0.0 < v.min_clearance_m < 0.001
    assert code in safety_gate.check_pose(q_out).codes  # inside the default 1 mm margin
    q_far, _ = _nogo_probe(scene, ik, name, -0.0013)  # 1.3 mm clear
    v = safety_gate.check_pose(q_far)
    assert code not in v.codes
    assert v.min_clearance_m == pytest.approx(0.0013, abs=2e-4)


def test_a_nogo_margin_wider_than_the_clearance_horizon_still_rejects(scene, ik):
    gate = SafetyGate(scene, GateConfig(nogo_margin_m=0.012, clearance_horizon_m=0.004))
    q, _ = _nogo_probe(scene, ik, "renal_artery", -0.008)  # 8 mm clear: inside the 12 mm margin
    v = gate.check_pose(q)
    assert "COLLISION_NOGO:renal_artery" in v.codes
    assert v.min_clearance_m == pytest.approx(0.004)  # the horizon: "at least 4 mm"


# ------------------------------------------------------------------ surface angle


def _kidney_crossing_at(scene, ik, angle_deg):
    """q whose shaft enters the kidney through one face centre at ``angle_deg`` to that face,
    the tip 3 mm inside; the face is the most upward-facing one whose line crosses the kidney once."""
    K = scene.kidney.mesh
    centres, normals = K.triangles_center, K.face_normals
    down = np.array([0.0, 0.0, -1.0])
    for i in np.argsort(-normals[:, 2]):
        n = normals[i]
        t = down - (down @ n) * n
        t /= np.linalg.norm(t)
        th = math.radians(angle_deg)
        u = -math.sin(th) * n + math.cos(th) * t
        tip = centres[i] + 0.003 * u
        if len(segment_crossings(K, centres[i] - 0.04 * u, tip)) != 1:
            continue
        try:
            return approach(ik, tip, u, scene.home_q, back_m=0.043)
        except AssertionError:
            continue
    raise AssertionError("no kidney face found for the angle test")


def test_19_9_degree_kidney_crossing_is_rejected_and_20_1_is_not(scene, ik, safety_gate):
    v = safety_gate.check_pose(_kidney_crossing_at(scene, ik, 19.9))
    assert "SURFACE_ANGLE" in v.codes and not v.ok
    assert v.surface_angle_deg == pytest.approx(19.9, abs=1e-3)
    v = safety_gate.check_pose(_kidney_crossing_at(scene, ik, 20.1))
    assert "SURFACE_ANGLE" not in v.codes
    assert v.surface_angle_deg == pytest.approx(20.1, abs=1e-3)


# ------------------------------------------------------------------ swept motion


def test_a_step_that_jumps_across_the_thin_pleura_is_rejected_though_both_ends_are_clear(scene, ik, safety_gate):
    # The pleura is a 4 mm slab across y; the tip jumps from 7 mm before it to 7 mm beyond it.
    lo, hi = scene.nogo["pleura"].mesh.bounds
    x, z = scene.port.center_m[0], 0.5 * (lo[2] + hi[2])
    vertical = np.array([0.0, 0.0, -1.0])
    q_a = approach(ik, [x, lo[1] - 0.007, z], vertical, scene.home_q)
    q_b = approach(ik, [x, hi[1] + 0.007, z], vertical, q_a)
    for q in (q_a, q_b):
        assert not any(c.startswith("COLLISION_NOGO") for c in safety_gate.check_pose(q).codes)
    v = safety_gate.check(q_a, q_b, period_s=1.0)  # a slow step: only the sweep is at issue
    assert "COLLISION_NOGO:pleura" in v.codes
    assert v.samples_checked > 1
    assert safety_gate.substeps_for(tuple(q_a), tuple(q_b)) >= 10


# ------------------------------------------------------------------ table and self


def test_tool_tip_1_mm_above_the_table_is_a_table_collision(scene, ik, safety_gate):
    vertical = np.array([0.0, 0.0, -1.0])
    q = approach(ik, [0.2, -0.17, 0.001], vertical, scene.home_q)
    v = safety_gate.check_pose(q)
    assert "COLLISION_TABLE" in v.codes and not v.ok
    assert any("tool_shaft" in r.text for r in v.reasons if r.code == "COLLISION_TABLE")
    q = approach(ik, [0.2, -0.17, 0.005], vertical, scene.home_q)
    assert "COLLISION_TABLE" not in safety_gate.check_pose(q).codes


def test_arm_reaching_down_to_the_table_is_a_table_collision(safety_gate):
    v = safety_gate.check_pose([0.0, 1.57, 0.5, 0.0, 0.0, 0.0])
    assert "COLLISION_TABLE" in v.codes
    assert any("forearm" in r.text for r in v.reasons if r.code == "COLLISION_TABLE")


def test_wrist_folded_onto_the_shoulder_is_a_self_collision(safety_gate):
    v = safety_gate.check_pose([0.0, 0.0, 1.2, 0.0, 2.0, 0.0])
    assert "COLLISION_SELF" in v.codes and not v.ok
    assert "COLLISION_SELF" not in safety_gate.check_pose([0.0, 0.0, 0.0, 0.0, 2.0, 0.0]).codes


def test_upper_arm_lowered_into_the_phantom_is_a_phantom_collision(safety_gate):
    v = safety_gate.check_pose([0.0, 1.5, 1.2, 0.0, 0.0, 0.0])
    assert "COLLISION_PHANTOM" in v.codes


# ------------------------------------------------------------------ port, rcm, region


def test_entering_the_phantom_8_mm_off_the_port_axis_is_rejected_before_the_rcm_is_engaged(scene, ik, safety_gate):
    vertical = np.array([0.0, 0.0, -1.0])
    p = scene.port.center_m
    q_off = approach(ik, p + [0.008, 0.0, -0.02], vertical, scene.home_q)
    v = safety_gate.check_pose(q_off)
    assert "TOOL_OUTSIDE_PORT" in v.codes and not v.ok
    q_in = approach(ik, p + [0.0, 0.0, -0.02], vertical, scene.home_q)
    assert safety_gate.check_pose(q_in).ok


def test_shaft_lying_on_the_skin_outside_the_port_is_rejected(scene, ik, safety_gate):
    # Tool horizontal-ish, its surface 1 mm into the skin, 30 mm from the port, tip not inside.
    p = scene.port.center_m
    tip = p + [0.0, 0.04, 0.001 - safety_gate.tool_radius_m]
    q = approach(ik, tip, [0.0, 1.0, -0.0], scene.home_q, back_m=0.05)
    assert "TOOL_OUTSIDE_PORT" in safety_gate.check_pose(q).codes


def test_rcm_drift_of_1_5_mm_is_rejected_and_0_5_mm_is_not(scene, safety_gate, stone_pose):
    root, tip = safety_gate.tool_points(stone_pose)
    axis = (tip - root) / np.linalg.norm(tip - root)
    side = np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    port = scene.port.center_m
    v = safety_gate.check(stone_pose, stone_pose, rcm_point=port + 0.0015 * side)
    assert v.codes == ("RCM_DRIFT",)
    assert "1.5" in v.reasons[0].text
    assert safety_gate.check(stone_pose, stone_pose, rcm_point=port + 0.0005 * side).ok


def test_tip_past_the_collecting_system_far_wall_is_outside_the_allowed_region(scene, ik, safety_gate):
    p, down = scene.port.center_m, scene.port.axis
    d_cs, d_past_cs, d_past_kidney, _ = _port_axis_depths(scene)
    in_cs = through_port(ik, scene, p + d_cs * down, scene.home_q)  # inside the collecting system
    assert safety_gate.check(in_cs, in_cs, rcm_point=p).ok
    past_cs = through_port(ik, scene, p + d_past_cs * down, in_cs)  # past its far wall, still in the kidney
    v = safety_gate.check(past_cs, past_cs, rcm_point=p)
    assert v.codes == ("TIP_OUTSIDE_ALLOWED",)
    assert "collecting system" in v.reasons[0].text
    past_kidney = through_port(ik, scene, p + d_past_kidney * down, past_cs)
    v = safety_gate.check(past_kidney, past_kidney, rcm_point=p)
    assert set(v.codes) == {"TIP_OUTSIDE_ALLOWED"}
    assert any("kidney" in r.text for r in v.reasons)


# ------------------------------------------------------------------ port collar (only its bore is free)


def _collar_cut_reason(v: Verdict) -> str:
    (reason,) = [r for r in v.reasons if r.code == "COLLISION_PORT"]
    return reason.text


def test_tip_1_5_mm_into_the_port_collar_is_rejected_as_a_pose_and_as_a_step(scene, ik, safety_gate):
    c, n, bore, outer, top, _ = collar_geometry(scene)
    d = across_port(scene)
    mid_wall = 0.5 * (bore + outer)
    q_in = approach(ik, c + mid_wall * d + (top + 0.0015) * n, n, scene.home_q)  # tool along the axis
    q_above = approach(ik, c + mid_wall * d + (top - 0.002) * n, n, q_in)  # 2 mm above the collar
    assert safety_gate.check_pose(q_above).ok
    v = safety_gate.check_pose(q_in)
    assert not v.ok and v.codes == ("COLLISION_PORT",)
    assert "port collar" in _collar_cut_reason(v)
    v = safety_gate.check(q_above, q_in, period_s=1.0)
    assert not v.ok and v.codes == ("COLLISION_PORT",)
    assert "of the step" in v.reasons[0].text


def test_shaft_tilted_22_deg_cutting_0_3_mm_into_the_collar_wall_is_rejected_as_a_pose_and_as_a_step(
    scene, ik, safety_gate
):
    r = safety_gate.tool_radius_m
    bore = collar_geometry(scene)[2]
    tip, u = tilted_line_at_collar_wall(scene, 22.0, 0.0003)
    q_cut = approach(ik, tip, u, scene.home_q)
    tip, u = tilted_line_at_collar_wall(scene, 22.0, -0.0003)
    q_clear = approach(ik, tip, u, q_cut)
    reach = shaft_reach_in_collar(scene, *safety_gate.tool_points(q_cut), r)
    assert reach - bore == pytest.approx(0.0003, abs=2e-5)  # brute force: the side is 0.3 mm into the wall
    v = safety_gate.check_pose(q_cut)  # no rcm: the rule is about the hardware
    assert not v.ok and v.codes == ("COLLISION_PORT",)
    assert "0.30 mm past the wall" in _collar_cut_reason(v)
    v = safety_gate.check(q_clear, q_cut, period_s=1.0)
    assert not v.ok and v.codes == ("COLLISION_PORT",)


def test_shaft_tilted_22_deg_passing_0_3_mm_clear_of_the_collar_wall_is_accepted(scene, ik, safety_gate):
    r = safety_gate.tool_radius_m
    bore = collar_geometry(scene)[2]
    tip, u = tilted_line_at_collar_wall(scene, 22.0, -0.0003)
    q_clear = approach(ik, tip, u, scene.home_q)
    tip, u = tilted_line_at_collar_wall(scene, 22.0, -0.0006)
    q_clearer = approach(ik, tip, u, q_clear)
    assert bore - shaft_reach_in_collar(scene, *safety_gate.tool_points(q_clear), r) == pytest.approx(0.0003, abs=2e-5)
    assert safety_gate.check_pose(q_clear).ok
    assert safety_gate.check(q_clearer, q_clear, period_s=1.0).ok
    assert safety_gate.check(q_clear, q_clearer, period_s=1.0).ok


def test_with_the_rcm_engaged_a_tilt_about_the_port_centre_into_the_collar_edge_is_rejected_and_0_3_mm_less_is_not(
    scene, ik, safety_gate
):
    """Pivoting about the port centre (on the skin, the collar's foot), the shaft's side meets the
    collar's top inner edge at the tilt where h tan(t) + r / cos(t) = bore radius (h the collar's height)."""
    from scipy.optimize import brentq

    c, n, bore, _, top, _ = collar_geometry(scene)
    d = across_port(scene)
    r = safety_gate.tool_radius_m

    def pose(past_wall_m, q0):
        th = brentq(lambda t: -top * math.tan(t) + r / math.cos(t) - (bore + past_wall_m), 0.05, 1.4)
        u = math.cos(th) * n + math.sin(th) * d
        return through_port(ik, scene, c + 0.02 / math.cos(th) * u, q0)

    q_cut = pose(0.0003, scene.home_q)
    q_clear = pose(-0.0003, q_cut)
    assert shaft_reach_in_collar(scene, *safety_gate.tool_points(q_cut), r) - bore == pytest.approx(0.0003, abs=2e-5)
    v = safety_gate.check_pose(q_cut, rcm_point=c)
    assert not v.ok and v.codes == ("COLLISION_PORT",)
    assert not safety_gate.check(q_clear, q_cut, rcm_point=c, period_s=1.0).ok
    assert safety_gate.check_pose(q_clear, rcm_point=c).ok


def test_a_sideways_sweep_of_the_tip_through_the_collar_wall_is_rejected_though_both_ends_are_clear(
    scene, ik, safety_gate
):
    # Tool along the axis, tip 1.5 mm below the collar's top: from the bore (4 mm off the axis,
    # its side 0.5 mm clear of the wall) to 2 mm beyond the outer wall; the wall lies between.
    c, n, bore, outer, top, _ = collar_geometry(scene)
    d = across_port(scene)
    r = safety_gate.tool_radius_m
    q_a = approach(ik, c + (bore - r - 0.0005) * d + (top + 0.0015) * n, n, scene.home_q)
    q_b = approach(ik, c + (outer + r + 0.002) * d + (top + 0.0015) * n, n, q_a)
    assert safety_gate.check_pose(q_a).ok and safety_gate.check_pose(q_b).ok
    v = safety_gate.check(q_a, q_b, period_s=1.0)
    assert v.codes == ("COLLISION_PORT",) and v.samples_checked > 1


# ------------------------------------------------------------------ joints and input


def test_joint_1_beyond_its_upper_limit_is_rejected(scene, safety_gate):
    q = np.array(scene.home_q)
    q_to = q.copy()
    q_to[0] = scene.limits.upper[0] + 0.01
    v = safety_gate.check(q_to, q_to)
    assert "JOINT_LIMIT" in v.codes and "joint 1" in v.reasons[0].text


@pytest.mark.parametrize("joint", range(6))
def test_a_step_1_percent_over_the_joint_speed_limit_is_rejected_and_1_percent_under_is_not(scene, safety_gate, joint):
    q = np.array(scene.home_q)
    fast = q.copy()
    fast[joint] += 1.01 * JOINT_SPEED_LIMITS_RAD_S[joint] * 1e-3
    v = safety_gate.check(q, fast)
    assert v.codes == ("JOINT_SPEED",)
    slow = q.copy()
    slow[joint] += 0.99 * JOINT_SPEED_LIMITS_RAD_S[joint] * 1e-3
    assert safety_gate.check(q, slow).ok
    # The period is a parameter: the same step is fine at 2 ms.
    assert safety_gate.check(q, fast, period_s=2e-3).ok


@pytest.mark.parametrize(
    "q_from, q_to, rcm, period",
    [
        ([0, 0, 0, 0, 0, math.nan], None, None, None),
        (None, [0, 0, math.inf, 0, 0, 0], None, None),
        ([0, 0, 0, 0, 0], None, None, None),
        (None, np.zeros((6, 1)), None, None),
        (None, "abcdef", None, None),
        (None, ["0"] * 6, None, None),
        (None, [True] * 6, None, None),
        (None, [0, 0, 0, 0, 0, 1j], None, None),
        (None, [0, 0, 0, 0, 0, None], None, None),
        (None, None, [0.19, 0.0], None),
        (None, None, [0.19, math.nan, 0.1], None),
        (None, None, None, -1e-3),
        (None, None, None, math.nan),
        (None, None, None, "fast"),
    ],
)
def test_malformed_input_is_a_bad_input_verdict_never_an_exception(scene, safety_gate, q_from, q_to, rcm, period):
    home = scene.home_q
    v = safety_gate.check(home if q_from is None else q_from, home if q_to is None else q_to, rcm, period)
    assert isinstance(v, Verdict) and not v.ok
    assert v.codes == ("BAD_INPUT",)
    assert len(v.reasons[0].text) > 10
    lim = safety_gate.limit(home if q_from is None else q_from, home if q_to is None else q_to, rcm, period)
    assert not lim.verdict.ok and lim.fraction == 0.0


def test_an_internal_error_rejects_with_the_error_text(scene, stone_pose, monkeypatch):
    gate = SafetyGate(scene)
    assert gate.check(stone_pose, stone_pose).ok

    def broken(*args, **kwargs):
        raise RuntimeError("surface index exploded")

    monkeypatch.setattr(gate._surfaces, "crossings", broken)
    v = gate.check(stone_pose, stone_pose)
    assert not v.ok and v.codes == ("INTERNAL_ERROR",)
    assert "surface index exploded" in v.reasons[0].text
    lim = gate.limit(stone_pose, stone_pose)
    assert lim.fraction == 0.0 and not lim.verdict.ok


# ------------------------------------------------------------------ limit()


def test_limit_returns_the_full_step_when_it_is_safe_and_a_partial_step_at_a_far_wall(scene, ik, safety_gate):
    p, down = scene.port.center_m, scene.port.axis
    d_cs, d_past_cs, _, wall = _port_axis_depths(scene)
    q_a = through_port(ik, scene, p + d_cs * down, scene.home_q)
    q_b = through_port(ik, scene, p + (d_cs + 0.001) * down, q_a)
    res = safety_gate.limit(q_a, q_b, rcm_point=p, period_s=1.0)
    assert res.fraction == 1.0 and np.allclose(res.q_safe, q_b) and res.verdict.ok
    q_far = through_port(ik, scene, p + d_past_cs * down, q_a)  # past the collecting system's far wall
    res = safety_gate.limit(q_a, q_far, rcm_point=p, period_s=1.0)
    assert not res.verdict.ok and "TIP_OUTSIDE_ALLOWED" in res.verdict.codes
    assert 0.0 < res.fraction < 1.0
    assert res.safe_verdict.ok
    assert safety_gate.check(q_a, res.q_safe, rcm_point=p, period_s=1.0).ok
    # The stop is inside the collecting system, within a few tenths of a mm of its far wall
    # (the joint-space step leaves the port axis by a hair).
    _, tip = safety_gate.tool_points(res.q_safe)
    assert inside(scene.collecting_system.mesh, [tip])[0]
    assert abs(float((tip - p) @ down) - wall) < 3e-4


def test_a_1_khz_stream_at_10_mm_s_toward_a_stone_is_accepted_with_the_default_period(scene, ik, safety_gate):
    port = scene.port.center_m
    goal = scene.stone_centers["stone_middle"]
    d = (goal - port) / np.linalg.norm(goal - port)
    start = goal - 0.003 * d  # the last 3 mm before the stone: 300 commands, 10 um apart
    q = through_port(ik, scene, start, scene.home_q)
    for k in range(1, 301):
        q_next = through_port(ik, scene, start + 1e-5 * k * d, q)
        v = safety_gate.check(q, q_next, rcm_point=port)
        assert v.ok, (k, v.reasons)
        q = q_next


def test_limit_scales_an_over_speed_step_down_to_the_speed_limit(scene, safety_gate):
    q = np.array(scene.home_q)  # tool in the air above the port
    fast = q.copy()
    fast[0] += 1.5 * JOINT_SPEED_LIMITS_RAD_S[0] * 1e-3
    res = safety_gate.limit(q, fast)
    assert res.verdict.codes == ("JOINT_SPEED",)
    assert res.fraction == pytest.approx(1 / 1.5, rel=1e-6)
    assert res.safe_verdict.ok
    assert res.q_safe[0] - q[0] == pytest.approx(JOINT_SPEED_LIMITS_RAD_S[0] * 1e-3, rel=1e-6)
