"""Session recordings on the four-process shadow rig: record, replay through the gate, SIGKILL, record from outside.

The rig (:class:`twin.rig.ShadowRig` with ``record=True``: the twin node records into the rig's
temporary folder) runs one trial: the scripted grip goes to the port, the CENTER press engages
the entry point there, and the grip pushes the tip 60 mm in along a direction in which the shaft
meets the kidney surface at about 20.3 degrees (found with the gate on the default scene): the
gate approves it at its 20 degree limit, and a gate one degree stricter would not. The phases are
separate tests on one module-scoped rig, in order, so a failure names its phase.

1. the session is recorded, and the node closes the file at SIGTERM;
2. its replay through a fresh twin loop approves exactly what the node approved;
3. the replay with the angle limit one degree higher reports the first differing tick;
4. ``pcnl-twin replay`` prints the criteria, writes a PNG per trial, and exits 1 on the mismatch;
5. a second twin session killed with SIGKILL mid-session is readable up to its last full chunk
   (and replays), while ``pcnl-twin record`` records the running system from outside.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.wire import RobotFlags
from twin.recording.reader import open_recording
from twin.recording.replay import replay_recording
from twin.recording.writer import TOPIC_TICK, TOPIC_TRIAL_BEGIN
from twin.rig import CLI, FalconScript, ShadowRig
from twin.scene import load_scene

pytestmark = pytest.mark.hil

T = 30.0  # seconds: the timeout of every wait in this module
SCENE = load_scene()
PORT = np.asarray(SCENE.port.center_m, float)
TILT_DEG, AZIMUTH_DEG = 16.0, 285.0  # the insertion direction about the port axis (module docstring)


def _direction() -> np.ndarray:
    a = np.asarray(SCENE.port.axis, float)
    u = np.cross(a, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    t, z = np.radians(TILT_DEG), np.radians(AZIMUTH_DEG)
    return np.cos(t) * a + np.sin(t) * (np.cos(z) * u + np.sin(z) * v)


def _p(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in v)


D = _direction()
P_FOLLOW = (0.17, 0.0, 0.18)
P_ABOVE_PORT = _p(PORT - 0.025 * np.asarray(SCENE.port.axis))
P_MID = _p(PORT + 0.035 * D)
P_DEEP = _p(PORT + 0.060 * D)
P_OUT = _p(PORT - 0.040 * np.asarray(SCENE.port.axis))
HOMING_END_S = 1.5 + 0.6  # --homing-start-s + the gesture: waypoint times count from here
PRESS_S = 12.5
WAYPOINTS = [
    (0.0, P_FOLLOW),
    (8.0, P_FOLLOW),
    (9.5, P_ABOVE_PORT),
    (10.5, _p(PORT)),
    (13.5, _p(PORT)),
    (15.5, P_MID),
    (17.5, P_DEEP),
    (21.0, P_DEEP),
    (23.0, P_OUT),
]


class Phases:
    def __init__(self, rig: ShadowRig):
        self.rig = rig
        self.first: Path | None = None
        self.recoveries = 0
        self._last_recovery = -1e9

    def wait(self, predicate, what: str, timeout_s: float = T):
        """Wait for predicate(); re-arm as the operator if a loaded machine made the driver stop."""

        def check():
            v = predicate()
            st = self.rig.last("state")
            if (
                not v
                and st is not None
                and not st.flags & RobotFlags.ARMED
                and time.monotonic() - self._last_recovery > 1.0
            ):
                self._last_recovery = time.monotonic()
                self.recoveries += 1
                self.rig.arm()
            return v

        return self.rig.wait(check, what, timeout_s)

    def falcon_at(self, p, tol_m: float = 1e-3) -> bool:
        f = self.rig.last("falcon")
        return f is not None and np.linalg.norm(np.array(f.position_workspace_m) - np.asarray(p)) < tol_m

    def sessions(self) -> list[Path]:
        return sorted(self.rig.sessions_dir.glob("*/session.mcap"))


@pytest.fixture(scope="module")
def phases(tmp_path_factory):
    script = FalconScript(
        hand_path="waypoints",
        waypoints=tuple(WAYPOINTS),
        presses=(f"CENTER@{HOMING_END_S + PRESS_S}:0.3",),
        homing_start_s=1.5,
        extra=("--duration-s", "120"),
    )
    rig = ShadowRig(
        tmp_path_factory.mktemp("recording"),
        falcon=script,
        record=True,
        twin_args=("--rate-hz", "500", "--falcon-stale-ms", "300", "--robot-stale-ms", "300", "--valid-for-ms", "300"),
        driver_args=("--staleness-s", "0.3", "--monitor-stale-s", "0.3"),
    )
    try:
        rig.start()
        yield Phases(rig)
    finally:
        rig.close()


def test_1_a_shadow_session_is_recorded_and_closed_at_sigterm(phases):
    rig = phases.rig
    twin = rig.nodes["twin-node"]
    assert "twin-node: recording the session to" in twin.log()
    rig.wait(lambda: "BLOCKED:ROBOT_DISARMED" in rig.events("twin_event"), "the twin waiting for the operator", T)
    rig.arm()
    phases.wait(lambda: "ENGAGED" in rig.events("twin_event"), "the RCM engaged at the port")
    phases.wait(lambda: phases.falcon_at(P_DEEP), "the grip deep in the kidney")
    phases.wait(lambda: phases.falcon_at(P_OUT), "the grip back out")
    t_out = time.monotonic()
    phases.wait(lambda: time.monotonic() - t_out > 1.0, "a second outside")
    assert twin.stop() == 0, twin.log()[-3000:]
    assert "twin-node: recording closed" in twin.log() and "LOST" not in twin.log(), twin.log()[-2000:]
    (phases.first,) = phases.sessions()
    rec = open_recording(phases.first)
    assert not rec.truncated and rec.info["mode"] == "shadow" and rec.session["prefix"] == rig.keys.prefix
    assert "scene/scene.toml" in rec.attachments and rec.info["urdf_file"] in rec.attachments
    print(f"operator recoveries during the run: {phases.recoveries}")


def test_2_the_replay_approves_exactly_what_the_node_approved(phases):
    rec = open_recording(phases.first)
    ticks = [obj for _, obj in rec.json(TOPIC_TICK)]
    approved = [t["gate"]["surface_angle_deg"] for t in ticks if t["gate"] and t["gate"]["ok"]]
    angles = [a for a in approved if a is not None]
    assert angles and 20.0 <= min(angles) < 21.0, (
        f"the shaft must go into the kidney within a degree of 20 ({angles[:5]})"
    )
    assert [obj for _, obj in rec.json(TOPIC_TRIAL_BEGIN)], "no trial recorded"
    result = replay_recording(rec)
    assert result.mismatch is None, result.mismatch.sentence()
    assert result.ok and result.ticks == len(ticks) > 5000
    assert result.approvals > 5000 and result.verdicts > 100
    print(f"replayed {result.ticks} ticks, {result.approvals} approvals, {result.verdicts} verdicts")


def test_3_a_gate_one_degree_stricter_is_reported_at_the_first_differing_tick(phases):
    rec = open_recording(phases.first)
    ticks = [obj for _, obj in rec.json(TOPIC_TICK)]
    first = next(i for i, t in enumerate(ticks, 1) if t["gate"] and (t["gate"]["surface_angle_deg"] or 90.0) < 21.0)
    result = replay_recording(rec, gate_overrides={"surface_angle_min_deg": 21.0})
    assert result.mismatch is not None and result.mismatch.tick == first, result.mismatch
    assert "SURFACE_ANGLE" in result.mismatch.replayed or result.mismatch.what == "approval", result.mismatch.sentence()


def test_4_the_replay_command_scores_plots_and_fails_on_the_mismatch(phases, tmp_path):
    ok = subprocess.run(
        CLI + ["replay", str(phases.first), "--out", str(tmp_path / "a")], capture_output=True, text=True, timeout=600
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "all match" in ok.stdout and "t_tot" in ok.stdout, ok.stdout
    pngs = sorted((tmp_path / "a").glob("trial-*.png"))
    assert pngs and all(p.stat().st_size > 10_000 for p in pngs)
    bad = subprocess.run(
        CLI + ["replay", str(phases.first), "--no-plots", "--surface-angle-min-deg", "21"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert bad.returncode == 1 and "MISMATCH at tick" in bad.stdout, bad.stdout + bad.stderr
    assert "Traceback" not in bad.stderr


def test_5_a_session_killed_with_sigkill_is_readable_and_the_system_is_recorded_from_outside(phases, tmp_path):
    rig = phases.rig
    twin = rig.start_twin()
    outside = tmp_path / "outside.mcap"
    args = [
        "record",
        "--connect",
        rig.e0,
        "--connect",
        rig.e1,
        "--keys",
        f"{rig.keys.prefix}/**",
        "--out",
        str(outside),
    ]
    recorder = subprocess.Popen(
        CLI + args + ["--duration-s", "6"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        phases.wait(lambda: len(phases.sessions()) == 2, "the second session's file")
        second = phases.sessions()[-1]
        t0 = time.monotonic()
        rig.wait(lambda: time.monotonic() - t0 > 3.0, "three seconds of the second session")
        twin.kill()
        rec = open_recording(second)
        assert rec.truncated, "a killed node cannot have closed its file"
        ticks = [obj["now_ns"] for _, obj in rec.json(TOPIC_TICK)]
        assert len(ticks) > 500, "the second session recorded less than a second of ticks"
        assert ticks == sorted(ticks) and ticks[-1] - ticks[0] > 1.0e9
        result = replay_recording(rec)
        assert result.mismatch is None, result.mismatch.sentence()
        out, _ = recorder.communicate(timeout=60)
        assert recorder.returncode == 0, out
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.communicate(timeout=10)
    ext = open_recording(outside)
    assert ext.info["mode"] == "record" and not ext.truncated
    got = list(ext.records())
    keys = {m.topic for m in got}
    assert {rig.keys.falcon_force, rig.keys.twin_status} <= keys, (keys, out)
    assert all(m.channel.metadata["direction"] == "received" for m in got)
