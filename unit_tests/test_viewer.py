"""The browser viewer (twin.viewer.TwinViewer) on a real viser server, without a browser.

What a browser would be sent is read back from the server's own handles (the panel's texts, the
robot's joints, the trail, the marks); the browser itself is tested in
``hil_tests/test_viewer_browser.py``.
"""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from twin.observe import GateReport, TickReport
from twin.rig import wait_until
from twin.viewer import TwinViewer, ViewerError
from twin.viewer.panel import approval_text, criteria_text, md_escape, stage_text, verdict_text
from twin.viewer.scene_view import CAMERA_PRESETS, LAYERS, camera_pose, demonstration_paths, drawing_order


def report(
    t_s: float = 1.0,
    *,
    q=None,
    tip=(0.19, -0.03, 0.15),
    rcm=None,
    gate=None,
    blocked=None,
    blocked_text=None,
    mode: str = "rehearsal",
    stage: str = "VERTICAL",
    force=(0.0, 0.0, 0.0),
    target=None,
) -> TickReport:
    return TickReport(
        t_s=t_s,
        now_ns=int(t_s * 1e9),
        mode=mode,
        stage=stage,
        q_rad=q,
        tip_m=tip,
        tip_target_m=target,
        rcm_m=rcm,
        force_n=force,
        blocked_code=blocked,
        blocked_text=blocked_text,
        approved=blocked is None,
        gate=gate,
    )


REJECTED = GateReport(
    False,
    ("COLLISION_NOGO:renal_artery", "SURFACE_ANGLE"),
    "the shaft enters renal_artery; the shaft meets the kidney at 12.0 deg (< 20)",
    0.0,
    12.0,
)
ACCEPTED = GateReport(True, (), "", 0.0042, 35.5)


@pytest.fixture(scope="module")
def viewer(default_scene):
    with TwinViewer(default_scene, port=0, title="unit test", stone="stone_lower") as v:
        yield v


def shown(viewer: TwinViewer, r: TickReport) -> None:
    viewer.observe(r)
    assert viewer.wait_rendered(r, timeout_s=10.0), "the render thread did not send the report"


def test_the_viewer_serves_on_loopback_and_gives_its_url(viewer):
    assert viewer.url == f"http://127.0.0.1:{viewer.port}" and viewer.port > 0
    with socket.create_connection(("127.0.0.1", viewer.port), timeout=5.0):
        pass


def test_a_port_in_use_is_an_error_not_another_port(default_scene):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        taken = s.getsockname()[1]
        with pytest.raises(ViewerError, match=f"port {taken} .* is in use"):
            TwinViewer(default_scene, port=taken)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"port": -1}, "port"),
        ({"port": 70000}, "port"),
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"stone": "no_such_stone"}, "no_such_stone"),
    ],
)
def test_bad_settings_are_refused_with_a_sentence(default_scene, kwargs, match):
    with pytest.raises(ViewerError, match=match):
        TwinViewer(default_scene, **kwargs)


def test_the_public_share_tunnel_is_refused(viewer, monkeypatch):
    """A browser's "share" request would open a tunnel to viser's public server: never."""
    import viser._viser

    opened = []
    monkeypatch.setattr(viser._viser, "ViserTunnel", lambda *a, **k: opened.append(a) or pytest.fail("tunnel opened"))
    assert viewer._server.request_share_url() is None
    assert opened == []


def test_observe_keeps_only_the_newest_report_and_the_newest_rejection(viewer):
    rejected = report(2.0, gate=REJECTED)
    later = report(2.1, gate=ACCEPTED)
    viewer.observe(rejected)
    viewer.observe(later)
    assert viewer._latest is later and viewer._latest_rejection is rejected
    assert viewer.wait_rendered(later, 10.0)
    assert "`SURFACE_ANGLE`" in viewer.panel.text("rejection") and "2.00 s" in viewer.panel.text("rejection")
    assert viewer.panel.text("verdict").startswith("**Gate verdict** accepted")


def test_observe_never_waits_for_the_render_thread(viewer):
    """A frame being sent (the viewer's lock held) must not hold up the loop's thread."""
    done = threading.Event()
    with viewer._lock:
        t = threading.Thread(target=lambda: (viewer.observe(report(3.0)), done.set()))
        t.start()
        assert done.wait(5.0), "observe() blocked while a frame was being sent"
    t.join(5.0)


def test_no_frame_is_sent_when_nothing_new_arrived(viewer):
    r = report(4.0)
    shown(viewer, r)
    frames, wakeups = viewer.stats().frames_sent, viewer.wakeups
    wait_until(lambda: viewer.wakeups >= wakeups + 10, 10.0, "ten render periods")
    assert viewer.stats().frames_sent == frames


def test_the_robot_is_posed_at_the_reported_joints(viewer, default_scene):
    q = tuple(float(v) for v in np.asarray(default_scene.home_q) + 0.05)
    shown(viewer, report(5.0, q=q))
    assert viewer.view._q == pytest.approx(q)


def test_the_panel_shows_a_rejection_with_its_codes_and_sentence_and_a_block(viewer):
    shown(viewer, report(6.0, gate=REJECTED, blocked="FALCON_STALE", blocked_text="Falcon state older than 30 ms"))
    verdict = viewer.panel.text("verdict")
    assert "REJECTED `COLLISION_NOGO:renal_artery`, `SURFACE_ANGLE`" in verdict
    assert "the shaft enters renal\\_artery" in verdict and "0.0 mm" in verdict and "12.0 deg" in verdict
    assert viewer.panel.text("approvals") == "**Approvals blocked** `FALCON_STALE`: Falcon state older than 30 ms"
    assert viewer.panel.text("stage").startswith("**Stage** vertical")


def test_the_marks_follow_the_report(viewer):
    shown(viewer, report(7.0, rcm=(0.19, -0.03, 0.14), target=(0.19, -0.03, 0.12), force=(0.0, 0.0, 2.0)))
    assert viewer.view.rcm.visible and np.allclose(viewer.view.rcm.position, (0.19, -0.03, 0.14))
    assert viewer.view.tip_target.visible
    arrow = np.asarray(viewer.view.force.points)[0]
    assert viewer.view.force.visible and np.allclose(arrow[1] - arrow[0], (0.0, 0.0, 0.010), atol=1e-6)
    assert "2.00 N" in viewer.panel.text("force")
    shown(viewer, report(7.1))
    assert not viewer.view.rcm.visible and not viewer.view.force.visible and not viewer.view.tip_target.visible


def test_the_trail_grows_with_the_tip_and_restarts_when_time_goes_back(viewer):
    viewer.clear_trail()
    for i in range(5):
        shown(viewer, report(10.0 + i * 0.1, tip=(0.19, -0.03, 0.15 - 0.002 * i)))
    assert viewer.view.trail.points == 5
    shown(viewer, report(10.45, tip=(0.19, -0.03, 0.15 - 0.008 - 1e-5)))  # closer than the trail's step
    assert viewer.view.trail.points == 5
    shown(viewer, report(9.0, tip=(0.19, -0.03, 0.15)))  # a seek back in a replay
    assert viewer.view.trail.points == 1


def test_a_long_trail_is_sent_in_chunks_and_the_oldest_are_dropped(default_scene):
    with TwinViewer(default_scene) as v:
        trail = v.view.trail
        trail.chunk_points, trail.max_chunks = 10, 3
        for i in range(100):
            trail.add((0.001 * i, 0.0, 0.1))
        assert len(trail._chunks) == 3 and len(trail._current) < 10


def test_a_trial_shows_its_stones_demonstrations_and_then_its_criteria(viewer):
    from twin.assessment import TrialScore

    viewer.start_trial("stone_upper-haptics", "stone_upper")
    assert viewer.view.demo_names and all(n.startswith("stone_upper") for n in viewer.view.demo_names)
    assert not viewer.panel.criteria.visible
    score = TrialScore(10.0, 0.1125, 0.009, 0.066, 2.9e-5, 0.00083, True)
    viewer.end_trial("stone_upper-haptics", score)
    assert viewer.panel.criteria.visible
    text = viewer.panel.text("criteria")
    assert (
        "reached the stone" in text
        and "| path length | 112.50 mm |" in text
        and "| targeting accuracy | 0.83 mm |" in text
    )
    viewer.start_trial("stone_lower-haptics", "stone_lower")
    assert not viewer.panel.criteria.visible


def test_a_shadow_mode_trial_is_scored_when_the_rcm_is_released(default_scene):
    stone = np.asarray(default_scene.stone_centers["stone_lower"])
    port = np.asarray(default_scene.port.center_m)
    with TwinViewer(default_scene, stone="stone_lower") as v:
        n = 400
        for i in range(n):  # the tip goes from the port to the stone in 4 s, engaged
            tip = port + (stone - port) * min(1.0, i / (n - 50))
            v.observe(report(i * 0.01, tip=tuple(tip), rcm=tuple(port), mode="shadow", stage="ENGAGED"))
        last = report(n * 0.01, tip=tuple(stone), mode="shadow")
        v.observe(last)  # released
        wait_until(lambda: v.panel.criteria.visible, 10.0, "the live trial's criteria")
        assert "stone\\_lower-live-1" in v.panel.text("criteria") and "reached the stone" in v.panel.text("criteria")


def test_layers_can_be_hidden_and_shown(viewer):
    for layer in LAYERS:
        viewer.set_visible(layer, False)
        assert not viewer.view.visible(layer) and viewer.panel.layers[layer].value is False
        viewer.set_visible(layer, True)
        assert viewer.view.visible(layer)
    with pytest.raises(ValueError, match="unknown layer"):
        viewer.set_visible("spleen", False)


def test_camera_presets_look_at_the_scene_from_where_they_say(default_scene):
    port = np.asarray(default_scene.port.center_m)
    robot = default_scene.robot()
    q = np.asarray(default_scene.home_q)
    tool = camera_pose("along the tool", default_scene, q)
    flange, tip = robot.flange(q)[:3, 3], robot.tip(q)
    axis = (tip - flange) / np.linalg.norm(tip - flange)
    eye, look = np.asarray(tool.position_m), np.asarray(tool.look_at_m)
    assert (
        np.linalg.norm(np.cross(eye - flange, axis)) < 1e-9 and np.dot(look - eye, axis) > 0
    )  # on the axis, looking down it
    above = camera_pose("above the port", default_scene)
    assert above.position_m[2] > port[2] + 0.1 and above.look_at_m[2] < port[2]
    overview = camera_pose("overview", default_scene)
    assert np.linalg.norm(np.subtract(overview.position_m, overview.look_at_m)) > 0.3
    assert set(CAMERA_PRESETS) == {"overview", "along the tool", "above the port"}
    with pytest.raises(ValueError, match="unknown camera preset"):
        camera_pose("from the moon", default_scene)


def test_set_camera_points_browsers_that_connect_later_at_the_preset(viewer):
    pose = viewer.set_camera("above the port")
    assert np.allclose(viewer._server.initial_camera.position, pose.position_m)
    viewer.set_camera("overview")


def test_translucent_meshes_are_sent_after_the_opaque_ones_inner_before_outer(default_scene):
    order = [sm.role for _, sm in drawing_order(default_scene)]
    assert order[-3:] == ["collecting_system", "kidney", "tissue"]
    assert all(default_scene.meshes[n].color[3] == 1.0 for n, _ in drawing_order(default_scene)[:-3])


def test_the_demonstrations_of_a_stone_are_its_expert_tip_paths(default_scene):
    paths = demonstration_paths("stone_middle")
    assert paths and all(name.startswith("stone_middle") for name in paths)
    for path in paths.values():
        end = path[-1]
        assert np.linalg.norm(end - default_scene.stone_centers["stone_middle"]) < 0.005
        assert np.all(np.linalg.norm(np.diff(path, axis=0), axis=1) < 0.0015)  # resampled to about 1 mm
    assert len(demonstration_paths(None)) >= 3


def test_panel_texts_escape_the_loops_sentences():
    assert md_escape("a_b *c* [d]") == "a\\_b \\*c\\* \\[d\\]"
    assert stage_text(None).startswith("**Stage** waiting")
    assert approval_text(report(blocked="ROBOT_STALE", blocked_text="robot state 41 ms old")) == (
        "**Approvals blocked** `ROBOT_STALE`: robot state 41 ms old"
    )
    assert "n/a" in verdict_text(GateReport(True, (), "", float("inf"), None))
    assert (
        "accepted" in verdict_text(ACCEPTED)
        and "4.2 mm" in verdict_text(ACCEPTED)
        and "35.5 deg" in verdict_text(ACCEPTED)
    )


def test_criteria_text_names_a_trial_that_missed_the_stone():
    from twin.assessment import TrialScore

    text = criteria_text("t1", TrialScore(5.0, 0.05, 0.01, 0.1, 0.001, 0.004, False))
    assert "stone NOT reached" in text and "| total time | 5.00 s |" in text


def test_close_is_idempotent_and_stops_the_render_thread(default_scene):
    v = TwinViewer(default_scene)
    v.close()
    v.close()
    assert v.closed and not v._thread.is_alive()
    r = report()
    v.observe(r)  # a loop that still calls it is not harmed
    assert not v.wait_rendered(r, 0.1)


def test_the_arm_is_drawn_where_the_urdf_and_the_twins_kinematics_put_it(default_scene):
    """The fast joint poser sets every joint frame as yourdfpy's forward kinematics does, and the
    drawn tool tip is ik's tip: the browser shows the arm at the reported joints."""
    from viser import transforms as vtf

    rng = np.random.default_rng(3)
    lo, hi = default_scene.limits.lower_array, default_scene.limits.upper_array
    robot = default_scene.robot()
    with TwinViewer(default_scene) as v:
        v._stop.set()  # no render thread: this test poses the arm itself
        v._thread.join(5.0)
        vu = v.view.urdf
        urdf = vu._urdf
        for _ in range(5):
            q = rng.uniform(lo, hi)
            v.view.show_joints(q)
            urdf.update_cfg(q)
            child_pose = {}
            for joint, frame in zip(vu._joint_map_values, vu._joint_frames, strict=True):
                expected = urdf.get_transform(joint.child, joint.parent)
                drawn = np.eye(4)
                drawn[:3, :3] = vtf.SO3(np.asarray(frame.wxyz)).as_matrix()
                drawn[:3, 3] = frame.position
                assert np.allclose(drawn, expected, atol=1e-9), joint.name
                child_pose[joint.child] = (joint.parent, drawn)
            tip, link = np.eye(4), "tool_tip"
            while link in child_pose:
                parent, t = child_pose[link]
                tip, link = t @ tip, parent
            assert np.allclose(tip[:3, 3], robot.tip(q), atol=1e-9)


def test_the_view_command_closes_its_parts_within_a_bound_and_names_the_one_that_hangs(capsys):
    import threading

    from twin.cli.view import _close_within

    closed: list[str] = []
    release = threading.Event()

    def boom() -> None:
        raise RuntimeError("already gone")

    assert (
        _close_within(5.0, [("a", lambda: closed.append("a")), ("b", boom), ("c", lambda: closed.append("c"))]) is None
    )
    assert closed == ["a", "c"]  # a closer that raises does not keep the others open
    assert "closing b failed: RuntimeError: already gone" in capsys.readouterr().err
    assert _close_within(0.2, [("stuck", lambda: release.wait(5.0)), ("after", lambda: None)]) == "stuck"
    release.set()
