"""Link shapes: well-formed, watertight, in proportion with the MDH table, usable by python-fcl."""

from __future__ import annotations

import math

import fcl
import numpy as np
import pytest

from ik import Meca500
from twin import robot_geometry as rg


def test_every_shape_meshes_watertight_and_modest():
    for s in rg.robot_shapes(0.150, 0.003):
        m = s.mesh()
        assert m.is_watertight and m.volume > 0, s.name
        assert len(m.faces) <= 2000, s.name


def test_fcl_primitive_matches_the_mesh_extent():
    for s in rg.robot_shapes(0.150, 0.003):
        g = s.fcl_geometry()
        local = s.mesh()
        local.apply_transform(np.linalg.inv(s.transform))
        ext = local.extents
        if s.kind == "box":
            assert isinstance(g, fcl.Box)
            np.testing.assert_allclose(ext, s.size, atol=1e-12)
        elif s.kind in ("cylinder", "capsule"):
            assert isinstance(g, fcl.Cylinder if s.kind == "cylinder" else fcl.Capsule)
            r, length = s.size
            assert ext[2] == pytest.approx(length + (2 * r if s.kind == "capsule" else 0.0), abs=1e-9)


def test_shaft_runs_from_the_flange_origin_to_the_tip_for_any_tool_length():
    for length in (0.10, 0.150, 0.23):
        robot = Meca500(tool_length=length)
        _, shaft = rg.tool_shapes(length, 0.003)
        q = np.array([0.3, -0.2, 0.4, 0.5, -0.6, 0.7])
        T = robot.frames(q)[6] @ shaft.transform
        half = length / 2.0
        np.testing.assert_allclose(T[:3, 3] + half * T[:3, 2], robot.tip(q), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3] - half * T[:3, 2], robot.flange(q)[:3, 3], atol=1e-12)


def test_holder_clamps_the_shaft_root_in_front_of_the_flange():
    holder, shaft = rg.tool_shapes(0.150, 0.003)
    flange = next(s for s in rg.LINK_SHAPES if s.name == "flange")
    root = np.zeros(3)  # frame-6 origin: shaft root
    local = np.linalg.inv(holder.transform) @ np.append(root, 1.0)
    assert np.all(np.abs(local[:3]) <= np.array(holder.size) / 2.0)
    # flange disc ends behind the holder (no overlap with the shaft)
    assert flange.transform[2, 3] + flange.size[1] / 2.0 <= -holder.size[1] / 2.0 + 1e-12


def test_upper_arm_and_forearm_follow_the_mdh_lengths():
    upper = next(s for s in rg.LINK_SHAPES if s.name == "upper_arm")
    assert upper.size[1] == pytest.approx(0.135)
    robot = Meca500()
    q = np.zeros(6)
    F = robot.frames(q)
    ends = [F[2] @ upper.transform @ np.array([0, 0, z, 1.0]) for z in (-0.0675, 0.0675)]
    np.testing.assert_allclose(ends[0][:3], F[2][:3, 3], atol=1e-12)
    np.testing.assert_allclose(ends[1][:3], F[3][:3, 3], atol=1e-12)


def test_invalid_shapes_are_rejected_with_the_reason():
    with pytest.raises(ValueError, match="kind"):
        rg.Shape("x", 1, "cone", (1.0,), np.eye(4))
    with pytest.raises(ValueError, match="positive sizes"):
        rg.Shape("x", 1, "box", (1.0, 0.0, 1.0), np.eye(4))
    with pytest.raises(ValueError, match="tool_diameter_m"):
        rg.tool_shapes(0.15, 0.05)
    with pytest.raises(ValueError, match="tool_length_m"):
        rg.tool_shapes(-0.15, 0.003)
    with pytest.raises(ValueError, match="link"):
        rg.link_shapes(7)


def test_arm_at_home_does_not_touch_itself_beyond_adjacent_links(default_scene):
    robot = default_scene.robot()
    F = robot.frames(default_scene.home_q)
    shapes = rg.robot_shapes(default_scene.tool_length_m, default_scene.tool_diameter_m)
    objs = [
        (
            s,
            fcl.CollisionObject(
                s.fcl_geometry(), fcl.Transform((F[s.link] @ s.transform)[:3, :3], (F[s.link] @ s.transform)[:3, 3])
            ),
        )
        for s in shapes
    ]
    for i, (a, oa) in enumerate(objs):
        for b, ob in objs[i + 1 :]:
            pair = tuple(sorted((a.link, b.link)))
            if a.link == b.link or pair in rg.ADJACENT_PAIRS:
                continue
            assert not fcl.collide(oa, ob, fcl.CollisionRequest(), fcl.CollisionResult()), (a.name, b.name)
    assert math.isclose(np.linalg.det(F[6][:3, :3]), 1.0)
