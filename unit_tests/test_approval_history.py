"""The twin's recent approvals by seq (twin.approvals): what the divergence check measures the arm against."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from twin.approvals import ApprovalHistory


@given(capacity=st.integers(1, 40), n=st.integers(0, 120), probe=st.integers(-5, 130))
def test_an_approval_is_found_while_among_the_last_capacity_and_never_another_ones_joints(capacity, n, probe):
    h = ApprovalHistory(capacity)
    for seq in range(1, n + 1):
        h.add(seq, np.full(6, float(seq)), t_ns=seq * 1000)
    got = h.get(probe, not_before_ns=0)
    if 1 <= probe <= n and probe > n - capacity:
        assert got is not None and np.all(got == float(probe))
    else:
        assert got is None


def test_an_approval_made_before_the_age_bound_is_not_found():
    h = ApprovalHistory(8)
    h.add(1, np.zeros(6), t_ns=1_000)
    h.add(2, np.ones(6), t_ns=2_000)
    assert h.get(1, not_before_ns=1_500) is None
    assert h.get(2, not_before_ns=1_500) is not None


def test_a_cleared_history_holds_nothing_and_a_capacity_below_one_is_refused():
    h = ApprovalHistory(4)
    h.add(3, np.ones(6), t_ns=0)
    h.clear()
    assert h.get(3, not_before_ns=0) is None
    with pytest.raises(ValueError, match="capacity must be at least 1"):
        ApprovalHistory(0)


def test_the_returned_joints_are_a_copy():
    h = ApprovalHistory(4)
    h.add(1, np.zeros(6), t_ns=0)
    h.get(1, 0)[0] = 9.0
    assert h.get(1, 0)[0] == 0.0
