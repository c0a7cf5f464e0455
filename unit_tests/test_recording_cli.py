"""``pcnl-twin replay`` and ``pcnl-twin record`` on bad input, the twin node's recording options, and the
twin loop's tick observers (the hook the recorder and the viewer use)."""

from __future__ import annotations

import io

import pytest

from drivers.auth import AuthKey
from drivers.bus import LocalBus
from drivers.wire import Keys, RobotFlags
from twin.cli import main
from twin.live import LiveConfig, TwinLoop
from twin.observe import TickReport
from twin.recording.writer import SessionRecorder


def one_line_error(capsys, argv: list[str], *expected: str) -> str:
    """Runs the command; it must exit 2 with one line on stderr naming ``expected`` and no traceback."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


def test_replay_refuses_a_missing_empty_foreign_or_truncated_file_in_one_line(capsys, tmp_path):
    from mcap.writer import Writer

    one_line_error(capsys, ["replay", str(tmp_path / "gone.mcap")], "gone.mcap", "no such file")
    (tmp_path / "empty.mcap").write_bytes(b"")
    one_line_error(capsys, ["replay", str(tmp_path / "empty.mcap")], "empty.mcap", "empty")
    (tmp_path / "notes.mcap").write_text("not a recording")
    one_line_error(capsys, ["replay", str(tmp_path / "notes.mcap")], "notes.mcap", "not an MCAP file")
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="ros2", library="rosbag2")
    w.finish()
    (tmp_path / "ros.mcap").write_bytes(buf.getvalue())
    one_line_error(capsys, ["replay", str(tmp_path / "ros.mcap")], "ros.mcap", "another program", "'ros2'")
    with SessionRecorder(tmp_path / "good.mcap", "shadow") as r:
        r.record_json("x", {"a": 1}, 1)
    data = (tmp_path / "good.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:20])  # cut inside the header record
    one_line_error(capsys, ["replay", str(tmp_path / "cut.mcap")], "cut.mcap", "cut short")


def test_replay_refuses_a_recording_of_another_wire_version_in_one_line(capsys, tmp_path):
    from mcap.writer import Writer

    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="pcnl-twin", library="pcnl-twin 0.0.1")
    w.add_metadata("pcnl-twin", {"format": "pcnl-twin-session", "format_version": "1", "wire_version": "1"})
    w.finish()
    (tmp_path / "old.mcap").write_bytes(buf.getvalue())
    one_line_error(capsys, ["replay", str(tmp_path / "old.mcap")], "old.mcap", "wire format 1", "wire format 2")


def test_replay_refuses_a_session_without_the_loop_settings_in_one_line(capsys, tmp_path):
    with SessionRecorder(tmp_path / "bare.mcap", "shadow") as r:
        r.record_json("x", {"a": 1}, 1)
    one_line_error(capsys, ["replay", str(tmp_path / "bare.mcap")], "bare.mcap", "live_config")


def test_record_refuses_bad_arguments_in_one_line(capsys, tmp_path):
    one_line_error(capsys, ["record", "--out", str(tmp_path / "x.mcap")], "--connect")
    one_line_error(
        capsys,
        ["record", "--connect", "tcp/10.1.2.3:7447", "--out", str(tmp_path / "x.mcap"), "--duration-s", "1"],
        "use tls/10.1.2.3:7447",
    )
    (tmp_path / "exists.mcap").write_bytes(b"x")
    one_line_error(
        capsys,
        ["record", "--connect", "tcp/127.0.0.1:9", "--out", str(tmp_path / "exists.mcap")],
        "exists.mcap",
        "already exists",
    )


def test_the_twin_node_refuses_a_sessions_folder_it_cannot_write_before_it_runs(capsys, tmp_path, monkeypatch):
    from drivers.auth import write_key_file

    write_key_file(tmp_path / "k")
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    argv = [
        "twin-node",
        "--key-file",
        str(tmp_path / "k"),
        "--no-haptics",
        "--duration-s",
        "0.1",
        "--sessions-dir",
        str(blocker / "sessions"),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "twin-node:" in err and "afile" in err and "Traceback" not in err, err


# ------------------------------------------------------------------ the tick observers of the live loop


def observed_loop(scene, gate, world, observer_thread: bool) -> TwinLoop:
    """A live loop on its own LocalBus (close its observers, then its bus)."""
    return TwinLoop(
        LocalBus(),
        scene,
        LiveConfig(go_home=False),
        key=AuthKey.generate(),
        keys=Keys("obs"),
        gate=gate,
        world=world,
        observer_thread=observer_thread,
    )


@pytest.fixture(params=[False, True], ids=["on-the-loop-thread", "on-the-observers-thread"])
def loop(request, default_scene, safety_gate, world):
    lp = observed_loop(default_scene, safety_gate, world, request.param)
    yield lp
    lp.close_observers()
    lp.bus.close()


def test_every_tick_ends_with_a_report_to_each_observer(loop):
    seen: list[TickReport] = []
    loop.add_tick_observer(seen.append)
    for i in range(3):
        loop.tick(1_000_000_000 + i * 2_000_000)
    assert loop.drain_observers()
    assert [r.now_ns for r in seen] == [1_000_000_000 + i * 2_000_000 for i in range(3)]
    r = seen[-1]
    assert r.mode == "shadow" and r.stage == "WAITING" and r.blocked_code == "NO_ROBOT_STATE" and not r.approved
    assert r.q_rad is None and r.tip_m is None and r.gate is None and r.t_s == pytest.approx(1.004)


def test_an_observer_that_raises_is_counted_and_reported_and_never_stops_the_loop(loop):
    from drivers.wire import Decoder, Event

    events = []
    dec = Decoder(Event, loop.telemetry_encoder._key)
    loop.bus.subscribe(loop.keys.twin_event, lambda b: events.append(dec.decode(b).message))
    after: list[int] = []

    def broken(report: TickReport) -> None:
        raise RuntimeError("observer bug")

    loop.add_tick_observer(broken)
    loop.add_tick_observer(lambda r: after.append(r.now_ns))
    for i in range(5):
        loop.tick(1_000_000_000 + i * 2_000_000)  # five ticks in 10 ms: one report (rate-limited to 1 s)
    assert loop.drain_observers()
    loop.bus.flush()
    assert loop.observer_errors == 5 and len(after) == 5  # the next observer still ran every tick
    reports = [e for e in events if e.kind == "OBSERVER_FAILED"]
    assert len(reports) == 1 and "observer bug" in reports[0].text
    assert loop.stats()["observer_errors"] == 5


def test_the_report_mirrors_the_measured_arm_and_the_gate(loop, default_scene):
    import time

    import numpy as np

    from drivers.falcon.mapping import DEFAULT_MAPPING
    from drivers.wire import Encoder, FalconState, RobotState

    seen: list[TickReport] = []
    loop.add_tick_observer(seen.append)
    key = loop.approval_encoder._key
    q = tuple(float(v) for v in default_scene.home_q)
    tip = default_scene.robot().tip(default_scene.home_q)
    target = tuple(float(v) for v in tip + np.array([0.0, 0.0, 0.002]))
    ready = int(RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED | RobotFlags.ARMED)
    loop.bus.publish(
        loop.keys.robot_state, Encoder("meca500-driver", key).encode(RobotState(0.0, q, (0.0,) * 6, ready))
    )
    msg = FalconState(tuple(DEFAULT_MAPPING.to_device(target)), target, (0.0,) * 3, 0, 0, 0, 7)
    loop.bus.publish(loop.keys.falcon_state, Encoder("falcon-driver", key).encode(msg))
    loop.tick(time.monotonic_ns())
    assert loop.drain_observers()
    r = seen[-1]
    assert r.blocked_code is None and r.approved and r.stage == "VERTICAL"
    assert r.q_rad == q and np.allclose(r.tip_m, tip, atol=1e-9) and r.tip_target_m == target
    assert r.gate is not None and r.gate.ok and r.rcm_m is None


def test_a_deferred_observer_keeps_each_tick_unbuilt_and_its_build_makes_the_tick_report_later(loop):
    built = []
    build_report = loop._report
    loop._report = lambda *tick: built.append(tick[0]) or build_report(*tick)  # counts the reports built
    kept: list = []
    loop.add_deferred_tick_observer(lambda build, tick: kept.append((build, tick)))
    for i in range(3):
        loop.tick(1_000_000_000 + i * 2_000_000)
    assert loop.drain_observers()
    assert built == []  # the loop's thread only handed the ticks over
    seen: list[TickReport] = []
    loop.add_tick_observer(seen.append)
    loop.tick(1_006_000_000)
    assert loop.drain_observers()
    later = [build(*tick) for build, tick in kept]
    assert [r.now_ns for r in later] == [1_000_000_000 + i * 2_000_000 for i in range(4)]
    assert later[-1] == seen[-1] and later[0].blocked_code == "NO_ROBOT_STATE"  # the same report, built later


def test_a_deferred_observer_that_raises_is_counted_and_the_tick_goes_on(loop):
    def broken(build, tick) -> None:
        raise RuntimeError("a recorder's bug")

    loop.add_deferred_tick_observer(broken)
    for i in range(3):
        result = loop.tick(1_000_000_000 + i * 2_000_000)
    assert result is not None and loop.observer_errors == 3


def test_the_observers_thread_keeps_tick_order_never_blocks_the_ticker_and_counts_what_it_had_to_drop():
    import threading

    from twin.live import _ObserverThread

    started, release, seen = threading.Event(), threading.Event(), []

    def deliver(tick):
        started.set()
        release.wait(5.0)  # a stuck observer
        seen.append(tick[0])

    ot = _ObserverThread(deliver, capacity=3)
    try:
        ot.put((0,))
        assert started.wait(5.0)
        for i in range(1, 10):
            ot.put((i,))  # returns at once although nothing is being delivered
        assert not ot.drain(0.05)
        # the first tick is with the stuck observer; three wait; the six that found the queue full are counted
        assert ot.dropped == 6
        release.set()
        assert ot.drain(5.0)
        assert seen == [0, 1, 2, 3] and ot.delivered == 4
    finally:
        release.set()
        ot.close(5.0)


def test_ticks_the_observers_fell_behind_on_are_reported_once_a_second(default_scene, safety_gate, world):
    from drivers.wire import Decoder, Event

    loop = observed_loop(default_scene, safety_gate, world, observer_thread=True)
    bus = loop.bus
    events = []
    dec = Decoder(Event, loop.telemetry_encoder._key)
    bus.subscribe(loop.keys.twin_event, lambda b: events.append(dec.decode(b).message))
    loop.add_tick_observer(lambda r: None)
    try:
        loop.tick(1_000_000_000)
        loop._observer_thread.dropped = 7  # as if the observers had fallen that far behind
        for i in range(1, 4):
            loop.tick(1_000_000_000 + i * 2_000_000)
        bus.flush()
        behind = [e for e in events if e.kind == "OBSERVER_BEHIND"]
        assert len(behind) == 1 and "7 ticks" in behind[0].text
        assert loop.stats()["observer_dropped"] == 7
    finally:
        loop.close_observers()
        bus.close()


def test_the_observers_thread_outlives_a_delivery_that_raises():
    from twin.live import _ObserverThread

    seen = []

    def deliver(tick):
        if tick[0] == 1:
            raise RuntimeError("the event bus is closed")
        seen.append(tick[0])

    ot = _ObserverThread(deliver)
    try:
        for i in range(3):
            ot.put((i,))
        assert ot.drain(5.0)
        assert seen == [0, 2] and ot.failures == 1 and ot.delivered == 3
    finally:
        ot.close(5.0)
