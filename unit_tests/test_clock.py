"""The time base of record stamps (drivers/clock.py) as the guards see it: machines with unrelated
monotonic clocks but synchronised wall clocks, mixed time bases, skew, wall-clock steps, the test hook.

Every clock here is injected: a "machine" is a pair of functions (its CLOCK_MONOTONIC and its
CLOCK_REALTIME) of one simulated true time, so nothing depends on this machine's clocks.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import clock, wire
from drivers.auth import AuthKey
from drivers.clock import Clock, ClockConfigError, TimeBase
from drivers.guard import Binding, InputStream, StreamGuard

MS = 1_000_000
S = 1_000_000_000
KEY = AuthKey.generate()
EPOCH_NS = 1_765_000_000 * S  # the lab's synchronised wall clock at true time 0 (December 2025)


class Machine:
    """One machine's clocks as functions of a shared true time ``world[0]`` (ns)."""

    def __init__(self, world: list[int], monotonic_origin_ns: int, wall_error_ns: int = 0) -> None:
        self.world = world
        self.monotonic_origin_ns = monotonic_origin_ns  # monotonic = true time + origin (boot time differs)
        self.wall_error_ns = wall_error_ns  # the wall clock's synchronisation error
        self.wall_step_ns = 0  # a step of the wall clock (date -s, a leap second...)

    def monotonic_ns(self) -> int:
        return self.world[0] + self.monotonic_origin_ns

    def realtime_ns(self) -> int:
        return EPOCH_NS + self.world[0] + self.wall_error_ns + self.wall_step_ns

    def clock(self, base: str) -> Clock:
        return Clock(base, monotonic_ns=self.monotonic_ns, realtime_ns=self.realtime_ns)


def send(c: Clock, enc_session: int = 7, seq: int = 1) -> wire.Record:
    """A record stamped by clock ``c`` (as an Encoder of that process stamps it), decoded."""
    payload = wire.encode(
        wire.FalconForce((0.0, 0.0, 0.0)), KEY, 11, enc_session, seq, c.stamp_ns(), time_base=c.time_base
    )
    return wire.decode(payload, KEY)


def guard_of(c: Clock, max_age_s: float = 0.030) -> StreamGuard:
    return StreamGuard("x", binding=Binding.ANY, max_age_s=max_age_s, time_base=c.time_base)


@pytest.fixture(autouse=True)
def _monotonic_process(monkeypatch):
    monkeypatch.delenv(clock.TEST_OFFSET_ENV, raising=False)
    yield
    monkeypatch.delenv(clock.TEST_OFFSET_ENV, raising=False)
    clock.set_time_base(TimeBase.MONOTONIC)


# ----------------------------------------------------------------------------- two machines


def test_two_machines_with_unrelated_monotonic_clocks_accept_each_others_records_only_in_the_synced_base():
    world = [1000 * S]
    falcon_pc = Machine(world, monotonic_origin_ns=3 * 3600 * S)  # booted 3 h before true time 0
    twin_pc = Machine(world, monotonic_origin_ns=17 * 24 * 3600 * S)  # booted 17 days before
    latency_ns = 300_000  # 0.3 ms on the wire

    for base, expect_forward, expect_back in (
        ("synced", "ok", "ok"),
        ("monotonic", "stale", "from_future"),  # the twin's monotonic clock is 17 days "later"
    ):
        a, b = falcon_pc.clock(base), twin_pc.clock(base)
        ga, gb = guard_of(a), guard_of(b)
        to_twin = send(a, seq=1)
        to_falcon = send(b, seq=1)
        world[0] += latency_ns
        assert gb.check(to_twin, b.stamp_ns()).reason == expect_forward, base
        assert ga.check(to_falcon, a.stamp_ns()).reason == expect_back, base
        world[0] += S


def test_a_record_stamped_in_another_time_base_is_refused_with_what_to_configure():
    world = [5 * S]
    m = Machine(world, monotonic_origin_ns=0)
    for sender_base, receiver_base in (("monotonic", "synced"), ("synced", "monotonic")):
        receiver = m.clock(receiver_base)
        v = guard_of(receiver).check(send(m.clock(sender_base)), receiver.stamp_ns())
        assert not v.ok and v.reason == "time_base"
        assert f"stamped in the {sender_base} time base" in v.text and f"in the {receiver_base} time base" in v.text
        assert "--time-base" in v.text and "synced" in v.text


def test_an_input_stream_never_drops_a_record_of_another_time_base_as_old_before_the_guard_says_why():
    """A followed synced stream; then records of a node restarted in the monotonic base (their stamps
    look days old here): they reach the guard, which refuses them for their time base."""
    world = [100 * S]
    m = Machine(world, monotonic_origin_ns=0)
    synced, mono = m.clock("synced"), m.clock("monotonic")
    guard = StreamGuard("Falcon state", binding=Binding.FOLLOW, rebind_after_s=0.03, time_base=TimeBase.SYNCED)
    inp = InputStream(wire.FalconForce, KEY, guard, rate_hz=2000.0, burst=16, max_age_s=0.03)
    enc = wire.encode(wire.FalconForce((0.0, 0.0, 0.0)), KEY, 11, 1, 1, synced.stamp_ns(), time_base=TimeBase.SYNCED)
    rec, _ = inp.take([enc], synced.stamp_ns())
    assert rec is not None and guard.bound_stream == (11, 1)
    world[0] += S  # the followed session went silent
    restarted = wire.encode(
        wire.FalconForce((0.0, 0.0, 0.0)), KEY, 11, 2, 1, mono.stamp_ns(), time_base=TimeBase.MONOTONIC
    )
    rec, _ = inp.take([restarted], synced.stamp_ns())
    assert rec is None and guard.rejected == {"time_base": 1} and inp.old_dropped == 0
    # a record of the right base that is too old is still dropped unverified
    old = wire.encode(
        wire.FalconForce((0.0, 0.0, 0.0)), KEY, 11, 1, 2, synced.stamp_ns() - S, time_base=TimeBase.SYNCED
    )
    assert inp.take([old], synced.stamp_ns())[0] is None and inp.old_dropped == 1


# ----------------------------------------------------------------------------- skew


def test_skew_beyond_the_tolerance_between_synced_machines_is_refused_and_the_sentence_names_the_offset():
    world = [50 * S]
    ahead = Machine(world, monotonic_origin_ns=11 * S, wall_error_ns=20 * MS)  # its wall clock 20 ms fast
    exact = Machine(world, monotonic_origin_ns=999 * S)
    behind = Machine(world, monotonic_origin_ns=5 * S, wall_error_ns=-50 * MS)  # 50 ms slow
    c_ahead, c_exact, c_behind = ahead.clock("synced"), exact.clock("synced"), behind.clock("synced")
    g = StreamGuard("approval", binding=Binding.ANY, future_tolerance_s=0.005, max_age_s=0.030)

    clock.set_time_base("synced")  # the guard judges in the process's base when not told
    v = g.check(send(c_ahead, seq=1), c_exact.stamp_ns())
    assert v.reason == "from_future"
    assert "20.0 ms in the future" in v.text and "synced time base" in v.text and "at least 15.0 ms ahead" in v.text
    v = g.check(send(c_behind, enc_session=8), c_exact.stamp_ns())
    assert v.reason == "stale" and "50.0 ms old" in v.text and "up to 50.0 ms behind" in v.text
    small = Machine(world, monotonic_origin_ns=0, wall_error_ns=2 * MS).clock("synced")  # 2 ms: within both limits
    assert g.check(send(small, enc_session=9), c_exact.stamp_ns()).ok


def test_the_monotonic_base_sentences_do_not_talk_of_clock_synchronisation():
    g = StreamGuard("x", binding=Binding.ANY, future_tolerance_s=0.005, time_base=TimeBase.MONOTONIC)
    rec = wire.Record(wire.FalconForce.SCHEMA_ID, 1, 11, 1, 1, 1010 * MS, wire.FalconForce((0.0, 0.0, 0.0)))
    v = g.check(rec, 1000 * MS)
    assert v.reason == "from_future" and "monotonic" in v.text and "synchronisation" not in v.text


# ----------------------------------------------------------------------------- wall-clock steps


@settings(max_examples=300, deadline=None)
@given(
    age_ms=st.integers(-100, 20_000),
    step_ms=st.integers(-3_600_000, 3_600_000),
)
def test_a_wall_clock_step_on_the_receiver_never_changes_a_verdict(age_ms, step_ms):
    """A record stamped ``age_ms`` before the receiver's now (negative: in the future) gets the same
    verdict whether or not the receiver's wall clock was stepped by ``step_ms`` since it started."""
    world = [7 * S]
    sender = Machine(world, monotonic_origin_ns=123 * S).clock("synced")
    receiver_machine = Machine(world, monotonic_origin_ns=456 * S)
    receiver = receiver_machine.clock("synced")
    world[0] += 30 * S
    rec = wire.Record(
        wire.FalconForce.SCHEMA_ID, 1, 11, 1, 1, sender.stamp_ns() - age_ms * MS, wire.FalconForce((0.0,) * 3)
    )
    rec = wire.Record(rec.schema_id, 1, 11, 1, 1, rec.t_mono_ns, rec.message, int(wire.RecordFlags.SYNCED_TIME))
    before = guard_of(receiver, max_age_s=0.030).check(rec, receiver.stamp_ns())
    receiver_machine.wall_step_ns = step_ms * MS
    after = guard_of(receiver, max_age_s=0.030).check(rec, receiver.stamp_ns())
    assert (before.ok, before.reason) == (after.ok, after.reason)
    assert receiver.wall_step_ns() == step_ms * MS


def test_an_old_record_stays_refused_after_the_receivers_wall_clock_is_stepped_back_and_the_step_is_named():
    world = [0]
    sender = Machine(world, monotonic_origin_ns=1 * S).clock("synced")
    receiver_machine = Machine(world, monotonic_origin_ns=2 * S)
    receiver = receiver_machine.clock("synced")
    old = send(sender)  # captured now, replayed 10 s later
    world[0] += 10 * S
    receiver_machine.wall_step_ns = -10 * S  # the wall clock goes back exactly to when it was made
    assert abs(receiver_machine.realtime_ns() - old.t_mono_ns) < MS  # a wall-clock receiver would take it as fresh
    clock_before = clock.process_clock()
    try:
        clock._clock = receiver  # the process's clock is this receiver's (for the step clause)
        v = guard_of(receiver).check(old, receiver.stamp_ns())
    finally:
        clock._clock = clock_before
    assert v.reason == "stale" and "10000.0 ms old" in v.text
    assert "stepped -10000.0 ms since it started" in v.text and "restart it" in v.text


# ----------------------------------------------------------------------------- the process's clock


def test_the_process_clock_stamps_records_in_its_time_base_and_encoders_say_which():
    enc = wire.Encoder("x", KEY)
    rec = wire.decode(enc.encode(wire.FalconForce((0.0, 0.0, 0.0))), KEY)
    assert rec.time_base is TimeBase.MONOTONIC and not rec.flags & wire.RecordFlags.SYNCED_TIME
    clock.set_time_base("synced")
    assert clock.time_base() is TimeBase.SYNCED
    rec = wire.decode(enc.encode(wire.FalconForce((0.0, 0.0, 0.0))), KEY)
    assert rec.time_base is TimeBase.SYNCED and rec.flags & wire.RecordFlags.SYNCED_TIME
    h = wire.peek_header(enc.encode(wire.FalconForce((0.0, 0.0, 0.0))))
    assert h is not None and wire.time_base_of(h.flags) is TimeBase.SYNCED
    # the synced stamp is the wall clock (read at set_time_base, carried by the monotonic clock)
    import time

    assert abs(rec.t_mono_ns - time.time_ns()) < 60 * S
    a, b = clock.stamp_ns(), clock.stamp_ns()
    assert b >= a


def test_an_unknown_time_base_is_refused_with_the_choices():
    with pytest.raises(ClockConfigError, match="monotonic or synced"):
        clock.set_time_base("ptp")
    assert clock.parse_time_base(" Synced ") is TimeBase.SYNCED


def test_the_test_hook_shifts_only_this_processs_monotonic_clock_and_only_when_set(monkeypatch):
    import time

    assert clock.hook_offset_ns() == 0
    monkeypatch.setenv(clock.TEST_OFFSET_ENV, "not a number")
    with pytest.raises(ClockConfigError, match="test-only hook"):
        clock.set_time_base("monotonic")
    monkeypatch.setenv(clock.TEST_OFFSET_ENV, "inf")
    with pytest.raises(ClockConfigError):
        clock.hook_offset_ns()
    monkeypatch.setenv(clock.TEST_OFFSET_ENV, "5000")
    assert clock.hook_offset_ns() == 5000 * S
    clock.set_time_base("monotonic")
    assert clock.stamp_ns() - time.monotonic_ns() > 4000 * S  # shifted: another machine's monotonic clock
    clock.set_time_base("synced")
    assert abs(clock.stamp_ns() - time.time_ns()) < 60 * S  # the synced base does not see the shift
    monkeypatch.delenv(clock.TEST_OFFSET_ENV)
    clock.set_time_base("monotonic")
    assert abs(clock.stamp_ns() - time.monotonic_ns()) < 60 * S


# ----------------------------------------------------------------------------- seeing the skew


def test_the_clock_watch_bounds_each_peers_offset_and_says_what_to_do_beyond_the_tolerance():
    from twin.lab.probe import ClockWatch

    world = [10 * S]
    here = Machine(world, monotonic_origin_ns=0)
    falcon_pc = Machine(world, monotonic_origin_ns=77 * S, wall_error_ns=-12 * MS)  # 12 ms slow
    robot_pc = Machine(world, monotonic_origin_ns=5 * S, wall_error_ns=1 * MS // 10)  # 0.1 ms fast
    c_here = here.clock("synced")
    clock.set_time_base("synced")
    watch = ClockWatch(KEY, clock_ns=c_here.stamp_ns)
    falcon = wire.Encoder("falcon-driver", KEY)
    robot = wire.Encoder("meca500-driver", KEY)
    c_falcon, c_robot = falcon_pc.clock("synced"), robot_pc.clock("synced")
    for i in range(20):
        f = falcon.encode(wire.FalconForce((0.0, 0.0, 0.0)), c_falcon.stamp_ns())
        r = robot.encode(wire.FalconForce((0.0, 0.0, 0.0)), c_robot.stamp_ns())
        world[0] += 200_000 + (i % 3) * 100_000  # 0.2-0.4 ms on the wire
        watch.on_payload(f)
        watch.on_payload(r)
        world[0] += MS
    monotonic_stamped = wire.encode(wire.FalconForce((0.0,) * 3), KEY, 1, 1, 1, 5, time_base=TimeBase.MONOTONIC)
    watch.on_payload(monotonic_stamped)
    assert watch.other_base == 1
    by_name = {o.sender: o for o in watch.offsets(round_trip_s=0.0008)}
    assert set(by_name) == {"falcon-driver", "meca500-driver"}
    f_off, r_off = by_name["falcon-driver"], by_name["meca500-driver"]
    assert f_off.records == 20 and abs(f_off.min_delay_s - 0.0122) < 1e-9
    lower, upper = f_off.bounds_s
    assert lower is not None and lower <= 0.012 <= upper  # ours - theirs = +12 ms is inside the bounds
    assert not f_off.within() and "chronyc tracking" in f_off.advice() and "beyond the 5.0 ms" in f_off.advice()
    assert r_off.within() and "within the 5.0 ms" in r_off.advice()
    assert "measure the round trip" in watch.offsets()[0].advice()


# ----------------------------------------------------------------------------- recordings


def test_a_session_recorded_in_the_synced_time_base_replays_in_a_monotonic_process(
    tmp_path, default_scene, safety_gate, world
):
    from twin.recording.reader import open_recording
    from twin.recording.replay import replay_recording
    from unit_tests.test_recording_replay import Session, grip_path

    clock.set_time_base("synced")  # the twin node of a lab across machines
    s = Session(tmp_path, default_scene, safety_gate, world)
    s.run(grip_path(default_scene, 300))
    assert s.close().error is None and s.moves > 100
    clock.set_time_base("monotonic")  # the trainer's machine that replays it
    rec = open_recording(s.recorder.path)
    assert rec.info["time_base"] == "synced"
    result = replay_recording(rec)
    assert result.mismatch is None, result.mismatch.sentence()
    assert result.ticks == 300 and result.approvals > 100
    assert clock.time_base() is TimeBase.MONOTONIC  # the replay gave the process its base back
