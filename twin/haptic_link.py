"""The twin's half of the haptics rendered beside the Falcon: what the driver is told each tick.

The Falcon driver evaluates the trial's baked field itself, every device cycle
(:mod:`drivers.falcon.haptics`). The twin tells it, in a :class:`drivers.wire.HapticGuidance`
on ``Keys.falcon_guidance`` every tick (stale after the driver's force limit, 20 ms, like a
:class:`drivers.wire.FalconForce`):

- which field: the content hash of the twin's baked field
  (:func:`haptics.field_file.baked_content_hash`, the same hash the field cache is keyed by);
- whether guidance is on: following, not clutched, and the trial has a target (a field);
- the grip-to-tip mapping of the follow mode: target = ``tip_m + scale * (grip - grip_m)``, with
  ``grip`` the grip in the workspace frame (``FalconState.position_workspace_m``) and the anchors
  recorded at engagement (:class:`FollowAnchors`; :data:`ABSOLUTE` is today's absolute mapping);
- while clutched, optionally a gentle spring toward the clutch point (:class:`HoldSpring`).

Pure message building (:func:`guidance_message`) plus :class:`HapticLink`, which publishes one
per tick with the twin's telemetry encoder (the force record's sender, so the driver's sender
rule is the same for both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.wire import (
    GUIDANCE_MAX_HOLD_N,
    GUIDANCE_MAX_HOLD_N_PER_M,
    GUIDANCE_MAX_SCALE,
    Encoder,
    GuidanceMode,
    HapticGuidance,
    Keys,
)


class HapticLinkError(ValueError):
    """Anchors or a hold spring that cannot go on the wire (named in the message)."""


def _vec3(v: npt.ArrayLike, what: str) -> tuple[float, float, float]:
    if type(v) is tuple and len(v) == 3:  # a wire record's vector: checked without numpy
        x, y, z = v
        if type(x) is float and type(y) is float and type(z) is float and math.isfinite(x + y + z):
            return (x, y, z)
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise HapticLinkError(f"{what} must be 3 finite numbers, got {v!r}") from exc
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise HapticLinkError(f"{what} must be 3 finite numbers, got {v!r}")
    return float(a[0]), float(a[1]), float(a[2])


@dataclass(frozen=True)
class FollowAnchors:
    """The follow mode's relative mapping, recorded on entering FOLLOWING (or after a clutch):
    ``grip_m`` the grip (workspace frame) and ``tip_m`` the tool tip target (robot base frame)
    at that moment, ``scale`` tip metres per grip metre."""

    grip_m: tuple[float, float, float]
    tip_m: tuple[float, float, float]
    scale: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "grip_m", _vec3(self.grip_m, "FollowAnchors.grip_m"))
        object.__setattr__(self, "tip_m", _vec3(self.tip_m, "FollowAnchors.tip_m"))
        s = self.scale
        if not (isinstance(s, (int, float)) and math.isfinite(s) and 0 < s <= GUIDANCE_MAX_SCALE):
            raise HapticLinkError(f"FollowAnchors.scale must be in (0, {GUIDANCE_MAX_SCALE}], got {s!r}")

    def target(self, grip_m: npt.ArrayLike) -> tuple[float, float, float]:
        """The tip target for the grip at ``grip_m`` (what the driver evaluates the field at)."""
        g = _vec3(grip_m, "grip")
        return (
            self.tip_m[0] + self.scale * (g[0] - self.grip_m[0]),
            self.tip_m[1] + self.scale * (g[1] - self.grip_m[1]),
            self.tip_m[2] + self.scale * (g[2] - self.grip_m[2]),
        )


#: today's absolute mapping: the field at the mapped grip itself
ABSOLUTE = FollowAnchors((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)


@dataclass(frozen=True)
class HoldSpring:
    """While clutched: a spring of ``stiffness_n_per_m`` pulling the grip toward ``clutch_grip_m``
    (workspace frame, where the clutch was pressed), its force at most ``max_n``: the driver renders
    :func:`twin.teleop.clutch_hold_force` (``FollowMode.clutch_point_m``, ``FollowConfig.hold_*``)."""

    clutch_grip_m: tuple[float, float, float]
    stiffness_n_per_m: float
    max_n: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "clutch_grip_m", _vec3(self.clutch_grip_m, "HoldSpring.clutch_grip_m"))
        k = self.stiffness_n_per_m
        if not (isinstance(k, (int, float)) and math.isfinite(k) and 0 <= k <= GUIDANCE_MAX_HOLD_N_PER_M):
            raise HapticLinkError(
                f"HoldSpring.stiffness_n_per_m must be in [0, {GUIDANCE_MAX_HOLD_N_PER_M}], got {k!r}"
            )
        m = self.max_n
        if not (isinstance(m, (int, float)) and math.isfinite(m) and 0 <= m <= GUIDANCE_MAX_HOLD_N):
            raise HapticLinkError(f"HoldSpring.max_n must be in [0, {GUIDANCE_MAX_HOLD_N}], got {m!r}")


def field_hash(field: Any) -> str:
    """The content hash the driver knows ``field`` by ("" without a field, i.e. without haptics)."""
    if field is None:
        return ""
    from haptics.field_file import baked_content_hash

    return baked_content_hash(field)


def guidance_on(*, following: bool, clutched: bool, has_target: bool, field_hash: str) -> bool:
    """Guidance is rendered only while following, not clutched, with a trial target and its field."""
    return bool(following and not clutched and has_target and field_hash)


def guidance_message(
    field_hash: str,
    *,
    following: bool,
    clutched: bool = False,
    has_target: bool = True,
    anchors: FollowAnchors | None = None,
    hold: HoldSpring | None = None,
) -> HapticGuidance:
    """The tick's :class:`HapticGuidance` (pure). ``anchors`` None = :data:`ABSOLUTE`. The hash
    goes out in every mode, so the driver can find and check the field before guidance starts."""
    if guidance_on(following=following, clutched=clutched, has_target=has_target, field_hash=field_hash):
        a = anchors if anchors is not None else ABSOLUTE
        return HapticGuidance(field_hash, int(GuidanceMode.FIELD), a.grip_m, a.tip_m, float(a.scale))
    if clutched and hold is not None and hold.stiffness_n_per_m > 0:
        return HapticGuidance(
            field_hash,
            int(GuidanceMode.HOLD),
            hold.clutch_grip_m,
            hold.clutch_grip_m,
            1.0,
            hold.stiffness_n_per_m,
            hold.max_n,
        )
    return HapticGuidance(field_hash, int(GuidanceMode.OFF))


class HapticLink:
    """Publishes the tick's guidance on ``keys.falcon_guidance`` with ``encoder`` (the twin's
    telemetry encoder). The field's hash is computed once, here (a few ms for the default field)."""

    def __init__(self, bus: Any, keys: Keys, encoder: Encoder, field: Any) -> None:
        self.bus = bus
        self.keys = keys
        self.encoder = encoder
        self.field_hash = field_hash(field)
        self.last: HapticGuidance | None = None
        self.sent = 0

    def tick(
        self,
        *,
        following: bool,
        clutched: bool = False,
        has_target: bool = True,
        anchors: FollowAnchors | None = None,
        hold: HoldSpring | None = None,
        now_ns: int | None = None,
    ) -> HapticGuidance:
        """Build and publish this tick's guidance (stamped ``now_ns``, the loop's clock); returns it."""
        msg = guidance_message(
            self.field_hash, following=following, clutched=clutched, has_target=has_target, anchors=anchors, hold=hold
        )
        if msg == self.last:
            msg = self.last  # the same guidance as the last tick's: the encoder reuses its checked payload
        self.bus.publish(self.keys.falcon_guidance, self.encoder.encode(msg, now_ns))
        self.last = msg
        self.sent += 1
        return msg
