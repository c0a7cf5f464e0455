"""The committed Meca500 URDF is exactly what the generator makes from ik.params and the scene."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from ik.kinematics import mdh_matrix
from ik.params import JOINT_SPEED_LIMITS_DEG_S, JOINT_SPEED_LIMITS_RAD_S, MDH, MODIFIED_LIMITS
from twin import robot_geometry
from twin.assets_build import outputs, urdf
from twin.scene import pose_matrix


@pytest.fixture(scope="module")
def committed():
    return ET.parse(outputs.URDF_PATH).getroot()


def test_committed_urdf_equals_the_generator_output(default_scene):
    text = urdf.build_urdf(default_scene.tool_length_m, default_scene.tool_diameter_m, default_scene.limits)
    assert outputs.URDF_PATH.read_text(encoding="utf-8") == text, "stale URDF: run python -m twin.assets_build"


def test_check_mode_reports_everything_fresh():
    from twin.assets_build.__main__ import main

    assert main(["--check"]) == 0


def test_a_different_tool_or_limit_set_changes_the_urdf(default_scene):
    base = urdf.build_urdf(default_scene.tool_length_m, default_scene.tool_diameter_m, default_scene.limits)
    assert urdf.build_urdf(0.2, default_scene.tool_diameter_m, default_scene.limits) != base
    assert urdf.build_urdf(default_scene.tool_length_m, default_scene.tool_diameter_m, MODIFIED_LIMITS) != base


def test_joint_limits_and_speeds_come_from_ik_params(committed, default_scene):
    joints = [j for j in committed.findall("joint") if j.get("type") == "revolute"]
    assert [j.get("name") for j in joints] == list(urdf.JOINT_NAMES)
    for i, j in enumerate(joints):
        lim = j.find("limit")
        assert float(lim.get("lower")) == pytest.approx(default_scene.limits.lower[i], abs=1e-11)
        assert float(lim.get("upper")) == pytest.approx(default_scene.limits.upper[i], abs=1e-11)
        assert float(lim.get("velocity")) == pytest.approx(JOINT_SPEED_LIMITS_RAD_S[i], abs=1e-11)
        assert j.find("axis").get("xyz") == "0 0 1"
    # the Meca500 R3 joint speeds the issue names
    assert JOINT_SPEED_LIMITS_DEG_S == (150.0, 150.0, 180.0, 300.0, 300.0, 500.0)


def _origin(el) -> np.ndarray:
    o = el.find("origin")
    return pose_matrix(np.array(o.get("xyz").split(), float), np.array(o.get("rpy").split(), float))


def test_joint_origins_reproduce_the_mdh_table(committed):
    joints = [j for j in committed.findall("joint") if j.get("type") == "revolute"]
    for i, j in enumerate(joints):
        row = MDH[i]
        q = 0.37 * (i + 1)
        c, s = math.cos(q), math.sin(q)
        rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        expected = mdh_matrix(row.alpha_rad, row.a_m, q + row.theta_offset_rad, row.d_m)
        np.testing.assert_allclose(_origin(j) @ rz, expected, atol=1e-11)


def test_tool_tip_is_the_mdh_tool_row(committed, default_scene):
    tip = next(j for j in committed.findall("joint") if j.get("name") == "tool_tip_joint")
    np.testing.assert_allclose(_origin(tip)[:3, 3], [0.0, -default_scene.tool_length_m, 0.0], atol=1e-12)


def test_every_link_shape_and_the_tool_appear_as_visual_and_collision(committed, default_scene):
    names = {}
    for link in committed.findall("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                names.setdefault(el.get("name"), set()).add((link.get("name"), tag))
    shapes = robot_geometry.robot_shapes(default_scene.tool_length_m, default_scene.tool_diameter_m)
    for s in shapes:
        link = urdf.TOOL_LINK_NAME if s.name.startswith("tool_") else urdf.LINK_NAMES[s.link]
        assert names.get(s.name) == {(link, "visual"), (link, "collision")}, s.name
    shaft = next(el for el in committed.iter("collision") if el.get("name") == "tool_shaft").find("geometry/cylinder")
    assert float(shaft.get("radius")) == pytest.approx(default_scene.tool_diameter_m / 2.0)
    assert float(shaft.get("length")) == pytest.approx(default_scene.tool_length_m)
