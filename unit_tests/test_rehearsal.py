"""Pure-sim rehearsal end to end: trainee -> IK -> gate -> twin arm -> haptic field."""

from __future__ import annotations

import numpy as np
import pytest

from twin.rehearsal import run_rehearsal


@pytest.fixture(scope="module")
def lower_field(default_scene, tmp_path_factory):
    from haptics.defaults import default_field

    return default_field(default_scene, target="stone_lower", cache_dir=tmp_path_factory.mktemp("fields"))


@pytest.fixture(scope="module")
def trials(default_scene, safety_gate, world, lower_field):
    return {
        h: run_rehearsal(default_scene, safety_gate, world, lower_field, "stone_lower", haptics=h, rate_hz=250.0)
        for h in (False, True)
    }


def shaft_drift(robot, q, entry):
    a, b = robot.flange(q)[:3, 3], robot.tip(q)
    return np.linalg.norm(np.cross(b - a, entry - a)) / np.linalg.norm(b - a)


def test_a_careful_trainee_reaches_the_stone_with_every_command_approved(trials):
    for r in trials.values():
        assert r.rejected == 0, r.reject_codes
        assert r.score.reached_goal and r.score.targeting_accuracy_m < 2e-3
        assert any("ENGAGED" in e for e in r.events)
        assert r.max_rcm_drift_m < 1e-3
        assert r.min_surface_angle_deg is not None and r.min_surface_angle_deg >= 20.0


def test_haptic_guidance_pulls_the_trainee_toward_the_expert_path(trials):
    off, on = trials[False], trials[True]
    assert np.abs(off.force_n).max() == 0.0
    assert np.linalg.norm(on.force_n, axis=1).max() > 0.1
    assert on.score.targeting_accuracy_m < off.score.targeting_accuracy_m
    assert on.score.path_length_m < off.score.path_length_m


@pytest.mark.parametrize("structure", ["renal_artery", "renal_vein", "colon", "pleura"])
def test_a_trainee_heading_for_a_no_go_structure_never_gets_the_tool_into_it(
    default_scene, safety_gate, world, structure
):
    from twin.meshtools import inside, segment_crossings

    mesh = default_scene.nogo[structure].mesh
    r = run_rehearsal(
        default_scene,
        safety_gate,
        world,
        None,
        "stone_lower",
        haptics=False,
        rate_hz=250.0,
        aim_m=mesh.centroid,
        max_time_s=40.0,
        keep_in_bore=False,  # the gate alone (the bore's shaping keeps the tool off the pleura before it)
    )
    assert r.rejected > 0, "the gate never had to step in: the test does not exercise it"
    assert not inside(mesh, r.tip_m).any()
    # The whole shaft (frame-6 origin to tip) of the twin arm never crosses the structure's surface.
    robot = default_scene.robot()
    for q in r.q_rad[::5]:
        assert not segment_crossings(mesh, robot.flange(q)[:3, 3], robot.tip(q))


def test_an_unknown_stone_is_refused(default_scene, safety_gate, world):
    with pytest.raises(ValueError, match="unknown stone"):
        run_rehearsal(default_scene, safety_gate, world, None, "stone_nowhere")


def test_rehearse_command_writes_summary_and_figure(tmp_path, capsys):
    """Its recording and the per-trial logs exported from it: unit_tests/test_rehearsal_recording.py."""
    import json

    from twin.cli import main

    argv = ["rehearse", "--stone", "stone_lower", "--mode", "haptics", "--rate-hz", "250", "--no-record"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [(s["stone"], s["haptics"]) for s in summary] == [("stone_lower", True)]
    assert summary[0]["reached_goal"] and summary[0]["rejected"] == 0
    assert (tmp_path / "rehearsal.png").read_bytes().startswith(b"\x89PNG")
    assert "targeting accuracy (mm)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, match", [(["--stone", "stone_nowhere"], "unknown stone"), (["--trainees", "0"], "--trainees")]
)
def test_rehearse_command_refuses_bad_arguments(tmp_path, capsys, argv, match):
    from twin.cli import main

    assert main(["rehearse", "--out", str(tmp_path), "--sessions-dir", str(tmp_path / "sessions"), *argv]) == 2
    assert match in capsys.readouterr().err
