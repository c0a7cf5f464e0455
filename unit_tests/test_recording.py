"""The session recorder and its reader (twin.recording.writer, twin.recording.reader), without a loop."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import namedtuple
from pathlib import Path

import pytest

import assets
from drivers.auth import AuthKey
from drivers.wire import Encoder, Event
from twin.observe import GateReport, TickReport
from twin.recording.reader import RecordingFileError, open_recording
from twin.recording.writer import (
    TOPIC_RECORDER,
    TOPIC_TICK,
    TOPIC_TIP,
    RecordingError,
    SessionRecorder,
    tick_json,
)

URDF = assets.path("meca500", "meca500.urdf")
SCENE = assets.path("scene.toml")


def report(i: int, *, gate_ok: bool = True) -> TickReport:
    return TickReport(
        t_s=i * 2e-3,
        now_ns=1_000_000_000 + i * 2_000_000,
        mode="shadow",
        stage="VERTICAL",
        q_rad=(0.0, 0.1, 0.2, 0.0, 0.3, 0.0),
        tip_m=(0.19, -0.03, 0.15 - i * 1e-5),
        tip_target_m=(0.19, -0.03, 0.14),
        rcm_m=None,
        force_n=(0.0, 0.0, 0.5),
        blocked_code=None,
        blocked_text=None,
        approved=gate_ok,
        gate=GateReport(gate_ok, () if gate_ok else ("SURFACE_ANGLE",), "", float("inf"), None),
    )


def open_session(tmp_path: Path, **options) -> SessionRecorder:
    return SessionRecorder.open_session(
        tmp_path / "sessions", "shadow", scene_path=SCENE, urdf_path=URDF, field_id="field-abc", **options
    )


def test_a_session_folder_is_made_and_the_file_holds_every_record_with_its_metadata(tmp_path):
    enc = Encoder("twin-node", AuthKey.generate())
    payloads = [enc.encode(Event(0, i, "X", "y"), 5_000 + i) for i in range(200)]
    with open_session(tmp_path, extra_metadata={"prefix": "pcnl"}) as r:
        for i, p in enumerate(payloads):
            r.record_bus("pcnl/twin/event", p, 10_000 + i, 5_000 + i, "sent")
        for i in range(50):
            r.record_tick(report(i))
        r.record_json("trial/begin", {"trial": "t1"}, 7, {"type": "object", "required": ["trial"]})
    folder = r.path.parent
    assert folder.parent == tmp_path / "sessions" and folder.name.endswith("-shadow") and r.path.name == "session.mcap"
    rec = open_recording(r.path)
    assert not rec.truncated
    assert rec.info["mode"] == "shadow" and rec.info["wire_version"] == "2" and rec.info["field_id"] == "field-abc"
    assert rec.info["software_version"] and rec.session == {"prefix": "pcnl"}
    assert rec.attachments["scene/scene.toml"] == SCENE.read_bytes()
    assert rec.attachments["scene/phantom/kidney.stl"] == assets.path("phantom", "kidney.stl").read_bytes()
    assert rec.attachments["urdf/meca500.urdf"] == URDF.read_bytes()
    got = [(lt, pt, d) for topic, lt, pt, d in rec.messages(["pcnl/twin/event"])]
    assert got == [(10_000 + i, 5_000 + i, p) for i, p in enumerate(payloads)]  # byte for byte, both times
    ticks = list(rec.json(TOPIC_TICK))
    assert [t for t, _ in ticks] == [report(i).now_ns for i in range(50)]
    assert ticks[3][1]["tip_m"] == list(report(3).tip_m) and ticks[3][1]["gate"]["min_clearance_m"] is None
    assert list(rec.json("trial/begin")) == [(7, {"trial": "t1"})]


def test_json_channels_carry_their_schema_and_foxglove_channels_use_the_well_known_names(tmp_path):
    from mcap.reader import make_reader

    with open_session(tmp_path, viz_rate_hz=50.0) as r:
        for i in range(100):  # 0.2 s at 500 Hz
            r.record_tick(report(i))
        r.record_json("trial/begin", {"trial": "t1"}, 7, {"type": "object", "title": "begin"})
    with open(r.path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    by_topic = {c.topic: (c, summary.schemas[c.schema_id]) for c in summary.channels.values()}
    assert by_topic["trial/begin"][1].encoding == "jsonschema"
    assert json.loads(by_topic["trial/begin"][1].data) == {"type": "object", "title": "begin"}
    assert by_topic["/tf"][1].name == "foxglove.FrameTransforms" and by_topic["/tf"][0].message_encoding == "json"
    assert by_topic[TOPIC_TIP][1].name == "foxglove.PoseInFrame"
    tips = list(open_recording(r.path).json(TOPIC_TIP))
    assert 9 <= len(tips) <= 11  # 50 Hz of 0.2 s
    (desc,) = [obj for _, obj in open_recording(r.path).json("/robot_description")]
    assert desc == {"data": URDF.read_text()} and by_topic["/robot_description"][1].name == "std_msgs/String"
    tf = next(open_recording(r.path).json("/tf"))[1]
    children = [t["child_frame_id"] for t in tf["transforms"]]
    assert children[:6] == [f"link_{i}" for i in range(1, 7)] and "tool_tip" in children


def test_the_urdf_frames_reproduce_the_robot_kinematics(default_scene):
    """The /tf transforms chained from the base give the same flange pose as ik's forward kinematics."""
    import numpy as np

    from twin.recording.foxglove import UrdfChain

    chain = UrdfChain.from_urdf(URDF.read_bytes())
    q = (0.3, -0.2, 0.4, 0.5, -0.6, 0.7)
    tf = chain.frame_transforms(q, 0)["transforms"]
    T = np.eye(4)
    for t in tf[:6]:
        x, y, z, w = (t["rotation"][k] for k in "xyzw")
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = [t["translation"][k] for k in "xyz"]
        T = T @ step
    flange = default_scene.robot().flange(np.array(q))
    assert np.allclose(T[:3, 3], flange[:3, 3], atol=1e-6)
    assert np.allclose(T[:3, :3] @ [0, 0, 1], flange[:3, :3] @ [0, 0, 1], atol=1e-6)  # the tool axis


def test_a_full_queue_loses_records_counted_and_reported(tmp_path):
    import threading

    problems = []
    r = open_session(tmp_path, queue_capacity=10, on_problem=lambda code, text: problems.append((code, text)))
    busy, release = threading.Event(), threading.Event()

    def slow() -> dict:
        busy.set()
        release.wait(10.0)
        return {"slow": True}

    r.record_computed("slow", slow, 1)
    assert busy.wait(10.0)  # the writer thread is held up: nothing leaves the queue now
    for i in range(100):
        r.record_json("x", {"i": i}, i)
    assert r.lost == 90
    release.set()
    stats = r.close()
    assert stats.lost == 90
    assert any(code == "RECORDING_LOST" and "90" in text for code, text in problems), problems
    rec = open_recording(r.path)
    assert [obj["i"] for _, obj in rec.json("x")] == list(range(10))
    lost = [obj for _, obj in rec.json(TOPIC_RECORDER)]
    assert lost and lost[-1]["kind"] == "LOST" and lost[-1]["lost"] == 90
    with pytest.raises(RecordingError, match="lost"):
        r.check()


def test_the_caller_never_waits_for_the_disk(tmp_path):
    r = open_session(tmp_path)
    t0 = time.perf_counter()
    for i in range(20_000):
        r.record_bus("k", b"x" * 100, i, i)
    per_record_s = (time.perf_counter() - t0) / 20_000
    r.close()
    assert r.lost == 0
    # not a timing assertion on the machine: the queue took all of it without the writer
    assert sum(1 for _ in open_recording(r.path).messages(["k"])) == 20_000, per_record_s


def test_an_unwritable_or_full_destination_is_an_error_at_start(tmp_path, monkeypatch):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(RecordingError, match="afile"):
        SessionRecorder.open_session(blocker, "shadow", scene_path=SCENE, urdf_path=None, field_id=None)
    with pytest.raises(RecordingError, match="sub"):
        SessionRecorder.open_session(blocker / "sub", "shadow", scene_path=SCENE, urdf_path=None, field_id=None)
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9 - 10**6, 10**6))
    with pytest.raises(RecordingError, match="MB free"):
        SessionRecorder.open_session(tmp_path / "s", "shadow", scene_path=SCENE, urdf_path=None, field_id=None)
    with pytest.raises(RecordingError, match="mode"):
        SessionRecorder.open_session(tmp_path / "s", "../x", scene_path=SCENE, urdf_path=None, field_id=None)


def test_dev_full_fails_at_start(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    with pytest.raises(RecordingError, match="/dev/full"):
        SessionRecorder(Path("/dev/full"), "shadow", overwrite=True, min_free_bytes=0)


def test_a_disk_error_during_the_session_is_reported_and_never_raised_to_the_caller(tmp_path):
    problems = []
    r = open_session(tmp_path, on_problem=lambda code, text: problems.append((code, text)), flush_interval_s=0.05)
    r.record_tick(report(0))
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, r._fh.fileno())  # the disk fills up under the recorder
    finally:
        os.close(full)
    deadline = time.monotonic() + 10.0
    while r.error is None and time.monotonic() < deadline:
        r.record_bus("k", b"x" * 1000, 1, 1)
        time.sleep(0.01)
    assert r.error is not None and "No space left" in r.error
    r.record_tick(report(1))  # still accepted (and counted as lost): the caller goes on
    stats = r.close()
    assert stats.error == r.error and stats.lost > 0
    assert [code for code, _ in problems].count("RECORDING_FAILED") == 1


def test_records_after_close_are_refused_loudly(tmp_path):
    r = open_session(tmp_path)
    r.close()
    r.close()  # idempotent
    with pytest.raises(RecordingError, match="closed"):
        r.record_json("x", {}, 1)


def test_records_offered_after_a_write_error_are_each_counted_as_lost(tmp_path):
    r = open_session(tmp_path, flush_interval_s=0.05)
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, r._fh.fileno())
    finally:
        os.close(full)
    deadline = time.monotonic() + 10.0
    while r.error is None and time.monotonic() < deadline:
        r.record_bus("k", b"x" * 1000, 1, 1)
        time.sleep(0.01)
    assert r.error is not None
    before = r.lost
    for i in range(50):
        r.record_bus("k", b"y", i, i)
        r.record_tick(report(i))
    r.record_bus_batch("k", [b"a", b"b", b"c"], 7)
    assert r.lost == before + 103  # counted on the caller's thread, none queued and forgotten
    assert r.close().lost == before + 103


def test_a_record_that_cannot_be_encoded_is_lost_and_reported_and_the_writer_goes_on(tmp_path):
    problems = []
    r = open_session(tmp_path, on_problem=lambda code, text: problems.append((code, text)))
    r.record_bus("k", b"first", 1, 1)
    r.record_bus("k", None, 2, 2)  # type: ignore[arg-type]  # a caller's bug: not bytes
    r.record_json("x", {"bad": float("nan")}, 3)  # not JSON
    r.record_bus("k", b"last", 4, 4)
    stats = r.close()
    assert stats.error is None and stats.lost == 2
    assert [code for code, _ in problems].count("RECORDING_LOST") >= 2, problems
    assert [data for _, _, _, data in open_recording(r.path).messages(["k"])] == [b"first", b"last"]


def test_a_tick_recorded_later_is_built_on_the_writer_thread_in_its_place_among_the_records_around_it(tmp_path):
    built_on: list[str] = []

    def build(i: int) -> TickReport:
        built_on.append(threading.current_thread().name)
        return report(i)

    def follower(rep: TickReport) -> None:  # as LiveTrials does: a record made on the writer thread, on one tick
        if rep.now_ns == report(2).now_ns:
            r.record_json("trial/begin", {"trial": "t1"}, rep.now_ns)

    r = open_session(tmp_path, viz_rate_hz=0.0)
    r.add_tick_follower(follower)
    for i in range(5):
        r.record_bus("k", b"%d" % i, report(i).now_ns - 1, None)
        r.record_tick_later(build, (i,))
    r.on_writer(lambda: r.record_json("trial/end", {"trial": "t1"}, report(4).now_ns))
    r.record_bus("k", b"after", report(4).now_ns + 1, None)
    stats = r.close()
    assert stats.error is None and stats.lost == 0
    assert set(built_on) == {r._thread.name} and len(built_on) == 5  # never on the caller's thread
    order = [m.topic if m.topic != "k" else m.data.decode() for m in open_recording(r.path).records()]
    ticks = [TOPIC_TICK]
    assert order == (
        ["0", *ticks, "1", *ticks, "2", *ticks, "trial/begin", "3", *ticks, "4", *ticks, "trial/end", "after"]
    )
    got = [obj for _, obj in open_recording(r.path).json(TOPIC_TICK)]
    assert got == [json.loads(json.dumps(tick_json(report(i)))) for i in range(5)]  # what record_tick writes


def test_a_tick_whose_report_cannot_be_built_or_whose_follower_fails_is_lost_counted_and_reported(tmp_path):
    problems = []
    r = open_session(tmp_path, on_problem=lambda code, text: problems.append((code, text)), viz_rate_hz=0.0)

    def follower(rep: TickReport) -> None:
        if rep.now_ns == report(2).now_ns:
            raise RuntimeError("a follower's bug")

    def build(i: int) -> TickReport:
        if i == 1:
            raise ValueError("no such tick")
        return report(i)

    r.add_tick_follower(follower)
    for i in range(4):
        r.record_tick_later(build, (i,))
    stats = r.close()
    assert stats.error is None and stats.lost == 2
    texts = [text for code, text in problems if code == "RECORDING_LOST"]
    assert any("report could not be built" in t and "no such tick" in t for t in texts), texts
    assert any("tick follower failed" in t and "a follower's bug" in t for t in texts), texts
    assert [t for t, _ in open_recording(r.path).json(TOPIC_TICK)] == [report(i).now_ns for i in (0, 2, 3)]


def test_the_writer_thread_hands_the_gil_over_with_a_real_sleep_between_short_slices(tmp_path, monkeypatch):
    import twin.recording.writer as writer_mod

    pauses: list[float] = []
    real_sleep = time.sleep

    class _Time:  # the writer module's view of `time`: the same clock, its sleeps noted
        def __getattr__(self, name):
            return getattr(time, name)

        @staticmethod
        def sleep(s: float) -> None:
            pauses.append(s)
            real_sleep(s)

    monkeypatch.setattr(writer_mod, "WRITER_SLICE_S", 0.0)  # every slice ends at once: a pause per 4 records
    monkeypatch.setattr(writer_mod, "time", _Time())
    r = open_session(tmp_path)
    for i in range(400):
        r.record_bus("k", b"x" * 100, i, i)
    stats = r.close()
    assert stats.lost == 0 and stats.records == 400
    # sleep(0) would keep the GIL on this thread (it takes it back before the waiting one runs)
    assert len(pauses) >= 50 and all(s > 0 for s in pauses), pauses[:5]


def test_a_recording_bus_whose_recorder_is_closed_still_delivers_everything(tmp_path):
    from drivers.bus import LocalBus
    from twin.recording.bus import RecordingBus

    r = open_session(tmp_path)
    r.close()
    got = []
    with LocalBus() as inner:
        bus = RecordingBus(inner, r)
        box = bus.mailbox("a", 8)
        bus.subscribe("b", got.append)
        bus.publish("a", b"to the mailbox")
        bus.publish("b", b"to the subscriber")
        inner.flush()
        assert box.drain() == [b"to the mailbox"]
        assert got == [b"to the subscriber"]
    # two publishes, one drain, one delivery: each refused by the closed recorder, counted
    assert bus.record_errors == 4


def test_a_ticks_telemetry_published_at_once_is_sent_in_order_and_recorded_as_if_published_one_by_one(tmp_path):
    from drivers.bus import LocalBus
    from twin.recording.bus import RecordingBus
    from twin.recording.writer import TOPIC_EVENT

    enc = Encoder("twin-node", AuthKey.generate())
    p = [enc.encode(Event(0, i, "X", f"event {i}"), 5_000 + i) for i in range(4)]
    got: list[tuple[str, bytes]] = []
    with open_session(tmp_path) as r, LocalBus() as inner:
        bus = RecordingBus(inner, r, clock_ns=lambda: 9_000, decode_keys={"k/event": TOPIC_EVENT})
        for key in ("k/event", "k/other"):
            inner.subscribe(key, lambda b, key=key: got.append((key, b)))
        bus.publish("k/event", p[0])
        bus.publish_many([("k/other", p[1]), ("k/event", p[2]), ("k/other", p[3])])
        inner.flush()
    assert got == [("k/event", p[0]), ("k/other", p[1]), ("k/event", p[2]), ("k/other", p[3])]
    assert bus.record_errors == 0
    rec = open_recording(r.path)
    sent = [(t, lt, pt, d) for t, lt, pt, d in rec.messages(["k/event", "k/other"])]
    assert sorted(sent) == sorted(
        [("k/event", 9_000, 5_000, p[0]), ("k/other", 9_000, 5_001, p[1])]
        + [("k/event", 9_000, 5_002, p[2]), ("k/other", 9_000, 5_003, p[3])]
    )
    assert [o["text"] for _, o in rec.json(TOPIC_EVENT)] == ["event 0", "event 2"]  # the decoded copies too


# ------------------------------------------------------------------ crash safety

CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import assets
    from twin.recording.writer import SessionRecorder
    r = SessionRecorder(Path(sys.argv[1]), "shadow", scene_path=assets.path("scene.toml"), flush_interval_s=0.2)
    i = 0
    t0 = time.monotonic()
    while True:
        r.record_json("count", {"i": i}, i)
        i += 1
        if i % 100 == 0:
            print(i, flush=True)
        time.sleep(0.0005)
    """
)


def test_a_recorder_killed_with_sigkill_leaves_a_file_readable_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        last = 0
        while last < 2000 and time.monotonic() < deadline:  # about a second of records, several flushes
            line = child.stdout.readline()
            if not line:
                break
            last = int(line)
        assert last >= 2000, "the recording child did not get going"
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10.0)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=10.0)
        child.stdout.close()
    rec = open_recording(path)
    assert rec.truncated and rec.truncation
    got = [obj["i"] for _, obj in rec.json("count")]
    assert got == list(range(len(got)))  # no gap: everything up to the last complete chunk
    assert len(got) >= last - 1000, (len(got), last)  # at most the last ~second (flushes every 0.2 s) is lost


# ------------------------------------------------------------------ bad input: one sentence naming the file


def make_valid(tmp_path: Path) -> Path:
    """A recording of 2000 ticks in many small chunks."""
    with SessionRecorder(tmp_path / "valid.mcap", "shadow", chunk_size_bytes=16 * 1024, overwrite=True) as r:
        for i in range(2000):
            r.record_tick(report(i))
    return r.path


def test_bad_files_are_refused_with_a_sentence_that_names_them(tmp_path):
    with pytest.raises(RecordingFileError, match=r"missing\.mcap: no such file"):
        open_recording(tmp_path / "missing.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(RecordingFileError, match=r"empty\.mcap: the file is empty"):
        open_recording(tmp_path / "empty.mcap")
    (tmp_path / "text.mcap").write_text("hello, not a recording\n")
    with pytest.raises(RecordingFileError, match=r"text\.mcap: not an MCAP file"):
        open_recording(tmp_path / "text.mcap")
    (tmp_path / "magic.mcap").write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(RecordingFileError, match=r"magic\.mcap: an MCAP file cut short"):
        open_recording(tmp_path / "magic.mcap")
    with pytest.raises(RecordingFileError, match="is a folder"):
        open_recording(tmp_path)


def test_a_foreign_mcap_file_is_refused(tmp_path):
    from mcap.writer import Writer

    for profile, name in (("ros2", "ros.mcap"), ("pcnl-twin", "nometa.mcap")):
        buf = io.BytesIO()
        w = Writer(buf)
        w.start(profile=profile, library="someone else")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
        (tmp_path / name).write_bytes(buf.getvalue())
    with pytest.raises(RecordingFileError, match=r"ros\.mcap: an MCAP file of another program \(profile 'ros2'"):
        open_recording(tmp_path / "ros.mcap")
    with pytest.raises(RecordingFileError, match=r"nometa\.mcap: .*without its 'pcnl-twin' metadata"):
        open_recording(tmp_path / "nometa.mcap")


def write_with_info(path: Path, **changes: str) -> Path:
    from mcap.writer import Writer

    info = dict(open_recording(make_valid(path.parent)).info)
    info.update(changes)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="pcnl-twin", library="pcnl-twin test")
        w.add_metadata("pcnl-twin", info)
        w.finish()
    return path


def test_an_incompatible_wire_or_format_version_is_refused(tmp_path):
    old = write_with_info(tmp_path / "wire1.mcap", wire_version="1")
    with pytest.raises(
        RecordingFileError, match=r"wire1\.mcap: recorded with wire format 1; this pcnl-twin speaks wire format 2"
    ):
        open_recording(old)
    newer = write_with_info(tmp_path / "v99.mcap", format_version="99")
    with pytest.raises(RecordingFileError, match=r"v99\.mcap: recording format version 99 is newer"):
        open_recording(newer)


def test_a_truncated_file_is_recovered_up_to_its_last_complete_chunk(tmp_path):
    path = make_valid(tmp_path)
    data = path.read_bytes()
    full = [obj["now_ns"] for _, obj in open_recording(path).json(TOPIC_TICK)]
    assert len(full) == 2000
    counts = []
    for frac in (0.95, 0.7, 0.5):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        rec = open_recording(cut)
        assert rec.truncated and rec.truncation
        got = [obj["now_ns"] for _, obj in rec.json(TOPIC_TICK)]
        assert got == full[: len(got)]
        counts.append(len(got))
    assert counts == sorted(counts, reverse=True) and counts[0] > 0
