"""The gate's building blocks on small synthetic geometry: kinematics, crossings, angles,
thickness, the sub-sampling bound, box detection and the config checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ik import DEFAULT_LIMITS, Meca500, point_to_segment_distance
from ik.kinematics import frame_poses
from twin.gate import GateConfig, GateConfigError
from twin.gate.geometry import (
    CollarCheck,
    CollarTube,
    GeometryError,
    SurfaceSet,
    _ellipse_arc_max,
    estimate_thickness_m,
    is_box,
    segment_segment_distance,
)
from twin.gate.parts import RobotPart, inflated_size
from twin.meshtools import segment_crossings, segment_triangle_intersections

LO, HI = DEFAULT_LIMITS.lower_array, DEFAULT_LIMITS.upper_array
q_strategy = st.tuples(*[st.floats(float(lo), float(hi)) for lo, hi in zip(LO, HI, strict=True)])
unit = st.floats(-1.0, 1.0)


@settings(max_examples=40, deadline=None)
@given(q_strategy)
def test_gate_kinematics_agree_with_ik_frames(safety_gate, default_scene, q):
    robot = default_scene.robot()
    ref = robot.frames(np.array(q))
    mine = frame_poses(q)
    for i in range(7):
        R, p = mine[i]
        assert np.allclose(np.array(R).reshape(3, 3), ref[i][:3, :3], atol=1e-12)
        assert np.allclose(p, ref[i][:3, 3], atol=1e-12)
    root, tip = safety_gate.tool_points(np.array(q))
    assert np.allclose(root, ref[6][:3, 3], atol=1e-12)
    assert np.allclose(tip, robot.tip(np.array(q)), atol=1e-12)


@pytest.fixture(scope="module")
def blob():
    """A closed, non-convex test surface: a sphere with a dent, plus a box beside it."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    v = s.vertices.copy()
    dent = v[:, 2] > 0.02
    v[dent, 2] = 0.02 - (v[dent, 2] - 0.02)
    s = trimesh.Trimesh(v, s.faces, process=False)
    box = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    box.apply_translation((0.06, 0.0, 0.0))
    return [s, box]


def _meets_an_edge(mesh, p0, p1, tol=1e-9) -> bool:
    """Does the segment meet a triangle of the mesh within ``tol`` (barycentric) of its edges?
    There the strict scan and the gate's edge-inclusive test may round differently."""
    tri = mesh.triangles
    t, u, v, ok = segment_triangle_intersections(p0, p1 - p0, tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    w = np.minimum(np.minimum(u, v), 1.0 - u - v)
    return bool(np.any(ok & (t >= 0.0) & (t <= 1.0) & (np.abs(w) <= tol)))


@settings(max_examples=60, deadline=None)
@given(st.tuples(unit, unit, unit), st.tuples(unit, unit, unit))
def test_surface_crossings_match_a_brute_force_scan(blob, a, b):
    surf = SurfaceSet(blob, ["blob", "box"])
    p0 = np.array(a) * 0.08
    p1 = np.array(b) * 0.08
    assume(np.linalg.norm(p1 - p0) > 1e-6)
    assume(not any(_meets_an_edge(mesh, p0, p1) for mesh in blob))
    got = surf.crossings(tuple(p0), tuple(p1))
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    for k, mesh in enumerate(blob):
        # Reference: every triangle hit, merged where a line meets an edge or vertex (one
        # crossing, or an in-and-out pair where the line only touches the surface there).
        expected = []
        for r in segment_crossings(mesh, p0, p1):
            sign = bool(d @ r.normal < 0)
            if expected and abs(r.distance_m - expected[-1][0]) <= 1e-9:
                expected[-1][1].add(sign)
            else:
                expected.append((r.distance_m, {sign}))
        flat = [(dist, e) for dist, signs in expected for e in sorted(signs, reverse=True)]
        mine = [c for c in got if c.surface == k]
        assert [c.entering for c in mine] == [e for _, e in flat]
        assert [c.s_m for c in mine] == pytest.approx([x for x, _ in flat], abs=1e-9)


def test_a_line_through_a_shared_vertex_counts_once():
    s = trimesh.creation.icosphere(subdivisions=1, radius=0.03)
    surf = SurfaceSet([s], ["ball"])
    top = s.vertices[np.argmax(s.vertices[:, 2])]
    got = surf.crossings(tuple(top + [0, 0, 0.02]), tuple(top - [0, 0, 0.02]))
    assert [c.entering for c in got] == [True]


@pytest.mark.parametrize("angle_deg", [19.9, 20.1, 45.0, 90.0])
def test_crossing_angle_is_measured_to_the_surface_plane(angle_deg):
    slab = trimesh.creation.box(extents=(0.2, 0.2, 0.02))
    tilt = trimesh.transformations.rotation_matrix(math.radians(33.0), [1.0, 0.0, 0.0])
    slab.apply_transform(tilt)
    n = tilt[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the top face's normal
    t = tilt[:3, :3] @ np.array([0.0, 1.0, 0.0])
    th = math.radians(angle_deg)
    u = -math.sin(th) * n + math.cos(th) * t
    top = 0.01 * n
    p0, p1 = top - 0.03 * u, top + 0.002 * u
    (c,) = SurfaceSet([slab], ["slab"]).crossings(tuple(p0), tuple(p1))
    assert c.entering
    assert math.degrees(math.asin(c.sin_angle)) == pytest.approx(angle_deg, abs=1e-9)


def test_thickness_estimate_finds_a_thin_slab_and_a_tube_diameter():
    slab = trimesh.creation.box(extents=(0.1, 0.004, 0.06))
    assert estimate_thickness_m(slab) == pytest.approx(0.004, rel=1e-6)
    tube = trimesh.creation.capsule(height=0.05, radius=0.003, count=[24, 12])
    assert 0.0055 < estimate_thickness_m(tube) <= 0.006 + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.tuples(unit, unit, unit), st.tuples(unit, unit, unit), st.tuples(unit, unit, unit))
def test_point_to_segment_distance_matches_dense_sampling(p, a, b):
    p, a, b = (np.array(v) for v in (p, a, b))
    ts = np.linspace(0.0, 1.0, 20001)
    dense = np.min(np.linalg.norm(a[None, :] + ts[:, None] * (b - a)[None, :] - p[None, :], axis=1))
    assert point_to_segment_distance(p, a, b) == pytest.approx(dense, abs=2e-4)
    assert point_to_segment_distance(p, a, b) <= dense + 1e-12


@settings(max_examples=25, deadline=None)
@given(q_strategy, st.tuples(*[st.floats(-0.4, 0.4)] * 6))
def test_no_robot_point_moves_more_than_the_substep_between_sub_samples(safety_gate, q, dq):
    gate = safety_gate
    a = np.array(q)
    b = np.clip(a + np.array(dq), LO, HI)
    n = gate.substeps_for(tuple(a), tuple(b))
    # Dense path of the tip, the frame origins and the centres of the shapes.
    pts = []
    for s in np.linspace(0.0, 1.0, 40 * n + 1):
        fr = frame_poses(tuple(a + s * (b - a)))
        _, tip = gate.tool_points(a + s * (b - a))
        pts.append([tip] + [np.array(p) for _, p in fr])
    pts = np.array(pts)
    per_sub = pts.reshape(-1, pts.shape[1], 3)
    for k in range(n):
        seg = per_sub[40 * k : 40 * (k + 1) + 1]
        length = np.sum(np.linalg.norm(np.diff(seg, axis=0), axis=2), axis=0)
        assert np.all(length <= gate.substep_m * (1 + 1e-6)), (k, n, length.max(), gate.substep_m)


def test_substep_comes_from_the_thinnest_structure_and_the_shaft_radius(safety_gate):
    g = safety_gate
    assert g.min_structure_thickness_m == pytest.approx(0.003, rel=1e-3)  # the port collar's height (the pleura: 4 mm)
    assert g.substep_m == pytest.approx((g.min_structure_thickness_m / 2 + g.tool_radius_m) / 2)


def test_box_meshes_become_exact_fcl_boxes_and_others_do_not():
    b = trimesh.creation.box(extents=(0.1, 0.004, 0.06))
    b.apply_transform(trimesh.transformations.rotation_matrix(0.4, [1.0, 0.3, 0.0]))
    ok, ext, _ = is_box(b)
    assert ok and np.allclose(sorted(ext), sorted((0.1, 0.004, 0.06)))
    assert not is_box(trimesh.creation.cylinder(radius=0.01, height=0.02))[0]


@pytest.mark.parametrize(
    "field, value",
    [
        ("period_s", 0.0),
        ("rcm_tolerance_m", -1e-3),
        ("nogo_margin_m", math.nan),
        ("surface_angle_min_deg", 95.0),
        ("max_substeps", 0),
    ],
)
def test_bad_gate_config_is_refused_with_the_field_named(field, value):
    with pytest.raises(GateConfigError, match=field):
        GateConfig(**{field: value})


def test_the_stone_access_check_judges_the_surface_angle_by_the_gates_limit():
    from twin.scene_check import MIN_SURFACE_ANGLE_RAD

    assert math.degrees(MIN_SURFACE_ANGLE_RAD) == pytest.approx(GateConfig().surface_angle_min_deg, abs=1e-12)


@pytest.fixture(scope="module")
def kidney_sets(default_scene):
    k, cs = default_scene.kidney.mesh, default_scene.collecting_system.mesh
    fast = SurfaceSet([k, cs], ["kidney", "cs"])
    full = SurfaceSet([k, cs], ["kidney", "cs"])
    full.MAX_CONTACTS = 1  # every query with a contact takes the full-scan path
    full._req = type(fast._req)(num_max_contacts=1, enable_contact=True)
    return k, fast, full


@settings(max_examples=30, deadline=None)
@given(st.tuples(unit, unit, unit), st.tuples(unit, unit, unit))
def test_kidney_crossings_via_fcl_candidates_match_the_exact_full_scan(kidney_sets, a, b):
    """The thin-probe fcl candidate search finds exactly what scanning every triangle finds,
    on the real kidney and collecting system (the full scan is the fallback when fcl saturates)."""
    k, fast, full = kidney_sets
    centre = k.bounds.mean(axis=0)
    half = 0.5 * (k.bounds[1] - k.bounds[0]) * 1.3
    p0 = tuple(centre + np.array(a) * half)
    p1 = tuple(centre + np.array(b) * half + np.array([0.0, 0.0, 0.05]))
    got, ref = fast.crossings(p0, p1), full.crossings(p0, p1)
    assert [(c.surface, c.entering, c.triangle) for c in got] == [(c.surface, c.entering, c.triangle) for c in ref]
    assert [c.s_m for c in got] == pytest.approx([c.s_m for c in ref], abs=1e-12)


@settings(max_examples=80, deadline=None)
@given(*[st.tuples(unit, unit, unit)] * 4)
def test_segment_segment_distance_matches_dense_sampling(p1, q1, p2, q2):
    p1, q1, p2, q2 = (np.array(v) for v in (p1, q1, p2, q2))
    ts = np.linspace(0.0, 1.0, 801)
    A = p1[None, :] + ts[:, None] * (q1 - p1)[None, :]
    B = p2[None, :] + ts[:, None] * (q2 - p2)[None, :]
    dense = np.min(np.linalg.norm(A[:, None, :] - B[None, :, :], axis=2))
    d = segment_segment_distance(p1, q1, p2, q2)
    assert d <= dense + 1e-12
    assert d == pytest.approx(dense, abs=6e-3)


def test_segment_segment_distance_of_a_tiny_segment_touching_a_long_one_is_zero():
    """A nearly zero-length segment is not a parallel one: an absolute parallel threshold gave 1.0
    here although the segments touch (found by hypothesis)."""
    assert segment_segment_distance((0, 0, 1), (0, 0, 0), (0, 0, 0), (0, 3.6e-10, 0)) == pytest.approx(0.0, abs=1e-12)


def test_segment_segment_distance_never_exceeds_the_truth_for_nearly_parallel_segments():
    # two 1 m segments crossing at their middles at 1e-7 rad: the true distance is 0
    a = 1e-7
    d = segment_segment_distance(
        (-0.5, 0, 0),
        (0.5, 0, 0),
        (-0.5 * math.cos(a), -0.5 * math.sin(a), 0),
        (0.5 * math.cos(a), 0.5 * math.sin(a), 0),
    )
    assert d == pytest.approx(0.0, abs=1e-12)


def test_segment_segment_distance_of_parallel_and_degenerate_segments():
    assert segment_segment_distance((0, 0, 0), (1, 0, 0), (0.5, 0.2, 0), (2, 0.2, 0)) == pytest.approx(0.2)
    assert segment_segment_distance((0, 0, 0), (1, 0, 0), (1.5, 0.0, 0), (2, 0.0, 0)) == pytest.approx(0.5)
    assert segment_segment_distance((0, 0, 0), (0, 0, 0), (0, 1, 0), (0, 1, 0)) == pytest.approx(1.0)
    assert segment_segment_distance((0, 0, 0), (0, 0, 0), (-1, 1, 0), (1, 1, 0)) == pytest.approx(1.0)


@settings(max_examples=40, deadline=None)
@given(q_strategy)
def test_broad_phase_never_hides_a_table_phantom_or_self_contact(safety_gate, q):
    """Brute force (every checked shape pair through fcl, posed with ik.Meca500.frames) finds
    exactly the contacts the gate reports."""
    import fcl

    g = safety_gate
    frames = Meca500(g.tool_length_m).frames(np.array(q))

    def pose(p, obj):
        T = np.eye(4)
        T[:3, :3] = np.array(p.local_R).reshape(3, 3)
        T[:3, 3] = p.local_p
        W = frames[p.link] @ T
        obj.setTransform(fcl.Transform(W[:3, :3], W[:3, 3]))
        return obj

    def hit(a, b):
        return fcl.collide(a, b, fcl.CollisionRequest(), fcl.CollisionResult()) > 0

    expected = set()
    shaft = g._shaft
    for j in range(2, 7):
        for p in g._link_parts[j]:
            if hit(pose(p, p.env), g._table.obj):
                expected.add(f"{p.name} would come within 2 mm of the table")
    if hit(pose(shaft, shaft.env), g._table.obj):
        expected.add("tool_shaft would come within 2 mm of the table")
    for j in range(1, 7):
        for p in g._link_parts[j]:
            for stc in g._phantom:
                if hit(pose(p, p.env), stc.obj):
                    expected.add(f"{p.name} would come within 2 mm of the {stc.name}")
    for ja, jb in g._link_pairs:
        for pa in g._link_parts[ja]:
            for pb in g._link_parts[jb]:
                if hit(pose(pa, pa.self_obj), pose(pb, pb.self_obj)):
                    expected.add(f"{pa.name} and {pb.name} would come within 2 mm of each other")
    for j in g._shaft_links:
        for p in g._link_parts[j]:
            if hit(pose(p, p.self_obj), pose(shaft, shaft.self_obj)):
                expected.add(f"{p.name} and tool_shaft would come within 2 mm of each other")
    found = g._check_configuration(tuple(q), None)
    got = {r.text for r in found.reasons if r.code in ("COLLISION_TABLE", "COLLISION_PHANTOM", "COLLISION_SELF")}
    assert got == expected


@pytest.mark.parametrize("margin_m", [0.0, 0.002, 0.01])
def test_broad_phase_bounds_contain_every_inflated_robot_shape(margin_m):
    from twin import robot_geometry as rg

    for shape in rg.robot_shapes(0.15, 0.003):
        part = RobotPart(shape, margin_m, margin_m)
        grown = rg.Shape(shape.name, shape.link, shape.kind, inflated_size(shape, margin_m), shape.transform)
        v = np.asarray(grown.mesh(sections=48).vertices)  # link frame
        centre = np.asarray(part.local_p)
        assert np.max(np.linalg.norm(v - centre, axis=1)) <= part.r_env + 1e-12
        if part.seg is not None:
            a, b = part.seg
            d = max(point_to_segment_distance(p, a, b) for p in v)
            assert d <= part.seg_r_env + 1e-12, (shape.name, d, part.seg_r_env)


# ------------------------------------------------------------------ the port collar tube


def test_the_default_collar_is_a_3_mm_tube_from_the_6_mm_bore_to_10_mm_around_the_port_axis(default_scene):
    port = default_scene.port
    mesh = default_scene.port_mesh.mesh
    tube = CollarTube.from_mesh(mesh, port.center_m, port.axis, port.radius_m)
    assert tube.inner_radius_m == port.radius_m
    assert tube.outer_radius_m == pytest.approx(0.010, abs=1e-8)
    assert (tube.axial_lo_m, tube.axial_hi_m) == pytest.approx((-0.003, 0.0), abs=1e-8)  # out of the skin
    assert tube.thickness_m == pytest.approx(0.003, abs=1e-8)
    lo, hi = tube.bounds()
    assert np.all(mesh.bounds[0] >= np.array(lo) - 1e-12) and np.all(mesh.bounds[1] <= np.array(hi) + 1e-12)


def test_a_collar_mesh_reaching_into_the_sheath_bore_is_refused():
    ring = trimesh.creation.annulus(r_min=0.004, r_max=0.010, height=0.003, sections=32)
    with pytest.raises(GeometryError, match="bore"):
        CollarTube.from_mesh(ring, (0.0, 0.0, 0.0015), (0.0, 0.0, -1.0), 0.006)


#: A synthetic collar with a slanted axis, and a short shaft (dense sampling stays fine).
_AXIS = np.array([0.3, -0.2, -0.93]) / np.linalg.norm([0.3, -0.2, -0.93])
_TUBE = CollarTube((0.01, 0.02, 0.03), tuple(_AXIS.tolist()), 0.006, 0.010, -0.003, 0.0)
_SHAFT_L, _SHAFT_R = 0.03, 0.0015


def _tube_frame():
    c = np.array(_TUBE.center_m)
    d = np.cross(_AXIS, [1.0, 0.0, 0.0])
    d /= np.linalg.norm(d)
    return c, _AXIS, d, np.cross(_AXIS, d)


def _sampled_shaft(root, u, radial_fractions, n_ang=360, n_t=1000):
    """Distances from the axis of points of the shaft (side and discs at the given fractions of its
    radius, the flat ends) within the collar's slab, sampled where the centre line can reach the
    slab, and the t spacing used."""
    c, n, _, _ = _tube_frame()
    a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    alpha_o, k = float((root - c) @ n), float(u @ n)
    lo, hi = _TUBE.axial_lo_m - _SHAFT_R, _TUBE.axial_hi_m + _SHAFT_R
    if abs(k) > 1e-9:
        t0, t1 = sorted(((lo - alpha_o) / k, (hi - alpha_o) / k))
        t0, t1 = max(t0, 0.0), min(t1, _SHAFT_L)
    else:
        t0, t1 = (0.0, _SHAFT_L) if lo <= alpha_o <= hi else (1.0, 0.0)
    if t0 > t1:
        return None, None
    ts = np.linspace(t0, t1, n_t)
    ph = np.linspace(0.0, 2.0 * np.pi, n_ang, endpoint=False)
    ring = np.cos(ph)[:, None] * a + np.sin(ph)[:, None] * b
    pts = [root + ts[:, None, None] * u + _SHAFT_R * f * ring[None, :, :] for f in radial_fractions]
    for t_end in (0.0, _SHAFT_L):  # the flat end discs
        pts += [(root + t_end * u + _SHAFT_R * f * ring)[None] for f in np.linspace(0.0, 1.0, 16)]
    P = np.concatenate([p.reshape(-1, 3) for p in pts]) - c
    al = P @ n
    rho = np.linalg.norm(P - al[:, None] * n[None, :], axis=1)
    eps = CollarCheck.EPS_M  # touching a face is not entering: the check's slab is shrunk by 1 nm
    keep = (al >= _TUBE.axial_lo_m + eps) & (al <= _TUBE.axial_hi_m - eps)
    return rho[keep], (ts[1] - ts[0] if len(ts) > 1 else 0.0)


_shaft_pose = st.tuples(
    st.floats(0.0, 0.014),
    st.floats(0.0, 2 * math.pi),
    st.floats(-0.006, 0.003),  # a point on the centre line
    st.floats(0.0, math.pi),
    st.floats(0.0, 2 * math.pi),  # direction
    st.floats(0.0, 1.0),  # where along the shaft that point is
)


def _shaft_from(pose):
    rho, az, alpha, pol, azu, f = pose
    c, n, d, e = _tube_frame()
    p = c + alpha * n + rho * (math.cos(az) * d + math.sin(az) * e)
    u = math.cos(pol) * n + math.sin(pol) * (math.cos(azu) * d + math.sin(azu) * e)
    return p - f * _SHAFT_L * u, u


@settings(max_examples=50, deadline=None)
@given(_shaft_pose)
def test_collar_max_radius_is_exact_against_dense_sampling_of_the_shaft(pose):
    root, u = _shaft_from(pose)
    check = CollarCheck(_TUBE, _SHAFT_L, _SHAFT_R)
    got = check.max_radius(tuple(root), tuple(u))
    rho, dt = _sampled_shaft(root, u, (1.0,))
    if rho is None or len(rho) == 0:
        # Nothing sampled in the slab: the shaft at most grazes its faces (within a sample spacing).
        assert got is None or got <= 0.03
        return
    assert got is not None
    assert got >= rho.max() - 1e-12  # never below a real point of the shaft
    assert got <= rho.max() + dt + _SHAFT_R * 2 * math.pi / 360 + 1e-12  # and within the sampling's resolution


@settings(max_examples=60, deadline=None)
@given(_shaft_pose)
def test_collar_penetration_agrees_with_dense_sampling_of_the_solid_shaft(pose):
    root, u = _shaft_from(pose)
    check = CollarCheck(_TUBE, _SHAFT_L, _SHAFT_R)
    got = check.penetration(tuple(root), tuple(u))
    rho, dt = _sampled_shaft(root, u, (0.0, 0.5, 1.0), n_ang=180, n_t=500)
    tol = (dt or 0.0) + _SHAFT_R * math.pi / 180 + 0.5 * _SHAFT_R  # t, angle and radius spacing
    r_in, r_out = _TUBE.inner_radius_m, _TUBE.outer_radius_m
    sampled = rho if rho is not None else np.zeros(0)
    if got is None:
        missed = (sampled > r_in + 1e-9) & (sampled < r_out - 1e-9)
        assert not np.any(missed), "a shaft point inside the collar was missed"
    else:
        assert np.any((sampled > r_in - tol) & (sampled < r_out + tol)), "a penetration no shaft point shows"
        assert got > r_in


def test_collar_cut_depth_of_a_tilted_shaft_is_the_ellipse_semi_axis_past_its_centre():
    """A shaft tilted by t, centre line crossing the top face x from the axis (toward the tilt): the
    cut of its side by that face is an ellipse of semi-axis r / cos t, so it reaches x + r / cos t."""
    c, n, d, _ = _tube_frame()
    check = CollarCheck(_TUBE, _SHAFT_L, _SHAFT_R)
    for tilt_deg in (0.0, 10.0, 22.0, 40.0):
        th = math.radians(tilt_deg)
        u = math.cos(th) * n + math.sin(th) * d
        x = _TUBE.inner_radius_m - _SHAFT_R / math.cos(th) + 0.0003  # 0.3 mm into the wall at the top face
        top = c + _TUBE.axial_lo_m * n - x * d
        root = top - 0.01 * u
        reach = check.max_radius(tuple(root), tuple(u))
        assert reach == pytest.approx(x + _SHAFT_R / math.cos(th), abs=1e-8)  # (the 1 nm shrink)
        assert check.penetration(tuple(root), tuple(u)) is not None
        x -= 0.0006  # 0.3 mm clear
        root = c + _TUBE.axial_lo_m * n - x * d - 0.01 * u
        assert check.penetration(tuple(root), tuple(u)) is None


@pytest.mark.parametrize("past_m, hit", [(0.0003, True), (-0.0003, False)])
def test_collar_outer_wall_and_top_face_contacts_from_outside_are_exact(past_m, hit):
    """From outside the rim (the shaft reaches beyond the outer radius, so the outer solid
    cylinder decides): a shaft along the axis whose side is ``past_m`` inside the outer wall, and
    a shaft lying across the top face ``past_m`` deep into it (|k| = 0: the rims decide)."""
    c, n, d, e = _tube_frame()
    check = CollarCheck(_TUBE, _SHAFT_L, _SHAFT_R)
    # Along the axis, tip 1.5 mm below the top face, its side reaching past_m inside the outer radius.
    x = _TUBE.outer_radius_m + _SHAFT_R - past_m
    tip = c + (_TUBE.axial_lo_m + 0.0015) * n + x * d
    got = check.penetration(tuple(tip - _SHAFT_L * n), tuple(n))
    assert (got is not None) == hit
    # Across the top face, over the bore and both walls, its underside past_m below the face.
    mid = c + (_TUBE.axial_lo_m - _SHAFT_R + past_m) * n
    root = mid - 0.5 * _SHAFT_L * e
    got = check.penetration(tuple(root), tuple(e))
    assert (got is not None) == hit
    if hit:
        assert got > _TUBE.outer_radius_m  # it spans the collar


_len_m = st.floats(-0.01, 0.01)
_axis_m = st.floats(0.0002, 0.005)


@settings(max_examples=300, deadline=None)
@given(
    _len_m,
    st.one_of(st.just(0.0), _len_m),
    st.one_of(_axis_m, _axis_m.map(lambda a: -a)),
    _axis_m,
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
)
def test_the_collar_arc_maximum_is_exact_against_dense_sampling_of_the_arc(mu, mv, A, B, x1, x2):
    """The closed-form search (monotone pieces of the critical-point condition, Newton in each)
    finds the farthest point of every arc: never below a sampled point of it, and within the
    sampling's resolution above the densest sample."""
    x_lo, x_hi = min(x1, x2), max(x1, x2)
    got = _ellipse_arc_max(mu, mv, A, B, x_lo, x_hi)
    phi = np.linspace(math.acos(x_hi), math.acos(x_lo), 20001)  # x = cos(phi), y = +-sin(phi)
    x, y = np.cos(phi), np.sin(phi)
    sampled = max(np.hypot(mu + A * x, mv + B * y).max(), np.hypot(mu + A * x, mv - B * y).max())
    step = float(phi[1] - phi[0]) if len(phi) > 1 else 0.0
    assert got >= sampled - 1e-15
    assert got <= sampled + max(abs(A), B) * step + 1e-15
