"""StreamGuard: sender, stamp, order, replay and session rules, as properties and as cases."""

from __future__ import annotations

import itertools

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.guard import Binding, StreamGuard
from drivers.throttle import Throttle
from drivers.wire import FalconForce, Record

MS = 1_000_000
A, B = 11, 22  # sender ids
MSG = FalconForce((0.0, 0.0, 0.0))


def rec(sender=A, session=1, seq=1, t_ns=1000 * MS) -> Record:
    return Record(FalconForce.SCHEMA_ID, 1, sender, session, seq, t_ns, MSG)


def test_a_record_from_the_future_beyond_the_tolerance_is_refused():
    g = StreamGuard("x", future_tolerance_s=0.005)
    assert g.check(rec(t_ns=1004 * MS), 1000 * MS).ok
    v = g.check(rec(seq=2, t_ns=1010 * MS), 1000 * MS)
    assert not v.ok and v.reason == "from_future" and "future" in v.text


def test_only_the_allowed_senders_are_accepted():
    g = StreamGuard("x", senders=frozenset({A}))
    assert g.check(rec(sender=B), 1000 * MS).reason == "wrong_sender"
    assert g.check(rec(sender=A), 1000 * MS).ok


def test_a_record_older_than_max_age_is_refused():
    g = StreamGuard("x", max_age_s=1.0)
    assert g.check(rec(t_ns=0), 1001 * MS).reason == "stale"


@settings(max_examples=200)
@given(st.lists(st.tuples(st.integers(1, 30), st.integers(0, 50)), min_size=1, max_size=60))
def test_accepted_records_of_a_session_are_strictly_increasing_in_seq_and_never_go_back_in_time(script):
    g = StreamGuard("x", binding=Binding.ANY)
    accepted = []
    for seq, t in script:
        if g.check(rec(seq=seq, t_ns=t * MS), 100 * MS).ok:
            accepted.append((seq, t))
    assert all(a[0] < b[0] and a[1] <= b[1] for a, b in itertools.pairwise(accepted))
    assert len(accepted) + g.rejected_total == len(script)


def test_follow_binding_refuses_another_session_while_the_followed_one_is_live_then_takes_it_over():
    g = StreamGuard("x", binding=Binding.FOLLOW, rebind_after_s=0.02)
    assert g.check(rec(session=1, seq=5), 1000 * MS).ok
    assert g.check(rec(session=2, seq=1, t_ns=1010 * MS), 1010 * MS).reason == "foreign_session"
    v = g.check(rec(session=2, seq=2, t_ns=1030 * MS), 1030 * MS)
    assert v.ok and v.rebound and g.bound_stream == (A, 2)
    assert g.check(rec(session=1, seq=6, t_ns=1031 * MS), 1031 * MS).reason == "foreign_session"


def test_a_guard_following_one_identity_refuses_every_other_and_takes_its_restarted_session_after_the_quiet():
    from drivers.wire import sender_id_for

    g = StreamGuard.following("x", "twin-node", rebind_after_s=0.02)
    twin, other = sender_id_for("twin-node"), sender_id_for("falcon-driver")
    assert g.check(rec(sender=other), 1000 * MS).reason == "wrong_sender"
    assert g.check(rec(sender=twin, session=1, seq=5), 1000 * MS).ok
    assert g.check(rec(sender=twin, session=2, seq=1, t_ns=1010 * MS), 1010 * MS).reason == "foreign_session"
    assert g.check(rec(sender=twin, session=2, seq=2, t_ns=1030 * MS), 1030 * MS).rebound


def test_explicit_binding_accepts_nothing_until_armed_and_then_only_the_first_session():
    g = StreamGuard("x", binding=Binding.EXPLICIT)
    assert g.check(rec(session=1), 1000 * MS).reason == "not_armed"
    g.arm()
    assert g.check(rec(session=2, seq=10**6), 1000 * MS).ok  # a huge counter locks nothing out: sessions are separate
    assert g.check(rec(session=1, seq=2), 1000 * MS).reason == "foreign_session"
    g.disarm()
    g.arm()
    assert g.check(rec(session=1, seq=3), 1000 * MS).ok  # re-armed: a new binding


def test_replay_is_refused_for_every_remembered_session():
    g = StreamGuard("x", binding=Binding.ANY)
    for session in range(1, 10):
        assert g.check(rec(session=session, seq=1), 1000 * MS).ok
    for session in range(1, 10):
        assert g.check(rec(session=session, seq=1), 1000 * MS).reason == "replayed"


def test_a_throttle_lets_one_report_through_per_interval_and_counts_the_rest():
    t = Throttle(0.2)
    reports = [t.report(i * 0.001) for i in range(1000)]  # 1000 occurrences in 1 s
    sent = [r for r in reports if r is not None]
    assert len(sent) == 5 and sum(sent) + (t.pending(10.0) or 0) == 1000 and t.total == 1000
