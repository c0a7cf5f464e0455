"""The one policy for a step the gate judged (twin.step_policy), shared by the live loop and the rehearsal."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from twin.step_policy import StepOutcome, decide_step

Q_BASE = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
Q_REQUEST = Q_BASE + 0.01
Q_HALFWAY = Q_BASE + 0.005
RCM = np.array([0.19, -0.03, 0.14])


@dataclass(frozen=True)
class FakeVerdict:
    ok: bool
    codes: tuple = ()


@dataclass(frozen=True)
class FakeLimit:
    q_safe: np.ndarray | None
    fraction: float
    verdict: FakeVerdict
    safe_verdict: FakeVerdict | None


@dataclass
class FakeGate:
    """A gate whose answers are given: the full step, its safe part, and the base as a pose."""

    step_ok: bool = True
    fraction: float = 0.0
    safe_ok: bool | None = None  # None: no verdict on a safe part
    pose_ok: bool = True
    calls: list = field(default_factory=list)

    def limit(self, q_from, q_to, rcm_point=None, period_s=None):
        self.calls.append(("limit", np.array(q_from), np.array(q_to), rcm_point, period_s))
        full = FakeVerdict(self.step_ok, () if self.step_ok else ("COLLISION_NOGO",))
        if self.step_ok:
            return FakeLimit(np.array(q_to), 1.0, full, full)
        safe = None if self.safe_ok is None else FakeVerdict(self.safe_ok, () if self.safe_ok else ("SURFACE_ANGLE",))
        q_safe = Q_HALFWAY if self.fraction > 0.0 else np.array(q_from)
        return FakeLimit(q_safe, self.fraction, full, safe)

    def check_pose(self, q, rcm_point=None):
        self.calls.append(("check_pose", np.array(q), rcm_point))
        return FakeVerdict(self.pose_ok, () if self.pose_ok else ("RCM_DRIFT",))

    def called(self, name: str) -> list:
        return [c for c in self.calls if c[0] == name]


def test_an_ok_step_is_commanded_as_requested_without_a_pose_check():
    gate = FakeGate(step_ok=True)
    d = decide_step(gate, Q_BASE, Q_REQUEST, rcm_point=RCM, period_s=0.002)
    assert d.outcome is StepOutcome.APPROVED and not d.rejected and not d.held
    np.testing.assert_array_equal(d.q_command, Q_REQUEST)
    ((_, q_from, q_to, rcm, period),) = gate.called("limit")
    np.testing.assert_array_equal(q_from, Q_BASE)
    np.testing.assert_array_equal(q_to, Q_REQUEST)
    assert rcm is RCM and period == 0.002
    assert not gate.called("check_pose")


def test_a_rejected_step_commands_its_farthest_safe_point_when_the_gate_passed_that_part():
    gate = FakeGate(step_ok=False, fraction=0.5, safe_ok=True)
    d = decide_step(gate, Q_BASE, Q_REQUEST, rcm_point=RCM)
    assert d.outcome is StepOutcome.LIMITED and d.rejected and not d.held
    np.testing.assert_array_equal(d.q_command, Q_HALFWAY)
    assert d.verdict.codes == ("COLLISION_NOGO",)
    assert not gate.called("check_pose")


@pytest.mark.parametrize("fraction, safe_ok", [(0.0, None), (0.5, None), (0.5, False)])
def test_a_rejected_step_without_a_passed_safe_part_holds_the_base_only_as_a_pose_the_gate_passes_now(
    fraction, safe_ok
):
    gate = FakeGate(step_ok=False, fraction=fraction, safe_ok=safe_ok, pose_ok=True)
    d = decide_step(gate, Q_BASE, Q_REQUEST, rcm_point=RCM)
    assert d.outcome is StepOutcome.HELD and d.rejected and d.held
    np.testing.assert_array_equal(d.q_command, Q_BASE)
    ((_, q, rcm),) = gate.called("check_pose")
    np.testing.assert_array_equal(q, Q_BASE)
    assert rcm is RCM and d.hold_verdict.ok


def test_when_even_the_held_pose_fails_nothing_is_commanded():
    gate = FakeGate(step_ok=False, pose_ok=False)
    d = decide_step(gate, Q_BASE, Q_REQUEST, rcm_point=RCM)
    assert d.outcome is StepOutcome.HOLD_UNSAFE and d.held and d.q_command is None
    assert d.verdict.codes == ("COLLISION_NOGO",) and d.hold_verdict.codes == ("RCM_DRIFT",)


@pytest.mark.parametrize("pose_ok, outcome", [(True, StepOutcome.HELD), (False, StepOutcome.HOLD_UNSAFE)])
def test_no_request_is_held_the_same_way_and_is_not_a_rejection(pose_ok, outcome):
    gate = FakeGate(pose_ok=pose_ok)
    d = decide_step(gate, Q_BASE, None, rcm_point=None)
    assert d.outcome is outcome and d.verdict is None and not d.rejected and d.held
    assert not gate.called("limit") and len(gate.called("check_pose")) == 1
    if pose_ok:
        np.testing.assert_array_equal(d.q_command, Q_BASE)


def test_the_live_loop_and_the_rehearsal_decide_with_the_shared_policy():
    import twin.live
    import twin.rehearsal
    import twin.step_policy

    assert twin.live.decide_step is twin.step_policy.decide_step
    assert twin.rehearsal.decide_step is twin.step_policy.decide_step
