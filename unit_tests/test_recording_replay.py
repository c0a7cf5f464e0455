"""Record a twin loop's session at the bus seam, then replay it through a fresh loop (twin.recording.replay).

The recorded loop runs on a LocalBus wrapped in a RecordingBus, on a simulated clock driven by the
test (nothing depends on thread timing), with synthetic Falcon and robot records: a perfect arm
that is where the last approval put it. The trainee's grip goes down to the port, presses the
entry button there, and pushes the tip 60 mm in along a direction in which the shaft meets the
kidney surface at about 20.3 degrees (found with the gate): approved at the default 20 degree
limit, rejected by a gate one degree stricter.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers import wire
from drivers.auth import AuthKey
from drivers.bus import LocalBus
from drivers.falcon.codec import Buttons
from drivers.falcon.mapping import DEFAULT_MAPPING
from drivers.wire import (
    ApprovalAction,
    ApprovedCommand,
    Encoder,
    FalconState,
    Keys,
    OperatorCommand,
    OperatorOp,
    RobotFlags,
    RobotState,
)
from twin.live import LiveConfig, TwinLoop
from twin.recording.bus import unpack_unverified
from twin.recording.live import LiveRecording
from twin.recording.reader import open_recording
from twin.recording.replay import ReplayError, replay_recording
from twin.recording.writer import TOPIC_EVENT, TOPIC_TICK, TOPIC_TRIAL_BEGIN, TOPIC_TRIAL_END, SessionRecorder

READY = int(RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED | RobotFlags.ARMED)
PERIOD_NS = 2_000_000
N_TICKS = 1500
T0_NS = 10_000_000_000
TILT_DEG, AZIMUTH_DEG = 16.0, 285.0  # the insertion direction about the port axis (see the module docstring)


def insertion_direction(scene) -> np.ndarray:
    a = np.asarray(scene.port.axis, float)
    u = np.cross(a, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    t, z = np.radians(TILT_DEG), np.radians(AZIMUTH_DEG)
    return np.cos(t) * a + np.sin(t) * (np.cos(z) * u + np.sin(z) * v)


def grip_path(scene, n_ticks: int):
    """(target, buttons) per tick: to the port, a CENTER press there, then 60 mm in along the direction."""
    home_tip = scene.robot().tip(scene.home_q)
    port = np.asarray(scene.port.center_m, float)
    d = insertion_direction(scene)
    out = []
    for i in range(n_ticks):
        t = i * PERIOD_NS * 1e-9
        if t < 1.0:
            p = home_tip + (port - home_tip) * min(1.0, t / 0.5)
        elif t < 1.8:
            p = port + d * 0.035 * (t - 1.0) / 0.8
        else:
            p = port + d * min(0.060, 0.035 + 0.025 * (t - 1.8) / 0.8)
        buttons = Buttons.CENTER if 0.85 <= t < 0.88 else 0
        out.append((p, buttons))
    return out


class Session:
    """The recorded side: a TwinLoop on a RecordingBus over a LocalBus, driven tick by tick."""

    def __init__(self, folder, scene, gate, world, **config):
        self.key = AuthKey.generate()
        self.keys = Keys("rectest")
        self.now_ns = T0_NS
        config.setdefault("go_home", False)
        config.setdefault("haptics", False)
        self.config = LiveConfig(**config)
        self.inner = LocalBus()
        self.recording = LiveRecording.open(  # as the twin node records
            folder,
            self.inner,
            scene=scene,
            urdf_path=world.urdf_path,
            gate_config=gate.config,
            config=self.config,
            keys=self.keys,
            clock_ns=self.clock,
        )
        self.recorder, self.bus = self.recording.recorder, self.recording.bus
        self.loop = TwinLoop(
            self.bus, scene, self.config, key=self.key, keys=self.keys, gate=gate, world=world, clock_ns=self.clock
        )
        self.recording.attach(self.loop)
        self.falcon_enc = Encoder("falcon-driver", self.key)
        self.robot_enc = Encoder("meca500-driver", self.key)
        self.operator_enc = Encoder("operator", self.key)
        self.q = np.asarray(scene.home_q, float)
        self.moves = 0
        self._approvals: list[bytes] = []
        self.inner.subscribe(self.keys.approved_command, self._approvals.append)

    def clock(self) -> int:
        return self.now_ns

    def falcon(self, target, buttons: int = 0, stamp_ns: int | None = None) -> None:
        msg = FalconState(
            tuple(DEFAULT_MAPPING.to_device(target)),
            tuple(float(v) for v in target),
            (0.0,) * 3,
            int(buttons),
            int(buttons),
            0,
            7,
        )
        stamp = self.now_ns - 500_000 if stamp_ns is None else stamp_ns
        self.inner.publish(self.keys.falcon_state, self.falcon_enc.encode(msg, stamp))

    def robot(self, stamp_ns: int | None = None) -> None:
        msg = RobotState(0.0, tuple(float(v) for v in self.q), (0.0,) * 6, READY)
        stamp = self.now_ns - 700_000 if stamp_ns is None else stamp_ns
        self.inner.publish(self.keys.robot_state, self.robot_enc.encode(msg, stamp))

    def operator(self, op: OperatorOp) -> None:
        self.inner.publish(
            self.keys.robot_operator, self.operator_enc.encode(OperatorCommand(int(op), "pytest"), self.now_ns)
        )
        self.inner.flush()

    def run(self, path) -> None:
        for target, buttons in path:
            self.falcon(target, buttons)
            self.robot()
            self.now_ns += PERIOD_NS
            self.loop.tick()
            self.follow_approvals()

    def follow_approvals(self) -> None:
        """The arm takes the tick's MOVE approvals (a perfect arm)."""
        self.inner.flush()
        for payload in self._approvals:
            _, msg = unpack_unverified(payload)
            if msg.action == ApprovalAction.MOVE:
                self.q = np.asarray(msg.q, float)
                self.moves += 1
        self._approvals.clear()

    def close(self):
        self.loop.stop()
        self.inner.flush()
        stats = self.recording.close()
        self.inner.close()
        return stats


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, default_scene, safety_gate, world):
    """One session of the whole path (3 s of loop time), recorded and closed."""
    s = Session(tmp_path_factory.mktemp("sessions"), default_scene, safety_gate, world)
    s.run(grip_path(default_scene, N_TICKS))
    stats = s.close()
    assert stats.error is None and stats.lost == 0
    return s.recorder.path, s


def test_the_session_pushes_the_tool_into_the_kidney_near_the_angle_limit(recorded):
    path, s = recorded
    rec = open_recording(path)
    ticks = [obj for _, obj in rec.json(TOPIC_TICK)]
    assert len(ticks) == N_TICKS
    gates = [t["gate"] for t in ticks if t["gate"] and t["gate"]["surface_angle_deg"] is not None]
    assert len(gates) > 100 and all(g["ok"] for g in gates), "the tool must go into the kidney under approval"
    assert all(20.0 <= g["surface_angle_deg"] < 21.0 for g in gates), (
        "the shaft must meet the kidney within a degree of 20"
    )
    assert any(t["rcm_m"] is not None for t in ticks)
    assert s.moves > 1000


def test_the_sessions_trial_is_recorded_from_its_first_engaged_tick_with_its_criteria_at_the_end(recorded):
    from twin.recording.trials import recorded_trials

    path, _ = recorded
    rec = open_recording(path)
    ticks = list(rec.json(TOPIC_TICK))
    first_engaged = next(t for t, obj in ticks if obj["rcm_m"] is not None)
    ((begin_ns, begin),) = list(rec.json(TOPIC_TRIAL_BEGIN))
    ((end_ns, end),) = list(rec.json(TOPIC_TRIAL_END))  # the session ends inside it: closing ended it
    assert begin_ns == first_engaged and begin["trial"] == end["trial"] == "trial-live-1"
    assert end_ns == ticks[-1][0] and end["samples"] == sum(1 for _, o in ticks if o["rcm_m"] is not None)
    assert end["score"] is not None and end["score"]["path_length_m"] > 0.0, end
    # in the file, the trial's begin comes right after the tick that began it (written on the writer thread)
    order = [(m.topic, m.log_time_ns) for m in rec.records((TOPIC_TICK, TOPIC_TRIAL_BEGIN))]
    i = order.index((TOPIC_TRIAL_BEGIN, begin_ns))
    assert order[i - 1] == (TOPIC_TICK, begin_ns)
    (trial,) = recorded_trials(rec)
    assert trial.score_source == "recorded" and trial.score.path_length_m == end["score"]["path_length_m"]


def test_the_replay_of_a_recorded_session_approves_exactly_what_was_approved(recorded):
    path, _ = recorded
    result = replay_recording(open_recording(path))
    assert result.mismatch is None, result.mismatch.sentence()
    assert result.ok and result.ticks == N_TICKS
    assert result.approvals > 1000 and result.verdicts > 0


def test_a_gate_one_degree_stricter_is_caught_at_the_first_differing_tick(recorded):
    path, _ = recorded
    rec = open_recording(path)
    ticks = [obj for _, obj in rec.json(TOPIC_TICK)]
    first_below = next(
        i
        for i, t in enumerate(ticks, 1)
        if t["gate"] and t["gate"]["surface_angle_deg"] is not None and t["gate"]["surface_angle_deg"] < 21.0
    )
    result = replay_recording(rec, gate_overrides={"surface_angle_min_deg": 21.0})
    m = result.mismatch
    assert m is not None and not result.ok
    assert m.tick == first_below, m.sentence()  # exact up to the first step the stricter gate judges otherwise
    assert m.what in ("approval", "verdict", "gate"), m.sentence()


def test_an_altered_recorded_input_is_caught(tmp_path, monkeypatch, default_scene, safety_gate, world):
    """The replay feeds what was recorded: a Falcon record changed in the file changes the replay."""
    s = Session(tmp_path, default_scene, safety_gate, world)
    s.run(grip_path(default_scene, 300))
    s.close()
    rec = open_recording(s.recorder.path)
    # a recording whose inputs were edited: the replayed loop sees another grip and approves other joints
    from twin.recording import replay as replay_mod

    original = replay_mod.retag

    def shifted(payload, key, verify_key=None):
        out = original(payload, key, verify_key)
        got = unpack_unverified(out)
        if got is not None and isinstance(got[1], FalconState) and got[0] == 250:
            h = wire.peek_header(out)
            msg = got[1]
            moved = FalconState(
                msg.position_device_m,
                tuple(v + 0.002 for v in msg.position_workspace_m),
                msg.velocity_workspace_m_s,
                msg.buttons,
                msg.pressed,
                msg.released,
                msg.homing,
            )
            return wire.encode(moved, key, h.sender_id, h.session_id, h.seq, h.t_mono_ns)
        return out

    monkeypatch.setattr(replay_mod, "retag", shifted)
    result = replay_recording(rec)
    assert result.mismatch is not None and result.mismatch.what == "approval"
    assert result.mismatch.tick == 250  # the Falcon record of seq 250 is the one tick 250 drained


def test_an_operator_reset_replays_with_its_effect(tmp_path, default_scene, safety_gate, world):
    """A latched DIVERGED cleared by the operator's reset: the replay sees the same latch and the same reset."""
    s = Session(tmp_path, default_scene, safety_gate, world)
    start = grip_path(default_scene, 1)[0][0]
    for i in range(200):
        s.falcon(start)
        s.robot()
        s.now_ns += PERIOD_NS
        s.loop.tick()
        s.inner.flush()
        s._approvals.clear()
        if i == 100:
            s.q = s.q + 0.2  # the arm jumps: DIVERGED latches
        if i == 150:
            s.q = np.asarray(default_scene.home_q, float)
            s.operator(OperatorOp.RESET_ERROR)
    s.close()
    rec = open_recording(s.recorder.path)
    kinds = [obj["kind"] for _, obj in rec.json(TOPIC_EVENT)]
    assert "BLOCKED:DIVERGED" in kinds and "OPERATOR_RESET" in kinds
    result = replay_recording(rec)
    assert result.mismatch is None, result.mismatch.sentence()


def test_a_recording_without_the_loop_settings_is_refused_with_a_sentence(tmp_path, default_scene):
    with SessionRecorder(tmp_path / "x.mcap", "shadow", scene_path=default_scene.path) as r:
        r.record_json("something", {"a": 1}, 1)
    with pytest.raises(ReplayError, match="live_config"):
        replay_recording(open_recording(tmp_path / "x.mcap"))


def test_a_rehearsal_recording_is_not_replayed_through_the_loop(tmp_path, default_scene):
    with SessionRecorder(tmp_path / "r.mcap", "rehearsal", scene_path=default_scene.path) as r:
        r.record_json("trial/begin", {"trial": "x"}, 1)
    with pytest.raises(ReplayError, match="rehearsal"):
        replay_recording(open_recording(tmp_path / "r.mcap"))


def test_approved_commands_in_the_recording_are_byte_for_byte_what_was_published(recorded):
    path, s = recorded
    rec = open_recording(path)
    approvals = [m for m in rec.records() if m.topic == s.keys.approved_command]
    assert approvals and all(m.channel.metadata["direction"] == "sent" for m in approvals)
    got = [wire.decode(m.data, s.key, ApprovedCommand) for m in approvals]  # the tag verifies: the bytes are intact
    assert [r.seq for r in got] == list(range(1, len(got) + 1))
    assert [m.publish_time_ns for m in approvals] == [r.t_mono_ns for r in got]  # publish time = the record's stamp
    inputs = [m for m in rec.records() if m.topic == s.keys.falcon_state]
    assert len(inputs) == N_TICKS and all(m.channel.metadata["direction"] == "received" for m in inputs)


def test_a_session_of_late_ticks_replays_with_its_inputs_judged_when_they_were_drained(
    tmp_path, default_scene, safety_gate, world
):
    """Every tick descheduled 8 ms between reading its clock and draining its inputs, whose records are
    stamped 6 ms after the tick's start: the node accepts them (judged after the drain), and the replay,
    judging them at the recorded drain time, approves exactly the same."""

    class LateSession(Session):
        reads = 0

        def clock(self) -> int:
            self.reads += 1
            return self.now_ns if self.reads == 1 else self.now_ns + 8_000_000

    s = LateSession(tmp_path, default_scene, safety_gate, world)
    for target, buttons in grip_path(default_scene, 200):
        s.now_ns += PERIOD_NS
        s.falcon(target, buttons, stamp_ns=s.now_ns + 6_000_000)
        s.robot(stamp_ns=s.now_ns + 6_000_000)
        s.inner.flush()
        s.reads = 0
        s.loop.tick()
        s.follow_approvals()
    assert s.loop.robot_in.guard.rejected.get("from_future", 0) == 0 and s.moves > 100
    s.close()
    result = replay_recording(open_recording(s.recorder.path))
    assert result.mismatch is None, result.mismatch.sentence()
    assert result.approvals > 100
