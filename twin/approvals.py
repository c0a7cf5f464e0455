"""The twin's recent approvals, by record sequence number: what the driver says it is tracking.

The twin latches ``DIVERGED`` when the measured arm is farther than ``divergence_rad`` from the
command it approved. *Which* command matters on a moving arm. Every robot state carries the
sequence number of the last approval the driver had applied (``RobotState.approved_seq``). The
newest approval may not have reached the driver yet: it is on the bus, or the driver or the mock
was descheduled for a few ms. Measuring the arm against that newest one counts the command path's
latency times the arm's speed as divergence. At the catch-up speed on a loaded machine that
reached the limit: 0.056 rad against 0.050 in a soak.

So the arm is measured against the approval the driver acknowledges (:meth:`ApprovalHistory.get`).
The tracking lag the driver's P law leaves (speed / gain) is what that check still sees.
An acknowledged approval counts only if it is one of this twin's last ``capacity`` and was made
within ``max_age_s`` of the tick (the loop passes its approvals' validity plus its robot-state
staleness limit: a genuine driver cannot still be tracking an older one). Otherwise (a driver far
behind, another session's number, a stop) the arm is measured against the newest, as before:
the stricter check, never a looser one.
"""

from __future__ import annotations

import numpy as np

from ik.params import N_JOINTS


class ApprovalHistory:
    """A ring of this twin's last ``capacity`` MOVE approvals, ``(seq, q)``, looked up by seq."""

    def __init__(self, capacity: int = 256) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._seq = np.full(capacity, -1, dtype=np.int64)
        self._t_ns = np.zeros(capacity, dtype=np.int64)
        self._q = np.zeros((capacity, N_JOINTS))

    def add(self, seq: int, q, t_ns: int) -> None:
        """Remember approval ``seq`` (its record's sequence number), joints ``q`` (rad), made at ``t_ns``."""
        i = seq % self.capacity
        self._seq[i] = seq
        self._t_ns[i] = t_ns
        self._q[i] = q

    def get(self, seq: int, not_before_ns: int) -> np.ndarray | None:
        """The joints of approval ``seq`` if it is still held and was made at or after ``not_before_ns``."""
        if seq < 0:
            return None
        i = seq % self.capacity
        if self._seq[i] != seq or self._t_ns[i] < not_before_ns:
            return None
        return self._q[i].copy()

    def clear(self) -> None:
        """Forget every approval (a re-base: the next ones are measured against what follows)."""
        self._seq[:] = -1
