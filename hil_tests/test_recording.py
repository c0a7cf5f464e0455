"""Session recordings on the four-process shadow rig: record, SIGKILL, record from outside, replay through the gate.

The rig (:func:`hil_tests.conftest.shadow_run` with ``record=True``: the twin node records into the
rig's temporary folder) runs one trial: the scripted grip goes to the port, the CENTER press engages
the entry point there, and the grip pushes the tip 60 mm in along a direction in which the shaft
meets the kidney surface at about 20.3 degrees (found with the gate on the default scene): the
gate approves it at its 20 degree limit, and a gate one degree stricter would not. The phases are
separate tests on one module-scoped rig, in order, so a failure names its phase.

1. the session is recorded, and the node closes the file at SIGTERM;
2. a second twin session killed with SIGKILL mid-session is readable up to its last full chunk
   (and replays), while ``pcnl-twin record`` records the running system from outside; the live part
   ends here: the rig is stopped, so that the replays below do not share the two cores with its
   idle nodes (the mock Falcon's 1 kHz loop alone takes half a core);
3. the first session's replay through a fresh twin loop approves exactly what the node approved;
4. the replay with the angle limit one degree higher reports the first differing tick;
5. ``pcnl-twin replay`` prints the criteria, writes a PNG per trial, and exits 1 on the mismatch
   (the two commands run side by side, each on its own core).
"""

from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from hil_tests.conftest import scripted_grip, shadow_run
from twin.recording.reader import Recording, open_recording
from twin.recording.replay import replay_recording
from twin.recording.writer import TOPIC_TICK, TOPIC_TRIAL_BEGIN
from twin.rig import CLI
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


@pytest.fixture(scope="module")
def phases(tmp_path_factory):
    """The module's run; ``phases.handed["first"]``: the first session's file (phase 1)."""
    grip = scripted_grip(WAYPOINTS, presses=[("CENTER", PRESS_S, 0.3)], duration_s=120.0)
    with shadow_run(tmp_path_factory.mktemp("recording"), grip, record=True, timeout_s=T) as run:
        yield run


@dataclass(frozen=True)
class FirstSession:
    path: Path
    rec: Recording
    ticks: list  # the recorded tick reports, in order


@pytest.fixture(scope="module")
def first_session(phases) -> FirstSession:
    """The first session's recording, opened and its ticks decoded once for the replay phases (read only)."""
    assert "first" in phases.handed, "phase 1 did not record the first session"
    rec = open_recording(phases.handed["first"])
    return FirstSession(phases.handed["first"], rec, [obj for _, obj in rec.json(TOPIC_TICK)])


def test_1_a_shadow_session_is_recorded_and_closed_at_sigterm(phases):
    rig = phases.rig
    twin = rig.nodes["twin-node"]
    assert "twin-node: recording the session to" in twin.log()
    rig.wait(lambda: "BLOCKED:ROBOT_DISARMED" in rig.events("twin_event"), "the twin waiting for the operator", T)
    rig.arm()
    phases.wait(rig.rcm_engaged, "the RCM engaged at the port")
    phases.wait(lambda: phases.falcon_at(P_DEEP), "the grip deep in the kidney")
    phases.wait(lambda: phases.falcon_at(P_OUT), "the grip back out")
    t_out = time.monotonic()
    phases.wait(lambda: time.monotonic() - t_out > 1.0, "a second outside")
    assert twin.stop() == 0, twin.log()[-3000:]
    assert "twin-node: recording closed" in twin.log() and "LOST" not in twin.log(), twin.log()[-2000:]
    (first,) = phases.sessions()
    rec = open_recording(first)
    assert not rec.truncated and rec.info["mode"] == "shadow" and rec.session["prefix"] == rig.keys.prefix
    assert "scene/scene.toml" in rec.attachments and rec.info["urdf_file"] in rec.attachments
    phases.handed["first"] = first
    print(f"operator recoveries during the run: {phases.recoveries}")


def test_2_a_session_killed_with_sigkill_is_readable_and_the_system_is_recorded_from_outside(phases, tmp_path):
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
        phases.close()  # the live part is over (module docstring); the rig's streams stay readable
    ext = open_recording(outside)
    assert ext.info["mode"] == "record" and not ext.truncated
    got = list(ext.records())
    keys = {m.topic for m in got}
    assert {rig.keys.falcon_force, rig.keys.twin_status} <= keys, (keys, out)
    assert all(m.channel.metadata["direction"] == "received" for m in got)


def test_3_the_replay_approves_exactly_what_the_node_approved(first_session):
    rec, ticks = first_session.rec, first_session.ticks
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


def test_4_a_gate_one_degree_stricter_is_reported_at_the_first_differing_tick(first_session):
    rec, ticks = first_session.rec, first_session.ticks
    first = next(i for i, t in enumerate(ticks, 1) if t["gate"] and (t["gate"]["surface_angle_deg"] or 90.0) < 21.0)
    result = replay_recording(rec, gate_overrides={"surface_angle_min_deg": 21.0})
    assert result.mismatch is not None and result.mismatch.tick == first, result.mismatch
    assert "SURFACE_ANGLE" in result.mismatch.replayed or result.mismatch.what == "approval", result.mismatch.sentence()


def test_5_the_replay_command_scores_plots_and_fails_on_the_mismatch(first_session, tmp_path):
    def start(name: str, *args: str) -> subprocess.Popen:
        """``pcnl-twin replay`` of the first session, its stdout and stderr to files (no pipe to fill and stall it)."""
        with (tmp_path / f"{name}.stdout").open("w") as out, (tmp_path / f"{name}.stderr").open("w") as err:
            return subprocess.Popen(CLI + ["replay", str(first_session.path), *args], stdout=out, stderr=err)

    def output(name: str) -> tuple[str, str]:
        return (tmp_path / f"{name}.stdout").read_text(), (tmp_path / f"{name}.stderr").read_text()

    # the two commands are independent: they run side by side, one per core
    ok = start("ok", "--out", str(tmp_path / "a"))
    bad = start("bad", "--no-plots", "--surface-angle-min-deg", "21")
    try:
        ok.wait(timeout=600)
        bad.wait(timeout=600)
    finally:
        for proc in (ok, bad):
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    (ok_out, ok_err), (bad_out, bad_err) = output("ok"), output("bad")
    assert ok.returncode == 0, ok_out + ok_err
    assert "all match" in ok_out and "t_tot" in ok_out, ok_out
    pngs = sorted((tmp_path / "a").glob("trial-*.png"))
    assert pngs and all(p.stat().st_size > 10_000 for p in pngs)
    assert bad.returncode == 1 and "MISMATCH at tick" in bad_out, bad_out + bad_err
    assert "Traceback" not in bad_err
