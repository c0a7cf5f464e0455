"""The session recorder with its MCAP writer in a child process (SessionRecorder(writer_process=True),
twin.recording.child): the same file as the thread writer, a dead or stuck child reported and never
raised to the caller, a full pipe counted, and no orphan when the recording process dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import assets
from twin.recording.reader import open_recording
from twin.recording.writer import RecordingError, SessionRecorder
from unit_tests.test_recording import report

SCENE = assets.path("scene.toml")
URDF = assets.path("meca500", "meca500.urdf")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) is gone for this purpose
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def _wait_gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.02)
    return not _alive(pid)


def _record_some(r: SessionRecorder) -> None:
    for i in range(300):
        r.record_bus("pcnl/robot/state", bytes([i % 256]) * 40, 1_000 + i, 2_000 + i, "received")
        r.record_tick(report(i))
    r.record_json("trial/begin", {"trial": "t1"}, 5_000)
    r.record_bus_batch("pcnl/falcon/state", [b"a" * 10, b"b" * 10], 6_000)


def test_the_child_writes_the_same_records_metadata_and_attachments_as_the_thread(tmp_path):
    files = {}
    for child in (False, True):
        with SessionRecorder(
            tmp_path / f"{child}.mcap", "shadow", scene_path=SCENE, urdf_path=URDF, field_id="f", writer_process=child
        ) as r:
            assert (r.writer_pid is not None) == child
            _record_some(r)
        assert r.stats().lost == 0 and r.stats().error is None
        files[child] = open_recording(r.path)
    thread, child = files[False], files[True]
    assert not child.truncated
    assert list(child.records(None)) == list(thread.records(None))
    assert child.attachments == thread.attachments
    strip = {"created_utc", "monotonic_to_utc_ns"}
    assert {k: v for k, v in child.metadata["pcnl-twin"].items() if k not in strip} == {
        k: v for k, v in thread.metadata["pcnl-twin"].items() if k not in strip
    }


def test_a_killed_writer_process_is_reported_once_and_the_caller_goes_on(tmp_path):
    problems: list[tuple[str, str]] = []
    r = SessionRecorder(
        tmp_path / "k.mcap",
        "shadow",
        writer_process=True,
        flush_interval_s=0.05,
        on_problem=lambda code, text: problems.append((code, text)),
    )
    pid = r.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    assert _wait_gone(pid, 10.0)
    deadline = time.monotonic() + 10.0
    while r.error is None and time.monotonic() < deadline:  # the next flush finds the pipe broken
        r.record_tick(report(0))
        time.sleep(0.01)
    assert r.error is not None and "writer process" in r.error and str(pid) in r.error
    lost = r.lost
    r.record_tick(report(1))  # still accepted, counted: the loop never sees the failure
    assert r.lost == lost + 1
    stats = r.close()
    assert stats.error == r.error and stats.lost > 0
    assert [code for code, _ in problems].count("RECORDING_FAILED") == 1
    with pytest.raises(RecordingError, match="writer process"):
        r.check()


def test_a_writer_process_that_stops_reading_fills_the_pipe_and_that_is_counted_not_silent(tmp_path, monkeypatch):
    import twin.recording.child as child_mod

    monkeypatch.setattr(child_mod, "SEND_TIMEOUT_S", 0.5)
    problems: list[tuple[str, str]] = []
    r = SessionRecorder(
        tmp_path / "s.mcap",
        "shadow",
        writer_process=True,
        flush_interval_s=0.05,
        on_problem=lambda code, text: problems.append((code, text)),
    )
    pid = r.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # alive, reading nothing: the pipe fills up
    try:
        deadline = time.monotonic() + 20.0
        offered = 0
        while r.error is None and time.monotonic() < deadline:
            r.record_bus("k", b"x" * 4096, offered, offered)
            offered += 1
            if offered % 64 == 0:
                time.sleep(0.005)
        assert r.error is not None and "took nothing" in r.error, r.error
        stats = r.stats()
        assert stats.records + stats.lost <= offered and stats.lost > 0
        assert any(code == "RECORDING_FAILED" for code, _ in problems)
    finally:
        os.kill(pid, signal.SIGCONT)
        r.close()
    assert _wait_gone(pid, 10.0)


PARENT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import assets
    from twin.recording.writer import SessionRecorder
    r = SessionRecorder(Path(sys.argv[1]), "shadow", scene_path=assets.path("scene.toml"), flush_interval_s=0.2,
                        writer_process=True)
    print("pid", r.writer_pid, flush=True)
    i = 0
    while True:
        r.record_json("count", {"i": i}, i)
        i += 1
        if i % 100 == 0:
            print(i, flush=True)
        time.sleep(0.0005)
    """
)


def test_sigkill_of_the_recording_process_ends_its_writer_process_and_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        first = parent.stdout.readline().split()
        assert first and first[0] == "pid", first
        writer_pid = int(first[1])
        deadline = time.monotonic() + 60.0
        last = 0
        while last < 2000 and time.monotonic() < deadline:
            line = parent.stdout.readline()
            if not line:
                break
            last = int(line)
        assert last >= 2000, "the recording process did not get going"
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10.0)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(timeout=10.0)
        if parent.stdout is not None:
            parent.stdout.close()
    assert _wait_gone(writer_pid, 30.0), "the writer process outlived the recording process"
    rec = open_recording(path)
    assert rec.truncated  # no summary: the file says the session did not end cleanly
    got = [obj["i"] for _, obj in rec.json("count")]
    assert got == list(range(len(got)))  # no gap: everything handed to the writer process
    assert len(got) >= last - 1000, (len(got), last)


def test_a_writer_process_that_cannot_write_is_an_error_at_start(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    with pytest.raises(RecordingError, match="/dev/full"):
        SessionRecorder(Path("/dev/full"), "shadow", overwrite=True, min_free_bytes=0, writer_process=True)
