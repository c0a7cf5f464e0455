"""Scalar forward kinematics for the safety gate, with a small per-q cache.

The gate needs every link frame's full pose (to place the link shapes), fast (numpy's
4x4 products cost several microseconds each): it uses ``ik.kinematics.frame_poses``, the
project's one scalar modified-DH chain (paper eq. 1, Table 1), and caches it per q.
"""

from __future__ import annotations

import math
from collections import OrderedDict

from ik.kinematics import cached_frame_poses
from ik.params import MDH

#: Straight-line distance between consecutive frame origins (|a_{i-1}|, d_i), i = 1..6.
LINK_SPANS_M: tuple[float, ...] = tuple(math.hypot(r.a_m, r.d_m) for r in MDH)


def compose(R, p, local_R, local_p):
    """(R, p) * (local_R, local_p) for row-major 9-tuples."""
    a = R
    b = local_R
    Rn = (
        a[0] * b[0] + a[1] * b[3] + a[2] * b[6],
        a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
        a[0] * b[2] + a[1] * b[5] + a[2] * b[8],
        a[3] * b[0] + a[4] * b[3] + a[5] * b[6],
        a[3] * b[1] + a[4] * b[4] + a[5] * b[7],
        a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
        a[6] * b[0] + a[7] * b[3] + a[8] * b[6],
        a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
        a[6] * b[2] + a[7] * b[5] + a[8] * b[8],
    )
    x, y, z = local_p
    pn = (
        p[0] + a[0] * x + a[1] * y + a[2] * z,
        p[1] + a[3] * x + a[4] * y + a[5] * z,
        p[2] + a[6] * x + a[7] * y + a[8] * z,
    )
    return Rn, pn


class KinCache:
    """A tiny LRU of ``frame_poses(q)`` keyed by the exact float tuple of q.

    In a command stream the next check's q_from is this check's q_to, and ``SafetyGate.limit``
    re-visits the same sub-samples; the cache makes those visits free."""

    def __init__(self, size: int = 64):
        self._size = int(size)
        self._d: OrderedDict = OrderedDict()

    def get(self, q: tuple[float, ...]):
        hit = self._d.get(q)
        if hit is not None:
            self._d.move_to_end(q)
            return hit
        value = cached_frame_poses(q)
        self._d[q] = value
        if len(self._d) > self._size:
            self._d.popitem(last=False)
        return value
