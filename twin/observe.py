"""What a loop reports after each tick, for the viewer and the session recording.

The live loop (:class:`twin.live.TwinLoop`) and the rehearsal (:func:`twin.rehearsal.run_rehearsal`)
call their tick observers with one :class:`TickReport` at the end of every tick, on the loop's own
thread, or on the loop's observer thread (``TwinLoop.add_tick_observer(fn, on_thread=True)``, the
twin node's viewer: each tick is handed over and its report built there); in tick order either
way. An observer must return at once (copy what it needs into a queue and let its own thread do
the work): a slow observer would delay the tick (or the ticks after it), so observers never do
I/O. An observer that raises is counted and reported (rate-limited), and never stops the loop.

The reports are immutable records (``typing.NamedTuple``): the loop builds one every tick, and a
named tuple is built in about a microsecond where a frozen dataclass of as many fields takes nine
(``bench_session_overhead``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

Vec3 = tuple[float, ...]  # three floats (x, y, z)
Joints = tuple[float, ...]  # six joint angles


class GateReport(NamedTuple):
    """The gate's verdict on the step checked this tick (a plain copy of :class:`twin.gate.Verdict`)."""

    ok: bool
    codes: tuple[str, ...]
    text: str  # the reasons' sentences joined, "" when the step is accepted
    min_clearance_m: float
    surface_angle_deg: float | None


class TickReport(NamedTuple):
    """One tick of a loop, in SI units, in the robot's base frame."""

    t_s: float  # the loop's clock (CLOCK_MONOTONIC in live operation, simulated time in a rehearsal)
    now_ns: int  # the same instant in integer nanoseconds (what the loop judged records by)
    mode: str  # "shadow" (live loop) or "rehearsal"
    stage: str  # the loop's stage name (e.g. WAITING, HOMING, VERTICAL, ENGAGED)
    q_rad: Joints | None  # the twin's arm (measured arm in shadow mode), None before the first sample
    tip_m: Vec3 | None  # the tool tip at q_rad
    tip_target_m: Vec3 | None  # where the trainee asks the tip to be, None when there is no request
    rcm_m: Vec3 | None  # the remote centre of motion once engaged, else None
    force_n: Vec3  # the haptic force sent to the Falcon
    blocked_code: str | None  # why approvals are blocked (None: not blocked)
    blocked_text: str | None
    approved: bool  # a MOVE approval was sent this tick
    gate: GateReport | None  # the verdict on this tick's step, None when no step was checked
    follow: str = ""  # the follow mode's state (twin.teleop.FollowState name), "" when not known


TickObserver = Callable[[TickReport], None]
#: ``fn(build, tick)``: keeps a tick whose report ``build(*tick)`` is made later, on another thread
DeferredTickObserver = Callable[[Callable[..., TickReport], tuple], None]


def gate_report(verdict) -> GateReport:
    """A :class:`GateReport` from a :class:`twin.gate.Verdict`."""
    reasons, angle = verdict.reasons, verdict.surface_angle_deg
    return GateReport(
        bool(verdict.ok),
        tuple([r.code for r in reasons]) if reasons else (),
        "; ".join([r.text for r in reasons]) if reasons else "",
        float(verdict.min_clearance_m),
        None if angle is None else float(angle),
    )
