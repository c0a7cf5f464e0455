"""Expert demonstrations from the rig: a recorded mock session becomes a demonstration CSV that the
field builder accepts; ``demos check`` rejects a demonstration into a no-go structure or one that
misses its stone."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from haptics.demos import Demonstration, load_demonstration, save_demonstration, tip_path
from twin.cli import main
from twin.recording.writer import SessionRecorder
from twin.rehearsal import run_rehearsal
from twin.training.demos import (
    DemoRecordError,
    check_demonstration,
    demo_name,
    demonstration_from_recording,
    resample_joints,
    trim_access,
)

RATE_HZ = 250.0


@pytest.fixture(scope="module")
def session(default_scene, safety_gate, world, tmp_path_factory):
    """An "expert" performing the access toward stone_lower in the sim, haptics off, recorded."""
    sessions = tmp_path_factory.mktemp("sessions")
    with SessionRecorder.open_session(
        sessions, "rehearsal", scene_path=default_scene.path, urdf_path=world.urdf_path, field_id=None
    ) as recorder:
        result = run_rehearsal(
            default_scene, safety_gate, world, None, "stone_lower", haptics=False, rate_hz=RATE_HZ, recorder=recorder
        )
    stats = recorder.close()
    assert stats.lost == 0 and stats.error is None, stats
    (path,) = sessions.glob("*-rehearsal/session.mcap")
    return path, result


def into_the_vein(scene) -> Demonstration:
    """A demonstration named for stone_lower whose path leaves the port for the renal vein."""
    from ik import RcmSolver

    solver = RcmSolver(scene.robot(), scene.limits)
    port = np.asarray(scene.port.center_m, float)
    axis = np.asarray(scene.port.axis, float)
    v = np.asarray(scene.nogo["renal_vein"].mesh.vertices)
    target = v[np.argmin(np.linalg.norm(v - port, axis=1))]
    target = target + 0.003 * (target - port) / np.linalg.norm(target - port)  # 3 mm into the vein
    chord = float(np.linalg.norm(target - port))
    ctrl = port + 0.4 * chord * axis
    q = np.asarray(solver.solve_free(port, scene.home_q).q)
    qs = [q]
    for b in np.linspace(0.0, 1.0, int(1.2 * chord / 0.010 * 50))[1:]:
        r = solver.solve((1 - b) ** 2 * port + 2 * (1 - b) * b * ctrl + b**2 * target, port, q)
        assert r.converged
        q = np.asarray(r.q)
        qs.append(q)
    return Demonstration("stone_lower-into-vein", np.arange(len(qs)) / 50.0, np.array(qs), scene.tool_length_m)


def test_the_recorder_turns_a_recorded_mock_session_into_a_csv_the_field_builder_accepts(
    session, default_scene, tmp_path, capsys
):
    path, result = session
    demos = tmp_path / "demos"
    demos.mkdir()
    out = demos / "stone_lower-expert1.csv"
    assert main(["demos", "record", "--stone", "stone_lower", "--out", str(out), "--from-recording", str(path)]) == 0
    assert "wrote" in capsys.readouterr().out
    demo = load_demonstration(out)
    assert demo.name == "stone_lower-expert1" and demo.tool_length_m == default_scene.tool_length_m
    # resampled at 50 Hz from 0, trimmed to the access: the descent from 60 mm above the port, the
    # engagement (the tip in the sheath, where the rehearsal's RCM was fixed), to the first sample
    # within 2 mm of the stone
    dt = np.diff(demo.t_s)
    assert demo.t_s[0] == 0.0 and np.allclose(dt, 0.02, rtol=0.05)
    tips = tip_path(demo)
    port, axis = default_scene.port.center_m, default_scene.port.axis
    height = -(result.tip_m - port) @ axis
    engaged_at = int(np.argmax(result.phase_rcm))
    high = np.nonzero(height[:engaged_at] >= 0.060)[0]
    first = int(high[-1]) if high.size else int(np.argmax(height > 0))  # the rehearsal starts lower: all of it
    np.testing.assert_allclose(tips[0], result.tip_m[first], atol=1e-9)
    assert -(tips[0] - port) @ axis > 0.0
    stone = default_scene.stone_centers["stone_lower"]
    assert np.linalg.norm(tips[-1] - stone) <= 0.002 < np.linalg.norm(tips[-2] - stone)
    reached = int(np.argmax(result.phase_rcm & (np.linalg.norm(result.tip_m - stone, axis=1) <= 0.002)))
    assert demo.t_s[-1] == pytest.approx(result.t_s[reached] - result.t_s[first], abs=1e-9)
    # the field builder takes it like a generated demonstration
    field = tmp_path / "field.npz"
    argv = ["field", "build", "--demos", str(demos), "--out", str(field), "--grid-m", "0.004", "--quiet"]
    assert main(argv) == 0
    from haptics import load_field

    baked = load_field(field)
    assert list(baked.demo_names) == ["stone_lower-expert1"]
    assert np.isfinite(baked.force(tips[len(tips) // 2][None, :])).all()
    # and demos check accepts it (the gate replays every step, it reaches its stone)
    capsys.readouterr()
    assert main(["demos", "check", str(demos)]) == 0
    text = capsys.readouterr().out
    assert "accepted: stone_lower-expert1" in text and "deviation" in text and "1 of 1 demonstrations accepted" in text


def test_a_demonstration_into_a_no_go_structure_is_rejected_by_demos_check(default_scene, tmp_path, capsys):
    save_demonstration(tmp_path / "stone_lower-into-vein.csv", into_the_vein(default_scene))
    from haptics.defaults import DEFAULT_DEMOS_DIR

    (tmp_path / "stone_lower.csv").write_bytes((DEFAULT_DEMOS_DIR / "stone_lower.csv").read_bytes())
    assert main(["demos", "check", str(tmp_path)]) == 1
    text = capsys.readouterr().out
    assert "accepted: stone_lower (" in text
    assert "REJECTED: stone_lower-into-vein" in text and "COLLISION_NOGO:renal_vein" in text
    assert "1 of 2 demonstrations accepted, 1 rejected" in text


def test_a_demonstration_that_misses_its_stone_is_rejected(default_scene, safety_gate):
    from haptics.defaults import DEFAULT_DEMOS_DIR

    full = load_demonstration(DEFAULT_DEMOS_DIR / "stone_middle.csv")
    half = Demonstration("stone_middle-short", full.t_s[:-80], full.q_rad[:-80], full.tool_length_m)
    check = check_demonstration(half, default_scene, safety_gate)
    assert not check.accepted and check.gate_rejected == 0 and check.stone == "stone_middle"
    assert check.closest_m > 0.002 and "misses stone_middle" in check.problems[0]
    assert check_demonstration(full, default_scene, safety_gate).accepted


def test_a_demonstration_that_starts_inside_the_body_is_rejected_as_the_field_cannot_use_it(default_scene, safety_gate):
    from haptics.defaults import DEFAULT_DEMOS_DIR

    full = load_demonstration(DEFAULT_DEMOS_DIR / "stone_lower.csv")
    tips = tip_path(full)
    deep = int(np.argmax((tips - default_scene.port.center_m) @ default_scene.port.axis > 0.01))
    inside = Demonstration("stone_lower-inside", full.t_s[deep:] - full.t_s[deep], full.q_rad[deep:], 0.15)
    check = check_demonstration(inside, default_scene, safety_gate)
    assert not check.accepted and check.reached
    assert any("the field cannot use it" in p and "starts at or inside the port plane" in p for p in check.problems)


def test_a_session_that_never_reaches_the_stone_writes_no_demonstration(session, tmp_path, capsys):
    path, _ = session
    out = tmp_path / "upper.csv"
    argv = ["demos", "record", "--stone", "stone_upper", "--out", str(out), "--from-recording", str(path)]
    assert main(argv) == 2
    assert "no trial toward 'stone_upper'; the trials are stone_lower-nohaptics" in capsys.readouterr().err
    assert main([*argv, "--trial", "stone_lower-nohaptics"]) == 2  # that trial, judged against stone_upper
    err = capsys.readouterr().err
    assert "no access to 'stone_upper'" in err and "never came within 2 mm" in err
    assert not out.exists()


def test_bad_record_arguments_are_named_and_nothing_is_written(session, tmp_path, capsys):
    path, _ = session
    out = tmp_path / "d.csv"
    assert main(["demos", "record", "--stone", "stone_lower", "--out", str(out)]) == 2
    assert "either --from-recording" in capsys.readouterr().err
    argv = ["demos", "record", "--stone", "kidney_bean", "--out", str(out), "--from-recording", str(path)]
    assert main(argv) == 2
    assert "unknown stone 'kidney_bean'" in capsys.readouterr().err
    out.write_text("an expert's file\n")
    argv = ["demos", "record", "--stone", "stone_lower", "--out", str(out), "--from-recording", str(path)]
    assert main(argv) == 2
    assert "exists" in capsys.readouterr().err and out.read_text() == "an expert's file\n"
    bad = tmp_path / "x.mcap"
    bad.write_text("not mcap")
    argv = ["demos", "record", "--stone", "stone_lower", "--out", str(tmp_path / "e.csv"), "--from-recording", str(bad)]
    assert main(argv) == 2
    assert "not an MCAP file" in capsys.readouterr().err and not (tmp_path / "e.csv").exists()


def test_a_bus_only_recording_gives_the_same_access_from_the_robot_state_and_the_twin_status(
    session, default_scene, tmp_path
):
    """What ``demos record --connect`` records: the driver's RobotState and the twin's TwinStatus."""
    from drivers.auth import AuthKey
    from drivers.wire import Encoder, Keys, RobotState, TwinStatus

    _, r = session
    key = AuthKey.generate()
    robot, twin = Encoder("meca500-driver", key), Encoder("twin", key)
    keys = Keys("pcnl")
    path = tmp_path / "bus.mcap"
    rec = SessionRecorder(path, "record", scene_path=default_scene.path)
    for k in range(len(r.t_s)):
        t_ns = int(round(r.t_s[k] * 1e9))
        rec.record_bus(keys.robot_state, robot.encode(RobotState(r.t_s[k], tuple(r.q_rad[k]), (0.0,) * 6, 0), t_ns),
                       t_ns, None, "received")  # fmt: skip
        if k % 50 == 0 or r.phase_rcm[k] != r.phase_rcm[k - 1]:  # 5 Hz status, and at each change
            phase = "rcm" if r.phase_rcm[k] else "free"
            rec.record_bus(keys.twin_status, twin.encode(TwinStatus("teleop", "", "", phase), t_ns), t_ns, None,
                           "received")  # fmt: skip
    assert rec.close().error is None
    got = demonstration_from_recording(path, default_scene, "stone_lower", name="stone_lower-bus")
    assert got.source == "bus" and got.demo.name == "stone_lower-bus"
    tips = tip_path(got.demo)
    np.testing.assert_allclose(tips[0], r.tip_m[0], atol=1e-9)
    assert np.linalg.norm(tips[-1] - default_scene.stone_centers["stone_lower"]) <= 0.002
    # the engagement is known to a status period (0.2 s at 5 Hz)
    true_engaged = r.t_s[np.argmax(r.phase_rcm)] - r.t_s[0]
    assert true_engaged <= got.engaged_at_s <= true_engaged + 0.2 + 1e-9


def test_a_demonstration_is_named_after_its_stone():
    assert demo_name("stone_lower", "demos/stone_lower-expert1.csv") == "stone_lower-expert1"
    assert demo_name("stone_lower", "demos/expert1.csv") == "stone_lower-expert1"
    assert demo_name("stone_lower", "stone_lower.csv") == "stone_lower"


def test_trimming_keeps_the_descent_and_the_engagement_that_reaches_the_stone():
    port, axis = np.zeros(3), np.array([0.0, 0.0, 1.0])  # into the body along +z
    tips = np.zeros((12, 3))
    tips[:, 2] = np.linspace(-0.1, 0.01, 12)  # 10 mm steps: -100 mm .. +10 mm
    stone = np.array([0.0, 0.0, 0.01])
    engaged = tips[:, 2] >= -0.001
    # from the last sample >= 60 mm above the port (-60 mm: sample 4), engaged at sample 10, stone at 11
    assert trim_access(engaged, tips, stone, port, axis, 0.0015, 0.060) == (4, 10, 11, 0.0)
    assert trim_access(engaged, tips, stone, port, axis, 0.0015, 0.5)[0] == 0  # not that high: all the descent
    with pytest.raises(DemoRecordError, match="never engaged"):
        trim_access(np.zeros(12, bool), tips, stone, port, axis)
    with pytest.raises(DemoRecordError, match="closest 10.00 mm"):
        trim_access(engaged[:11], tips[:11], stone, port, axis, 0.001)
    with pytest.raises(DemoRecordError, match="no approach from outside"):
        trim_access(np.ones(2, bool), tips[10:], stone, port, axis)


@settings(max_examples=50, deadline=None)
@given(
    steps=st.lists(st.floats(min_value=1e-3, max_value=0.05), min_size=1, max_size=200),
    rate=st.floats(min_value=10.0, max_value=500.0),
)
def test_resampling_keeps_both_ends_and_a_constant_step_near_the_rate(steps, rate):
    t = np.concatenate([[3.0], 3.0 + np.cumsum(steps)])
    q = np.stack([np.sin(t * (j + 1)) for j in range(6)], axis=1)
    grid, qr = resample_joints(t, q, rate)
    assert grid[0] == 0.0 and grid[-1] == pytest.approx(t[-1] - t[0])
    np.testing.assert_allclose(qr[[0, -1]], q[[0, -1]], atol=1e-12)
    if len(grid) > 2:
        step = np.diff(grid)
        assert np.ptp(step) < 1e-9 and abs(step[0] - 1 / rate) <= 0.5 / rate / max(1, len(grid) - 2) + 1 / rate / 2


def test_demos_record_connect_records_the_live_bus_until_interrupted_and_cuts_the_access(
    session, default_scene, tmp_path
):
    """``demos record --connect``: the live bus (the driver's RobotState, the twin's TwinStatus) on
    loopback Zenoh, recorded until SIGINT, becomes the demonstration; the raw recording is kept."""
    import signal
    import subprocess
    import sys

    from drivers.auth import TAG_BYTES, AuthKey
    from drivers.bus import ZenohBus
    from drivers.wire import HEADER, Encoder, Keys, RobotState, TwinStatus
    from twin.recording.reader import RecordingFileError, open_recording
    from twin.rig import free_tcp_port, wait_until

    _, r = session
    key = AuthKey.generate()
    robot, twin = Encoder("meca500-driver", key), Encoder("twin", key)
    keys = Keys("pcnl")
    port = free_tcp_port()
    out = tmp_path / "stone_lower-live.csv"
    mcap = out.with_suffix(".mcap")

    def stages_in_file() -> set[str]:
        try:
            rec = open_recording(mcap)
            found = set()
            for m in rec.records((keys.twin_status,)):
                found.add(TwinStatus.unpack_payload(m.data[HEADER.size : -TAG_BYTES]).stage)
            return found
        except (RecordingFileError, OSError, ValueError):
            return set()

    with ZenohBus(listen=[f"tcp/127.0.0.1:{port}"]) as bus:
        argv = ["demos", "record", "--stone", "stone_lower", "--out", str(out), "--rate-hz", "1000"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "twin.cli", *argv, "--connect", f"tcp/127.0.0.1:{port}"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:

            def probe() -> bool:
                bus.publish(keys.twin_status, twin.encode(TwinStatus("waiting", "", "", "free")))
                return "waiting" in stages_in_file()

            wait_until(probe, 60.0, "the recorder receiving the bus", poll_s=0.1)
            for k in range(len(r.t_s)):
                bus.publish(keys.robot_state, robot.encode(RobotState(r.t_s[k], tuple(r.q_rad[k]), (0.0,) * 6, 0)))
                phase = "rcm" if r.phase_rcm[k] else "free"
                bus.publish(keys.twin_status, twin.encode(TwinStatus("teleop", "", "", phase)))

            def done() -> bool:
                bus.publish(keys.twin_status, twin.encode(TwinStatus("done", "", "", "free")))
                return "done" in stages_in_file()

            wait_until(done, 60.0, "the recorder receiving the whole access", poll_s=0.1)
            proc.send_signal(signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    assert "wrote" in stdout and mcap.is_file()
    demo = load_demonstration(out)
    assert demo.name == "stone_lower-live"
    tips = tip_path(demo)
    assert -(tips[0] - default_scene.port.center_m) @ default_scene.port.axis > 0.0
    assert np.linalg.norm(tips[-1] - default_scene.stone_centers["stone_lower"]) <= 0.002
