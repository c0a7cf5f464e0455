"""The mock Meca500's motion record: a fixed ring that keeps exactly what a bounded deque of ticks would."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.meca500.mock.motion import MotionRecord, record_ticks


@settings(max_examples=80, deadline=None)
@given(
    capacity=st.integers(1, 40),
    steps=st.lists(st.floats(0.0005, 0.01), min_size=0, max_size=120),
    since_frac=st.floats(-0.1, 1.1),
)
def test_the_record_keeps_the_newest_ticks_in_order_and_answers_any_since_as_a_bounded_deque_would(
    capacity, steps, since_frac
):
    record, want = MotionRecord(capacity), deque(maxlen=capacity)
    t = 100.0
    for i, dt in enumerate(steps):
        t += dt
        q = [t + 0.1 * j for j in range(6)]
        qd = [-float(i) - j for j in range(6)]
        record.append(t, q, qd)
        want.append((t, tuple(q), tuple(qd)))
    assert len(record) == len(want)
    since = 100.0 + since_frac * (t - 100.0)
    assert record_ticks(record.rows_since(since)) == [r for r in want if r[0] >= since]
    assert record_ticks(record.rows_since(-np.inf)) == list(want)


def test_a_record_without_room_is_refused():
    with pytest.raises(ValueError, match="capacity"):
        MotionRecord(0)
