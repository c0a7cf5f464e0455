"""Shared helpers for the Falcon unit tests: a manual clock and a mock with firmware loaded."""

from __future__ import annotations

import numpy as np

from drivers.falcon import firmware as fw
from drivers.falcon import grips
from drivers.falcon import mock as fm
from drivers.falcon.device import DeviceConfig, FalconDevice

#: loader settings that keep failing paths short against the instant mock
FAST_LOADER = fw.LoaderConfig(
    handshake_tries=5,
    handshake_timeout_s=0.003,
    autobaud_timeout_s=0.02,
    echo_timeout_s=0.05,
    confirm_batches=1,
    confirm_tries=3,
    confirm_timeout_s=0.002,
)


class ManualClock:
    """A clock that moves only when told to (seconds and nanoseconds views)."""

    def __init__(self, t0: float = 100.0):
        self.t = t0

    def __call__(self) -> float:
        return self.t

    def ns(self) -> int:
        return int(round(self.t * 1e9))

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


def loaded_mock(grip=None, faults=None, clock=None, **kw) -> fm.MockFalcon:
    m = fm.MockFalcon(grip=grip, clock=clock or ManualClock(), **kw)
    fw.load_firmware(m, fw.synthetic_image(), FAST_LOADER)
    assert m.state is fm.MockState.RUN
    m.commands = m.replies = 0  # count from here, not from the loader's confirmation frames
    m.command_log.clear()
    if faults is not None:
        m.faults = faults
    return m


def homing_path(rest=(0.0, 0.0, 0.125)):
    """A scripted homing gesture starting at t = 0 of the mock's clock, then rest."""
    return grips.homing_motion(then=lambda t: np.array(rest), start_s=0.0, duration_s=0.3)


def make_rig(grip=None, rest=(0.0, 0.0, 0.125), config=DeviceConfig(), faults=None, **device_kw):
    """A mock (manual clock) with firmware loaded and a device over it, not yet homed."""
    clock = ManualClock()
    if grip is None:
        grip = grips.ScriptedGrip(homing_path(rest))
    mock = loaded_mock(grip=grip, clock=clock, faults=faults)
    dev = FalconDevice(mock, config, clock_ns=clock.ns, **device_kw)
    return clock, mock, dev


def step(clock: ManualClock, dev: FalconDevice, n: int = 1, dt_s: float = 0.001):
    s = None
    for _ in range(n):
        clock.advance(dt_s)
        s = dev.step()
    return s


def home(clock, dev, max_steps: int = 2000):
    """Step 1 ms at a time until the device reports all arms homed."""
    for _ in range(max_steps):
        s = step(clock, dev)
        if s.homed:
            return s
    raise AssertionError("device never homed")
