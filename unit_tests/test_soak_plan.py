"""The soak's warm-up: every soak fault once, in an order set by the seed, before the memory baseline."""

from __future__ import annotations

import random

from hypothesis import given
from hypothesis import strategies as st

from twin.soak import SOAK_FAULTS, warmup_round


@given(seed=st.integers(0, 2**32))
def test_the_warm_up_injects_every_soak_fault_exactly_once(seed):
    order = warmup_round(random.Random(seed))
    assert sorted(order) == sorted(SOAK_FAULTS) and len(set(order)) == len(SOAK_FAULTS)


def test_the_warm_up_order_is_the_seeds():
    assert warmup_round(random.Random(7)) == warmup_round(random.Random(7))
    assert len({tuple(warmup_round(random.Random(s))) for s in range(5)}) > 1


def test_the_soak_leaves_out_the_faults_that_kill_a_node_it_judges():
    assert not {"kill -9 twin", "kill -9 meca500 driver"} & set(SOAK_FAULTS)
