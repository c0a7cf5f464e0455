"""What a teleoperation loop commands after the safety gate judged a requested step.

One policy for the live loop (``twin.live``) and the rehearsal (``twin.rehearsal``), so a
trainee rehearses exactly the behaviour of the real arm:

1. The gate judges the full step ``q_base -> q_request`` (``SafetyGate.limit``, whose
   ``verdict`` is exactly ``SafetyGate.check`` of that step). An ok step is commanded as
   asked (:attr:`StepOutcome.APPROVED`).
2. A rejected step: the farthest safe point of the step is commanded if the gate passed the
   step to it (``fraction > 0`` and ``safe_verdict.ok``; :attr:`StepOutcome.LIMITED`).
3. Otherwise, and when there is no request at all (the IK could not solve the target), the
   arm is held: ``q_base`` is commanded again only if the gate passes it as a pose now
   (``SafetyGate.check_pose``; :attr:`StepOutcome.HELD`), so nothing is ever commanded that
   the gate did not pass on that tick. If even the held pose fails, nothing is commanded
   (:attr:`StepOutcome.HOLD_UNSAFE`): the live loop stops the arm.

Pure logic over the gate's public methods (no I/O, no clock).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from twin.gate import Verdict


class StepOutcome(Enum):
    APPROVED = "approved"  # the requested step, as asked
    LIMITED = "limited"  # the farthest safe point of a rejected step
    HELD = "held"  # q_base again, passed by the gate as a pose
    HOLD_UNSAFE = "hold_unsafe"  # even q_base fails the gate: nothing is commanded


@dataclass(frozen=True)
class StepDecision:
    """The outcome of :func:`decide_step`.

    ``q_command`` is what to command (None only for ``HOLD_UNSAFE``). ``verdict`` is the gate's
    verdict on the full requested step (None when there was no request), ``hold_verdict`` its
    verdict on ``q_base`` as a pose (None unless the arm is held)."""

    outcome: StepOutcome
    q_command: np.ndarray | None
    verdict: Verdict | None
    hold_verdict: Verdict | None = None

    @property
    def rejected(self) -> bool:
        """The gate rejected the requested step (it was limited or held)."""
        return self.verdict is not None and not self.verdict.ok

    @property
    def held(self) -> bool:
        return self.outcome in (StepOutcome.HELD, StepOutcome.HOLD_UNSAFE)


def decide_step(gate, q_base, q_request, *, rcm_point=None, period_s: float | None = None) -> StepDecision:
    """The command after ``gate`` judged ``q_base -> q_request`` (None: no request; hold).

    ``gate`` is a :class:`twin.gate.SafetyGate` (its ``limit`` and ``check_pose``);
    ``rcm_point`` and ``period_s`` are passed on to it. See the module docstring."""
    if q_request is not None:
        lim = gate.limit(q_base, q_request, rcm_point=rcm_point, period_s=period_s)
        verdict = lim.verdict
        if verdict.ok:
            return StepDecision(StepOutcome.APPROVED, np.asarray(q_request, dtype=float), verdict)
        if lim.q_safe is not None and lim.fraction > 0.0 and lim.safe_verdict is not None and lim.safe_verdict.ok:
            return StepDecision(StepOutcome.LIMITED, np.asarray(lim.q_safe, dtype=float), verdict)
    else:
        verdict = None
    hold = gate.check_pose(q_base, rcm_point=rcm_point)
    if hold.ok:
        return StepDecision(StepOutcome.HELD, np.asarray(q_base, dtype=float), verdict, hold)
    return StepDecision(StepOutcome.HOLD_UNSAFE, None, verdict, hold)
