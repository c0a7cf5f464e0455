"""The fault matrix's tracking error under a flood: the tip against the grip it was given, by the senders' stamps."""

from __future__ import annotations

import math
import random

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.falcon.node import CIRCLE_PERIOD_S, CIRCLE_RADIUS_M
from twin.faults import tracking_error_p95


class _PointRobot:
    """A stand-in for the chain: its "joints" are the tip's position."""

    @staticmethod
    def tip_xyz(q) -> tuple[float, float, float]:
        return (float(q[0]), float(q[1]), float(q[2]))


def _grip(t_s: float) -> tuple[float, float, float]:
    w = 2 * math.pi / CIRCLE_PERIOD_S
    return (CIRCLE_RADIUS_M * math.sin(w * t_s), CIRCLE_RADIUS_M * (1 - math.cos(w * t_s)), 0.125)


def _grips(t0_s: float, t1_s: float, hz: float = 1000.0) -> list[tuple[int, tuple]]:
    return [(int(t * 1e9), _grip(t)) for t in np.arange(t0_s, t1_s, 1.0 / hz)]


SPEED_M_S = 2 * math.pi * CIRCLE_RADIUS_M / CIRCLE_PERIOD_S


@settings(max_examples=30, deadline=None)
@given(lag_s=st.floats(0.0, 0.08), t0_s=st.floats(0.0, 100.0))
def test_an_arm_lagging_the_grip_has_an_error_of_its_lag_beyond_the_normal_one(lag_s, t0_s):
    states = [(int((t + lag_s) * 1e9), _grip(t)) for t in np.arange(t0_s, t0_s + 2.0, 0.01)]
    err = tracking_error_p95(_PointRobot(), _grips(t0_s - 0.5, t0_s + 2.0), states)
    # the arm is |lag - 40 ms| of the circle away from the grip it is paired with (to one 1 ms grip sample)
    assert err <= SPEED_M_S * (abs(lag_s - 0.04) + 0.0011)
    assert err >= SPEED_M_S * (abs(lag_s - 0.04) - 0.0011) * 0.99


def test_an_arm_held_still_while_the_grip_circles_has_a_tracking_error_of_the_circle():
    held = _grip(0.0)
    states = [(int(t * 1e9), held) for t in np.arange(0.0, 2.0, 0.01)]
    err = tracking_error_p95(_PointRobot(), _grips(-0.5, 2.0), states)
    # two fifths of a turn away from where it stopped: the chord of 144 degrees
    assert err > 1.5 * CIRCLE_RADIUS_M


def test_the_pairing_is_by_the_senders_stamps_not_by_the_order_they_were_received_in():
    states = [(int((t + 0.04) * 1e9), _grip(t)) for t in np.arange(0.0, 2.0, 0.01)]
    grips = _grips(-0.5, 2.0)
    shuffled = grips[:]
    random.Random(1).shuffle(shuffled)
    assert tracking_error_p95(_PointRobot(), shuffled, states) == tracking_error_p95(_PointRobot(), grips, states)


def test_no_records_or_no_grip_old_enough_gives_no_number():
    assert math.isnan(tracking_error_p95(_PointRobot(), [], [(0, (0.0, 0.0, 0.0))]))
    assert math.isnan(tracking_error_p95(_PointRobot(), _grips(0.0, 1.0), []))
    assert math.isnan(tracking_error_p95(_PointRobot(), _grips(1.0, 2.0), [(int(1.0e9), (0.0, 0.0, 0.0))]))
