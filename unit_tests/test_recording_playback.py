"""Playing a recording in the viewer: the recorded ticks come back exactly, and the timeline
(pause, scrub, speed) decides which one is shown."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import urllib.request

import pytest

import assets
from twin.observe import GateReport, TickReport
from twin.recording.playback import Playback, PlaybackError, recorded_ticks, tick_from_json
from twin.recording.reader import open_recording
from twin.recording.writer import TOPIC_TICK, SessionRecorder, tick_json
from twin.rig import wait_until


def report(t_s: float, approved: bool = True, gate: GateReport | None = None) -> TickReport:
    return TickReport(
        t_s=t_s,
        now_ns=int(t_s * 1e9),
        mode="rehearsal",
        stage="VERTICAL",
        q_rad=(0.1, -0.2, 0.3, 0.0, 0.5, t_s),
        tip_m=(0.2, 0.0, 0.1 + t_s),
        tip_target_m=(0.2, 0.01, 0.1),
        rcm_m=None,
        force_n=(0.5, -0.25, 1.0),
        blocked_code=None,
        blocked_text=None,
        approved=approved,
        gate=gate,
    )


class FakeViewer:
    def __init__(self) -> None:
        self.playing = True
        self.speed = 1.0
        self.shown: list[TickReport] = []
        self.times: list[float] = []
        self.timeline: tuple[float, float] | None = None
        self.on_seek = None

    def enable_timeline(self, t0, t1, on_seek):
        self.timeline = (t0, t1)
        self.on_seek = on_seek

    def observe(self, r: TickReport) -> None:
        self.shown.append(r)

    def set_time(self, t: float) -> None:
        self.times.append(t)


def test_a_tick_report_survives_its_json_channel():
    gate = GateReport(False, ("COLLISION_NOGO:pleura",), "the shaft hits the pleura", 0.0012, 21.5)
    for r in (report(0.5), report(1.25, approved=False, gate=gate)):
        assert tick_from_json(tick_json(r)) == r


def test_the_timeline_plays_pauses_scrubs_and_speeds_up():
    ticks = [report(i * 0.1) for i in range(11)]  # 0.0 .. 1.0 s
    viewer = FakeViewer()
    pb = Playback(ticks, viewer)
    assert viewer.timeline == (0.0, pytest.approx(1.0))
    assert pb.step(0.0) is ticks[0]
    assert pb.step(0.25) is ticks[2]  # 0.25 s: the last tick at or before it
    viewer.speed = 2.0
    assert pb.step(0.2) is ticks[6]  # 0.25 + 2 x 0.2 = 0.65 s
    viewer.playing = False
    assert pb.step(5.0) is ticks[6]  # paused: time stands still
    viewer.on_seek(0.31)  # a person drags the slider
    assert pb.step(1.0) is ticks[3]
    viewer.playing = True
    assert pb.step(10.0) is ticks[-1]  # never past the end
    assert viewer.times[-1] == pytest.approx(1.0)
    assert viewer.shown[-1] is ticks[-1]


def test_a_recording_without_ticks_cannot_be_played():
    with pytest.raises(PlaybackError, match="no tick reports"):
        Playback([], FakeViewer())


@pytest.fixture
def tiny_recording(tmp_path):
    ticks = [report(i * 0.002) for i in range(200)]
    with SessionRecorder.open_session(
        tmp_path / "sessions",
        "rehearsal",
        scene_path=assets.path("scene.toml"),
        urdf_path=assets.path("meca500", "meca500.urdf"),
        field_id=None,
    ) as rec:
        for r in ticks:
            rec.record_tick(r)
        path = rec.path
    return path, ticks


def test_the_recorded_ticks_come_back_in_order(tiny_recording):
    path, ticks = tiny_recording
    assert recorded_ticks(open_recording(path).json(TOPIC_TICK)) == ticks


@pytest.mark.hil
def test_replay_view_serves_the_session_and_stops_on_sigterm(tiny_recording, tmp_path):
    path, _ = tiny_recording
    log = tmp_path / "replay.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "twin.cli", "replay", str(path), "--view", "--no-plots"],
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        line = wait_until(
            lambda: (
                next((ln for ln in log.read_text().splitlines() if "open http://127.0.0.1:" in ln), None)
                or (proc.poll() is not None and "exited")
            ),
            120.0,
            "the replay's viewer URL",
            context=log.read_text,
        )
        assert line != "exited", log.read_text()
        url = line.split("open ", 1)[1].split(" ", 1)[0]
        with urllib.request.urlopen(url, timeout=10.0) as page:
            assert page.status == 200
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30.0) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10.0)
