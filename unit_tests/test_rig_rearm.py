"""The rig's operator re-arm: a resume that the driver halts again at once is a refused re-arm, seen
as soon as the halt is, not a 30 s wait that ends in a whole-rig restart."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from drivers.wire import RobotFlags
from twin.console import CommandResult
from twin.rig import RearmError, ShadowRig, wait_until


class _Driver:
    """A stand-in for the rig's streams: the operator's two commands are answered at once; after the
    resume the driver either publishes an armed state or a halt event (and never an armed state)."""

    def __init__(self, after_resume: str) -> None:
        self.after_resume = after_resume
        self.streams: dict[str, list] = {"state": [], "robot_event": []}
        self.console = SimpleNamespace(send=self._send)
        self._lock = threading.Lock()

    def _send(self, op, timeout_s: float) -> CommandResult:
        if op.name == "RESUME_MOTION":
            threading.Timer(0.05, self._answer).start()
        return CommandResult(op.name, True, f"OPERATOR_{op.name}", "done", 1)

    def _answer(self) -> None:
        now = time.monotonic()
        with self._lock:
            if self.after_resume == "armed":
                self.streams["state"].append(
                    (now, SimpleNamespace(message=SimpleNamespace(flags=int(RobotFlags.ARMED))))
                )
            else:
                ev = SimpleNamespace(kind=self.after_resume, text="no new robot sample for 0.2 s")
                self.streams["state"].append((now, SimpleNamespace(message=SimpleNamespace(flags=0))))
                self.streams["robot_event"].append((now, SimpleNamespace(message=ev)))

    def get(self, name: str, since_s: float = -1.0) -> list:
        with self._lock:
            return [(t, r) for t, r in self.streams[name] if t >= since_s]

    def wait(self, predicate, what: str, timeout_s: float = 30.0):
        return wait_until(predicate, timeout_s, what)


def test_a_resume_that_arms_the_driver_returns():
    ShadowRig.arm(_Driver("armed"), timeout_s=5.0)  # type: ignore[arg-type]


def test_a_resume_halted_again_at_once_is_a_refused_rearm_that_names_the_halt():
    t0 = time.monotonic()
    with pytest.raises(RearmError, match="halted again after the operator's resume: MONITORING_STALE"):
        ShadowRig.arm(_Driver("MONITORING_STALE"), timeout_s=20.0)  # type: ignore[arg-type]
    assert time.monotonic() - t0 < 10.0, "the halt must end the wait, not the timeout"


def test_a_resume_followed_by_an_event_that_is_not_a_halt_still_waits_for_armed():
    with pytest.raises(TimeoutError, match="the driver armed"):
        ShadowRig.arm(_Driver("RECONNECTED"), timeout_s=0.5)  # type: ignore[arg-type]
