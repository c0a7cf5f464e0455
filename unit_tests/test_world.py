"""The pybullet twin: agrees with ik, follows commands no faster than the joint speed limits,
rejects bad joint input, and renders a non-trivial snapshot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from ik.params import JOINT_SPEED_LIMITS_RAD_S
from twin.world import JointCommandError, TwinWorld, WorldError
from unit_tests.conftest import random_q_in_limits

SPEED = np.array(JOINT_SPEED_LIMITS_RAD_S)


@pytest.fixture
def fresh(default_scene):
    with TwinWorld(default_scene) as w:
        yield w


def test_twin_loads_in_direct_mode_at_home(world, default_scene):
    np.testing.assert_array_equal(world.q, default_scene.home_q)
    assert world.urdf_path.name == "meca500.urdf"
    assert set(world.mesh_bodies) == set(default_scene.meshes)


def test_pybullet_tip_equals_ik_tip_for_1000_random_configurations(world, default_scene):
    robot = default_scene.robot()
    rng = np.random.default_rng(20261212)
    worst = 0.0
    for _ in range(1000):
        q = random_q_in_limits(rng, default_scene.limits)
        world.set_joint_state(q)
        worst = max(worst, float(np.linalg.norm(world.tip() - robot.tip(q))))
    assert worst < 1e-6


def test_pybullet_link_frames_are_the_mdh_frames(world, default_scene):
    robot = default_scene.robot()
    q = np.array([0.4, -0.3, 0.5, -1.0, 0.8, 2.0])
    world.set_joint_state(q)
    frames = robot.frames(q)
    for i, j in enumerate(world.joint_indices):
        np.testing.assert_allclose(world.link_pose(j), frames[i + 1], atol=1e-6)


def test_a_scene_with_another_tool_gets_a_matching_urdf(default_scene):
    scene = dataclasses.replace(default_scene, tool_length_m=0.2)
    robot = scene.robot()
    q = np.array([0.1, 0.2, -0.3, 0.4, 0.5, -0.6])
    with TwinWorld(scene) as w:
        assert w.urdf_path.name == "meca500.urdf" and "pcnl-twin-urdf-" in str(w.urdf_path)
        w.set_joint_state(q)
        np.testing.assert_allclose(w.tip(), robot.tip(q), atol=1e-6)
        tmp = w.urdf_path
    assert not tmp.exists()


def test_follower_moves_each_joint_no_faster_than_its_speed_limit(fresh, default_scene):
    start = fresh.q
    target = start + np.array([0.5, -0.4, 0.3, 1.0, -1.0, 1.5])
    fresh.command(target)
    dt = 0.001
    prev = fresh.q
    steps = 0
    while not fresh.at_target:
        q = fresh.step(dt)
        assert np.all(np.abs(q - prev) <= SPEED * dt + 1e-12)
        prev = q
        steps += 1
        assert steps < 100_000
    np.testing.assert_array_equal(fresh.q, target)
    # the slowest joint sets the time: ceil(|dq_i| / (v_i dt)) steps
    expected = int(np.ceil(np.max(np.abs(target - start) / (SPEED * dt)) - 1e-9))
    assert steps == expected


def test_follower_runs_at_full_speed_until_close(fresh):
    start = fresh.q
    fresh.command(start + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    fresh.step(0.1)
    assert fresh.q[0] - start[0] == pytest.approx(SPEED[0] * 0.1, rel=1e-12)
    np.testing.assert_array_equal(fresh.q[1:], start[1:])


def test_step_with_a_large_dt_lands_on_the_target_without_overshoot(fresh):
    target = fresh.q + 0.01
    fresh.command(target)
    np.testing.assert_array_equal(fresh.step(10.0), target)
    np.testing.assert_array_equal(fresh.step(10.0), target)


def test_set_joint_state_teleports_and_clears_the_command(fresh):
    q = fresh.q + 0.2
    fresh.set_joint_state(q)
    np.testing.assert_array_equal(fresh.q, q)
    assert fresh.at_target


@pytest.mark.parametrize(
    "q, match",
    [
        ([0.0] * 5, "6 joint angles"),
        ([0.0, 0.0, 0.0, float("nan"), 0.0, 0.0], "finite"),
        ([0.0, 0.0, 2.0, 0.0, 0.0, 0.0], "joint 3"),
        ([-3.1, 0.0, 0.0, 0.0, 0.0, 0.0], "joint 1"),
    ],
)
def test_bad_joint_input_is_rejected_and_nothing_moves(fresh, q, match):
    before, target = fresh.q, fresh.target
    for joints in (q, tuple(q)):  # a list, or a wire record's tuple (checked without numpy)
        with pytest.raises(JointCommandError, match=match):
            fresh.command(joints)
        with pytest.raises(JointCommandError, match=match):
            fresh.set_joint_state(joints)
    np.testing.assert_array_equal(fresh.q, before)
    np.testing.assert_array_equal(fresh.target, target)


def test_every_read_of_the_world_sees_the_last_joint_state_however_many_were_set(fresh, default_scene):
    """Joint writes reach pybullet when it is read: the tip, a link pose and a render always show
    the newest state, never an older one that was set between two reads."""
    robot = default_scene.robot()
    home = np.asarray(default_scene.home_q, dtype=float)
    for k in range(1, 4):
        for j in range(k):  # several states between two reads
            fresh.set_joint_state(tuple(float(v) for v in home + 0.05 * (j + 1)))
        expected = home + 0.05 * k
        np.testing.assert_allclose(fresh.tip(), robot.tip(expected), atol=1e-9)
        fresh.step(0.01)  # at its target already: nothing moves
        np.testing.assert_allclose(fresh.tip(), robot.tip(expected), atol=1e-9)
    fresh.command(home)
    fresh.step(10.0)  # the follower lands on home
    np.testing.assert_allclose(fresh.link_pose(fresh.tip_link)[:3, 3], robot.tip(home), atol=1e-9)


@pytest.mark.parametrize("dt", [0.0, -0.001, float("inf"), float("nan"), "0.001"])
def test_bad_dt_is_rejected(fresh, dt):
    with pytest.raises(ValueError, match="dt"):
        fresh.step(dt)


def test_closed_world_refuses_use(default_scene):
    w = TwinWorld(default_scene)
    w.close()
    w.close()  # idempotent
    with pytest.raises(WorldError, match="closed"):
        w.tip()
    with pytest.raises(WorldError, match="closed"):
        w.step(0.001)


def test_snapshot_is_a_non_trivial_png_with_the_scene_colours(world, default_scene, tmp_path):
    world.set_joint_state(default_scene.home_q)
    out = world.snapshot(tmp_path / "s.png", 320, 240)
    with Image.open(out) as png:
        img = np.asarray(png.convert("RGB")).astype(int)
    assert img.shape == (240, 320, 3)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200  # shaded geometry, not a blank frame
    assert img.std() > 20

    seen = world.visible_pixels()
    assert seen["robot"] > 500
    for name in ("kidney", "collecting_system", "renal_artery", "renal_vein", "colon", "pleura", "port"):
        assert seen[name] > 0, f"{name} not visible"
    assert all(seen[name] > 0 for name in default_scene.stones), "a stone is hidden"


def test_snapshot_cli_writes_a_png(tmp_path, default_scene):
    from twin.cli import main

    out = tmp_path / "cli.png"
    assert (
        main(
            ["snapshot", "--q", *map(str, default_scene.home_q), "--out", str(out), "--width", "160", "--height", "120"]
        )
        == 0
    )
    with Image.open(out) as png:
        assert png.size == (160, 120)
    assert main(["snapshot", "--q", "0", "0", "9", "0", "0", "0", "--out", str(tmp_path / "bad.png")]) == 2
    assert not (tmp_path / "bad.png").exists()
    assert main(["snapshot", "--scene", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "m.png")]) == 2


@settings(max_examples=60, deadline=None)
@given(
    start=st.lists(st.floats(-0.9, 0.9), min_size=6, max_size=6),
    goal=st.lists(st.floats(-0.9, 0.9), min_size=6, max_size=6),
    dts=st.lists(st.floats(1e-5, 0.05), min_size=1, max_size=40),
)
def test_follower_never_exceeds_speed_and_never_moves_away_from_the_target(world, start, goal, dts):
    world.set_joint_state(np.array(start))
    target = np.array(goal)
    world.command(target)
    prev = world.q
    for dt in dts:
        q = world.step(dt)
        assert np.all(np.abs(q - prev) <= SPEED * dt * (1 + 1e-12) + 1e-15)
        assert np.all(np.abs(target - q) <= np.abs(target - prev) + 1e-15)
        # a joint that is still short of its target moved at exactly its limit
        short = np.abs(target - q) > 0
        np.testing.assert_allclose(np.abs(q - prev)[short], (SPEED * dt)[short], rtol=1e-9)
        prev = q
