"""The Zenoh wire: key expressions and binary message layouts shared by every node.

This module is the single source of truth for what travels on the bus. Every
node (Meca500 driver, Falcon driver, twin, gate, rehearsal) encodes and decodes
through it; nobody packs bytes by hand elsewhere.

Record layout, wire format 2 (little endian)::

    header  (36 bytes)  magic u16 = 0x7C4F (format 2), schema_id u16, version u8,
                        flags u8, reserved u16, sender_id u32, session_id u64,
                        seq u64, t_mono_ns u64
    payload             the schema's fixed struct
    tag     (32 bytes)  HMAC-SHA256 of header + payload under the deployment key
                        (:mod:`drivers.auth`)

Wire format 1 (magic 0x7C4E, a CRC32 instead of a tag, no session) is refused
with an error that says so. ``session_id`` is random per publisher start
(:class:`Encoder`), ``seq`` counts from 1 within a session and never wraps, so
a consumer's replay check is per ``(sender_id, session_id)``
(:class:`drivers.guard.StreamGuard`). ``t_mono_ns`` is the sender's stamp in its
process's time base (:func:`drivers.clock.stamp_ns`: CLOCK_MONOTONIC by default,
shared by all processes on one machine; or the synced wall clock of a lab whose
machines are synchronised), and the ``flags`` bit :attr:`RecordFlags.SYNCED_TIME`
says which (so the layout is unchanged). Every float field must be finite; a record with NaN/inf, a wrong
size, an unknown schema, a wrong version or a tag that does not verify is
rejected by :class:`Decoder`, which counts each rejection by reason so that no
bad record is silently lost.

Key expressions live under a configurable prefix (default ``pcnl``); see
:class:`Keys`.
"""

from __future__ import annotations

import math
import re
import secrets
import struct
import threading
import zlib
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, Generic, TypeVar, cast, overload

from drivers import clock as _clock
from drivers.auth import TAG_BYTES, AuthKey

WIRE_VERSION = 2
MAGIC = 0x7C4F  # wire format 2
MAGIC_V1 = 0x7C4E  # wire format 1 (unauthenticated): refused
HEADER = struct.Struct("<HHBBHIQQQ")
DEFAULT_PREFIX = "pcnl"
TEXT_BYTES = 120


class WireError(ValueError):
    """A record that cannot be decoded; ``reason`` is a stable short code."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def clip_utf8(text: str, max_bytes: int) -> str:
    """The longest prefix of ``text`` whose UTF-8 encoding takes at most ``max_bytes`` bytes (no
    character is split): how a sentence or a code is cut to fit a fixed-size text field."""
    return text.encode("utf-8")[:max_bytes].decode("utf-8", "ignore")


# --------------------------------------------------------------------------- keys


@dataclass(frozen=True)
class Keys:
    """All key expressions, derived from one prefix."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if (
            not self.prefix
            or any(c in self.prefix for c in "*$?#")
            or self.prefix.startswith("/")
            or self.prefix.endswith("/")
        ):
            raise ValueError(f"bad key prefix {self.prefix!r}: no wildcards, no leading or trailing '/'")

    def _k(self, tail: str) -> str:
        return f"{self.prefix}/{tail}"

    # Meca500 driver
    @property
    def robot_state(self) -> str:
        return self._k("meca500/state")

    @property
    def robot_event(self) -> str:
        return self._k("meca500/event")

    @property
    def robot_operator(self) -> str:
        """Operator commands (activate, home, reset error, resume...). Never motion."""
        return self._k("meca500/operator")

    # Twin
    @property
    def joint_request(self) -> str:
        """Joint targets requested by the teleoperation loop, before the gate."""
        return self._k("twin/request")

    @property
    def approved_command(self) -> str:
        """The only key whose messages can move the arm: published by the twin's gate."""
        return self._k("twin/approved")

    @property
    def twin_status(self) -> str:
        """The twin's state at a few hertz (stage, why approvals are blocked), for consoles and viewers."""
        return self._k("twin/status")

    @property
    def gate_verdict(self) -> str:
        return self._k("twin/verdict")

    @property
    def twin_event(self) -> str:
        """Events of the twin's live loop (blocked causes, stages, rejections)."""
        return self._k("twin/event")

    # Falcon driver
    @property
    def falcon_state(self) -> str:
        return self._k("falcon/state")

    @property
    def falcon_force(self) -> str:
        return self._k("falcon/force")

    @property
    def falcon_event(self) -> str:
        return self._k("falcon/event")

    @property
    def falcon_guidance(self) -> str:
        """The twin's :class:`HapticGuidance` for the Falcon driver (which field, when, the grip mapping)."""
        return self._k("falcon/guidance")


# --------------------------------------------------------------------------- enums


class RobotFlags(IntFlag):
    """Robot status flags, as the Meca500 reports them in its [2007] status."""

    ACTIVATED = 1 << 0
    HOMED = 1 << 1
    SIM_MODE = 1 << 2
    ERROR = 1 << 3
    PAUSED = 1 << 4
    END_OF_BLOCK = 1 << 5
    END_OF_MOVEMENT = 1 << 6
    CONNECTED = 1 << 7
    SAFETY_STOP = 1 << 8
    MOTION_ENABLED = 1 << 9  # the driver is streaming approved targets
    ARMED = 1 << 10  # the driver's supervisor is armed (the operator resumed since the last stop)


class OperatorOp(IntEnum):
    """Explicit operator commands (never automatic): to the Meca500 driver, except SET_SCALE,
    which is the twin's (the follow mode's motion scale, ``OperatorCommand.value``; twin.live)."""

    ACTIVATE = 1
    HOME = 2
    DEACTIVATE = 3
    RESET_ERROR = 4
    RESUME_MOTION = 5
    PAUSE_MOTION = 6
    CLEAR_MOTION = 7
    ACTIVATE_SIM = 8
    DEACTIVATE_SIM = 9
    STOP = 10
    SET_SCALE = 11  # the twin's: value = the new motion scale (0.1 to 2), only while clutched or disabled


class Severity(IntEnum):
    INFO = 0
    WARNING = 1
    ERROR = 2


class FalconHoming(IntFlag):
    ARM_1 = 1
    ARM_2 = 2
    ARM_3 = 4
    ALL = 7


# --------------------------------------------------------------------------- schemas


def _check_finite(name: str, values: object) -> None:
    for v in values if isinstance(values, tuple) else (values,):
        if isinstance(v, float) and not math.isfinite(v):
            raise WireError("non_finite", f"field {name!r} is not finite ({v})")


class Message:
    """Base of all wire messages: frozen dataclasses with a fixed struct layout.

    Subclasses set ``SCHEMA_ID``, ``VERSION`` and ``LAYOUT``: a tuple of
    ``(field_name, struct_code, count)``; count > 1 makes a tuple field.
    A ``'s'`` code is a UTF-8 text field of ``count`` bytes.
    """

    SCHEMA_ID: ClassVar[int]
    VERSION: ClassVar[int] = 1
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]]
    _struct: ClassVar[struct.Struct]
    _unpack_plan: ClassVar[tuple[tuple[str, int, int, int], ...]]

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        fmt = "<" + "".join(f"{n}{c}" if n > 1 or c == "s" else c for _, c, n in cls.LAYOUT)
        cls._struct = struct.Struct(fmt)
        # unpack_payload's plan: (name, kind, start, stop) into the flat struct values; kind 0 a
        # number, 1 a tuple, 2 a text
        plan, i = [], 0
        for name, code, count in cls.LAYOUT:
            kind, width = (2, 1) if code == "s" else ((1, count) if count > 1 else (0, 1))
            plan.append((name, kind, i, i + width))
            i += width
        cls._unpack_plan = tuple(plan)

    def validate(self) -> None:
        for name, code, count in self.LAYOUT:
            value = getattr(self, name)
            if code == "s":
                if not isinstance(value, str) or len(value.encode("utf-8")) > count:
                    raise WireError("bad_field", f"text field {name!r} must be a str of at most {count} UTF-8 bytes")
                continue
            if count > 1:
                if not isinstance(value, tuple) or len(value) != count:
                    raise WireError("bad_field", f"field {name!r} must be a tuple of {count} values")
            if code in "df":
                _check_finite(name, value)

    def pack_payload(self) -> bytes:
        self.validate()
        flat: list[Any] = []
        for name, code, count in self.LAYOUT:
            v = getattr(self, name)
            if code == "s":
                flat.append(v.encode("utf-8"))
            elif count > 1:
                flat.extend(v)
            else:
                flat.append(v)
        try:
            return self._struct.pack(*flat)
        except struct.error as exc:
            raise WireError("bad_field", f"{type(self).__name__}: {exc}") from exc

    @classmethod
    def unpack_payload(cls, payload: bytes) -> Message:
        if len(payload) != cls._struct.size:
            raise WireError("bad_size", f"{cls.__name__} payload is {len(payload)} bytes, expected {cls._struct.size}")
        flat = cls._struct.unpack(payload)
        kwargs: dict[str, Any] = {}
        for name, kind, i, j in cls._unpack_plan:
            if kind == 0:
                kwargs[name] = flat[i]
            elif kind == 1:
                kwargs[name] = flat[i:j]
            else:
                try:
                    kwargs[name] = flat[i].rstrip(b"\0").decode("utf-8")
                except UnicodeDecodeError as exc:
                    raise WireError("bad_text", f"{cls.__name__}.{name} is not UTF-8") from exc
        msg = cls(**kwargs)
        msg.validate()
        return msg


@dataclass(frozen=True)
class RobotState(Message):
    """Measured Meca500 state, published by the driver at the monitoring rate."""

    SCHEMA_ID: ClassVar[int] = 1
    VERSION: ClassVar[int] = 2
    LAYOUT: ClassVar = (
        ("robot_time_s", "d", 1),  # the robot's own timestamp of the joint sample
        ("q", "d", 6),  # measured joint angles, rad
        ("qd", "d", 6),  # measured (or commanded) joint velocities, rad/s
        ("flags", "I", 1),  # RobotFlags
        ("error_code", "i", 1),  # robot error code, 0 if none
        ("approved_seq", "Q", 1),  # seq of the last approved command applied
    )
    robot_time_s: float
    q: tuple[float, ...]
    qd: tuple[float, ...]
    flags: int
    error_code: int = 0
    approved_seq: int = 0


@dataclass(frozen=True)
class JointRequest(Message):
    """Joint target requested by the teleoperation loop (not yet approved)."""

    SCHEMA_ID: ClassVar[int] = 2
    LAYOUT: ClassVar = (
        ("q", "d", 6),
        ("rcm_engaged", "B", 1),
        ("rcm_point", "d", 3),  # metres, robot base frame; ignored unless engaged
    )
    q: tuple[float, ...]
    rcm_engaged: int = 0
    rcm_point: tuple[float, ...] = (0.0, 0.0, 0.0)


class ApprovalAction(IntEnum):
    """What an :class:`ApprovedCommand` tells the robot driver to do."""

    MOVE = 1  # track ``q``
    STOP = 2  # stop now and stay stopped until the operator resumes (``q`` is the measured pose, informative)


@dataclass(frozen=True)
class ApprovedCommand(Message):
    """A joint target approved by the twin's gate. The only message that moves the arm.

    ``valid_for_s`` bounds how long the approval may be acted on after its
    ``t_mono_ns``; the driver also applies its own staleness limit.
    ``action`` STOP is the twin's active stop on a fault: the driver halts at once and only
    the operator's resume re-arms it.
    """

    SCHEMA_ID: ClassVar[int] = 3
    VERSION: ClassVar[int] = 2
    LAYOUT: ClassVar = (
        ("q", "d", 6),
        ("request_seq", "Q", 1),  # seq of the JointRequest this approves
        ("valid_for_s", "d", 1),
        ("action", "B", 1),  # ApprovalAction
    )
    q: tuple[float, ...]
    request_seq: int = 0
    valid_for_s: float = 0.03
    action: int = ApprovalAction.MOVE


@dataclass(frozen=True)
class OperatorCommand(Message):
    """An explicit operator command to a driver (see :class:`OperatorOp`)."""

    SCHEMA_ID: ClassVar[int] = 4
    VERSION: ClassVar[int] = 2  # 2: the value field (SET_SCALE's argument)
    LAYOUT: ClassVar = (("op", "H", 1), ("operator", "s", 32), ("value", "d", 1))
    op: int
    operator: str = ""
    value: float = 0.0  # the op's argument (SET_SCALE: the scale); 0 for the ops that take none


@dataclass(frozen=True)
class Event(Message):
    """An event, warning or error from any node (errors, stops, recoveries)."""

    SCHEMA_ID: ClassVar[int] = 5
    LAYOUT: ClassVar = (
        ("severity", "B", 1),
        ("code", "i", 1),
        ("kind", "s", 32),  # stable machine-readable code, e.g. "ROBOT_ERROR", "STALE_COMMAND"
        ("text", "s", TEXT_BYTES),  # a sentence for people
    )
    severity: int
    code: int
    kind: str
    text: str


@dataclass(frozen=True)
class GateVerdict(Message):
    """Summary of one gate decision (for logging and the operator's display)."""

    SCHEMA_ID: ClassVar[int] = 6
    VERSION: ClassVar[int] = 2
    LAYOUT: ClassVar = (
        ("request_seq", "Q", 1),
        ("ok", "B", 1),
        ("min_clearance_m", "d", 1),
        ("surface_angle_deg", "d", 1),  # -1 when the tool does not cross the kidney surface
        ("check_time_s", "d", 1),
        ("reasons", "s", TEXT_BYTES),  # comma-separated reason codes
    )
    request_seq: int
    ok: int
    min_clearance_m: float
    surface_angle_deg: float
    check_time_s: float
    reasons: str


@dataclass(frozen=True)
class TwinStatus(Message):
    """The twin loop's state, a few times a second (what an operator console shows)."""

    SCHEMA_ID: ClassVar[int] = 7
    VERSION: ClassVar[int] = 2  # 2: follow and scale
    LAYOUT: ClassVar = (
        ("stage", "s", 16),  # waiting, homing, teleop
        ("blocked", "s", 32),  # the blocking cause's code, "" when approving
        ("detail", "s", TEXT_BYTES),  # the cause's sentence
        ("phase", "s", 16),  # teleoperation phase (free, rcm)
        ("approvals", "Q", 1),
        ("rejections", "Q", 1),
        ("stops", "Q", 1),
        ("rejected_records", "Q", 1),
        ("follow", "s", 16),  # the follow mode's state (disabled, aligning, following, clutched, fault)
        ("scale", "d", 1),  # the follow mode's motion scale
    )
    stage: str
    blocked: str
    detail: str
    phase: str
    approvals: int = 0
    rejections: int = 0
    stops: int = 0
    rejected_records: int = 0
    follow: str = ""
    scale: float = 1.0


@dataclass(frozen=True)
class FalconState(Message):
    """Falcon grip state at 1 kHz: device frame and mapped into the robot workspace."""

    SCHEMA_ID: ClassVar[int] = 10
    LAYOUT: ClassVar = (
        ("position_device_m", "d", 3),
        ("position_workspace_m", "d", 3),
        ("velocity_workspace_m_s", "d", 3),
        ("buttons", "B", 1),  # bit i = button i held
        ("pressed", "B", 1),  # bit i = button i went down since the previous message
        ("released", "B", 1),  # bit i = button i went up since the previous message
        ("homing", "B", 1),  # FalconHoming bits, per arm
        ("cycle", "I", 1),  # device loop cycle counter
    )
    position_device_m: tuple[float, ...]
    position_workspace_m: tuple[float, ...]
    velocity_workspace_m_s: tuple[float, ...]
    buttons: int
    pressed: int
    released: int
    homing: int
    cycle: int = 0


@dataclass(frozen=True)
class FalconForce(Message):
    """Force command for the Falcon, newtons, in the robot workspace frame
    (the driver maps it back to the device frame)."""

    SCHEMA_ID: ClassVar[int] = 11
    LAYOUT: ClassVar = (("force_workspace_n", "d", 3),)
    force_workspace_n: tuple[float, ...]


class GuidanceMode(IntEnum):
    """What the Falcon driver renders from a :class:`HapticGuidance`."""

    OFF = 0  # no guidance force
    FIELD = 1  # the named field at anchor_tip_m + scale * (grip - anchor_grip_m)
    HOLD = 2  # a spring of hold_stiffness_n_per_m toward anchor_grip_m (the clutch point), at most hold_max_n


_GUIDANCE_MODES = frozenset(int(m) for m in GuidanceMode)
_HEX64 = re.compile("[0-9a-f]{64}")

#: the largest relative scale a :class:`HapticGuidance` may carry (tip metres per grip metre)
GUIDANCE_MAX_SCALE = 10.0
#: the stiffest hold spring a :class:`HapticGuidance` may ask for, N/m
GUIDANCE_MAX_HOLD_N_PER_M = 2000.0
#: the largest hold force a :class:`HapticGuidance` may ask for, N (the Falcon's maximum)
GUIDANCE_MAX_HOLD_N = 8.0


@dataclass(frozen=True)
class HapticGuidance(Message):
    """The twin tells the Falcon driver how to render the guidance itself, every device cycle.

    ``field_hash`` names the baked field by its content hash
    (:func:`haptics.field_file.baked_content_hash`, 64 hex digits; the driver renders nothing
    for a hash it does not hold). In ``FIELD`` mode the field is evaluated at
    ``anchor_tip_m + scale * (grip - anchor_grip_m)``, ``grip`` being the grip mapped into the
    workspace as in :attr:`FalconState.position_workspace_m`; today's absolute mapping is
    anchors at zero and scale 1. Stale like :class:`FalconForce` (the driver's force staleness
    limit). Newtons come out in the robot frame and are mapped back to the device like a
    :class:`FalconForce`, to which they are added."""

    SCHEMA_ID: ClassVar[int] = 12
    LAYOUT: ClassVar = (
        ("field_hash", "s", 64),
        ("mode", "B", 1),  # GuidanceMode
        ("anchor_grip_m", "d", 3),  # workspace frame: the mapped grip at engagement (or the clutch point)
        ("anchor_tip_m", "d", 3),  # robot base frame: the tip (target) at engagement
        ("scale", "d", 1),  # tip metres per mapped grip metre, (0, GUIDANCE_MAX_SCALE]
        ("hold_stiffness_n_per_m", "d", 1),  # HOLD: spring toward anchor_grip_m, [0, GUIDANCE_MAX_HOLD_N_PER_M]
        ("hold_max_n", "d", 1),  # HOLD: the spring's force at most this, [0, GUIDANCE_MAX_HOLD_N]
    )
    field_hash: str
    mode: int
    anchor_grip_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    anchor_tip_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    hold_stiffness_n_per_m: float = 0.0
    hold_max_n: float = 0.0

    def validate(self) -> None:
        super().validate()
        if self.mode not in _GUIDANCE_MODES:
            raise WireError("bad_field", f"HapticGuidance.mode {self.mode!r} is not a GuidanceMode")
        if self.field_hash and _HEX64.fullmatch(self.field_hash) is None:
            raise WireError("bad_field", "HapticGuidance.field_hash must be 64 lower-case hex digits (or empty)")
        if not 0.0 < self.scale <= GUIDANCE_MAX_SCALE:
            raise WireError("bad_field", f"HapticGuidance.scale must be in (0, {GUIDANCE_MAX_SCALE}], got {self.scale}")
        if not 0.0 <= self.hold_stiffness_n_per_m <= GUIDANCE_MAX_HOLD_N_PER_M:
            raise WireError(
                "bad_field",
                f"HapticGuidance.hold_stiffness_n_per_m must be in [0, {GUIDANCE_MAX_HOLD_N_PER_M}] N/m, "
                f"got {self.hold_stiffness_n_per_m}",
            )
        if not 0.0 <= self.hold_max_n <= GUIDANCE_MAX_HOLD_N:
            raise WireError(
                "bad_field", f"HapticGuidance.hold_max_n must be in [0, {GUIDANCE_MAX_HOLD_N}] N, got {self.hold_max_n}"
            )


SCHEMAS: dict[int, type[Message]] = {}
for _cls in (
    RobotState,
    JointRequest,
    ApprovedCommand,
    OperatorCommand,
    Event,
    GateVerdict,
    TwinStatus,
    FalconState,
    FalconForce,
    HapticGuidance,
):
    if _cls.SCHEMA_ID in SCHEMAS:
        raise RuntimeError(f"duplicate schema id {_cls.SCHEMA_ID}")
    SCHEMAS[_cls.SCHEMA_ID] = _cls


# --------------------------------------------------------------------------- records


class RecordFlags(IntFlag):
    """Header flags (authenticated with the record)."""

    INSECURE_NETWORK = 1  # sent by a node running with --insecure-network
    SYNCED_TIME = 2  # the stamp is in the synced time base (drivers.clock), else the sender machine's CLOCK_MONOTONIC


_SYNCED_TIME = int(RecordFlags.SYNCED_TIME)


def time_base_of(flags: int) -> _clock.TimeBase:
    """The time base a record's (or header's) ``flags`` say its stamp is in."""
    return _clock.TimeBase.SYNCED if int(flags) & _SYNCED_TIME else _clock.TimeBase.MONOTONIC


_process_flags = 0


def set_process_flags(flags: int) -> None:
    """Flags that every :class:`Encoder` of this process sets in every record from now on.

    A node started with ``--insecure-network`` sets :attr:`RecordFlags.INSECURE_NETWORK` here
    (:func:`drivers.bus_config.bus_from_args`), so every record it sends says so."""
    global _process_flags
    _process_flags = int(RecordFlags(flags))


def process_flags() -> int:
    """The flags :func:`set_process_flags` set (0 by default)."""
    return _process_flags


@dataclass(frozen=True)
class Header:
    """The header fields of a record, parsed but NOT verified (:func:`peek_header`)."""

    schema_id: int
    version: int
    flags: int
    sender_id: int
    session_id: int
    seq: int
    t_mono_ns: int


#: The message type of a :class:`Record` (a :class:`Decoder` of one schema gives records of that schema).
M = TypeVar("M", bound=Message)
M_co = TypeVar("M_co", bound=Message, covariant=True)


@dataclass(frozen=True)
class Record(Generic[M_co]):
    """A decoded, verified record: header fields plus the message."""

    schema_id: int
    version: int
    sender_id: int
    session_id: int
    seq: int
    t_mono_ns: int
    message: M_co
    flags: int = 0

    def age_s(self, now_ns: int | None = None) -> float:
        return ((_clock.stamp_ns() if now_ns is None else now_ns) - self.t_mono_ns) * 1e-9

    @property
    def time_base(self) -> _clock.TimeBase:
        """The time base of ``t_mono_ns`` (the header's :attr:`RecordFlags.SYNCED_TIME`)."""
        return time_base_of(self.flags)

    @property
    def stream(self) -> tuple[int, int]:
        """The (sender_id, session_id) pair that a replay check follows."""
        return (self.sender_id, self.session_id)


def sender_id_for(name: str) -> int:
    """A stable 32-bit sender id for a node name."""
    return zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF


def new_session_id() -> int:
    """A random, non-zero 64-bit session id."""
    while True:
        sid = secrets.randbits(64)
        if sid:
            return sid


def encode(
    message: Message,
    key: AuthKey,
    sender_id: int,
    session_id: int,
    seq: int,
    t_mono_ns: int | None = None,
    flags: int = 0,
    time_base: _clock.TimeBase | None = None,
    payload: bytes | None = None,
) -> bytes:
    """Encode and tag one record. Raises :class:`WireError` for a message that cannot go on the wire.

    ``t_mono_ns`` None: now on this process's stamp clock (:func:`drivers.clock.stamp_ns`).
    ``time_base`` (None: this process's) sets :attr:`RecordFlags.SYNCED_TIME`; a given
    ``t_mono_ns`` must be in that base. ``payload``: ``message.pack_payload()`` if the caller
    has it already (an :class:`Encoder` sending the same message object again)."""
    if not isinstance(message, Message):
        raise WireError("bad_type", f"not a wire message: {type(message).__name__}")
    if not isinstance(key, AuthKey):
        raise WireError("no_key", "records are tagged with the deployment key: pass an AuthKey")
    c = _clock.process_clock()
    t = c.stamp_ns() if t_mono_ns is None else int(t_mono_ns)
    synced = c.synced if time_base is None else time_base is _clock.TimeBase.SYNCED
    # plain ints: IntFlag arithmetic costs microseconds per record
    flags = (int(flags) & ~_SYNCED_TIME) | (_SYNCED_TIME if synced else 0)
    try:
        header = HEADER.pack(
            MAGIC, message.SCHEMA_ID, message.VERSION, flags & 0xFF, 0, sender_id & 0xFFFFFFFF, session_id, seq, t
        )
    except struct.error as exc:
        raise WireError("bad_header", f"header field out of range: {exc}") from exc
    body = header + (message.pack_payload() if payload is None else payload)
    return body + key.tag(body)


BAD_TAG_TEXT = "record tag does not verify: not signed with this deployment's key, or altered"


def tag_verifies(data: bytes, key: AuthKey) -> bool:
    """Whether ``data`` (a whole record) carries a valid tag: the first check of :func:`decode`, alone
    (about 2 us), for a consumer that drops a forged flood without building an exception per record."""
    return len(data) > TAG_BYTES and key.verify(data[:-TAG_BYTES], data[-TAG_BYTES:])


def peek_header(data: bytes | bytearray | memoryview) -> Header | None:
    """The header of a wire-format-2 record WITHOUT verifying it (None if it is not one).

    Only for cheap pre-filtering (flood control); nothing may be acted on before :func:`decode`."""
    if len(data) < HEADER.size + TAG_BYTES:
        return None
    magic, schema_id, version, flags, _res, sender, session, seq, t_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        return None
    return Header(schema_id, version, flags, sender, session, seq, t_ns)


@overload
def decode(
    data: bytes | bytearray | memoryview, key: AuthKey, expect: None = None, *, tag_checked: bool = False
) -> Record[Message]: ...
@overload
def decode(
    data: bytes | bytearray | memoryview, key: AuthKey, expect: type[M], *, tag_checked: bool = False
) -> Record[M]: ...
def decode(
    data: bytes | bytearray | memoryview,
    key: AuthKey,
    expect: type[Message] | None = None,
    *,
    tag_checked: bool = False,
) -> Record[Message]:
    """Verify and decode one record; raises :class:`WireError` naming what was wrong. ``tag_checked``:
    :func:`tag_verifies` passed on these very bytes (immutable ``bytes`` only), so it is not run twice."""
    immutable = type(data) is bytes  # tag_checked holds only for bytes (a buffer may have changed since)
    data = data if isinstance(data, bytes) else bytes(data)
    if len(data) >= 2 and struct.unpack_from("<H", data)[0] == MAGIC_V1:
        raise WireError(
            "old_wire_version",
            "record is in wire format 1 (unauthenticated, pcnl-twin 0.1); "
            "this node speaks wire format 2 only: upgrade the sender",
        )
    if len(data) < HEADER.size + TAG_BYTES:
        raise WireError("short", f"record of {len(data)} bytes is shorter than header + tag")
    body, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
    magic, schema_id, version, flags, _res, sender, session, seq, t_ns = HEADER.unpack_from(body)
    if magic != MAGIC:
        raise WireError("bad_magic", f"record magic 0x{magic:04x} is not 0x{MAGIC:04x}")
    if not (tag_checked and immutable) and not key.verify(body, tag):
        raise WireError("bad_tag", BAD_TAG_TEXT)
    cls = SCHEMAS.get(schema_id)
    if cls is None:
        raise WireError("unknown_schema", f"unknown schema id {schema_id}")
    if expect is not None and cls is not expect:
        raise WireError("wrong_schema", f"expected {expect.__name__}, got {cls.__name__}")
    if version != cls.VERSION:
        raise WireError("bad_version", f"{cls.__name__} version {version} is not the supported {cls.VERSION}")
    try:
        msg = cls.unpack_payload(body[HEADER.size :])
    except WireError:
        raise
    except Exception as exc:  # a decoder never lets an unexpected error escape as something else
        raise WireError("bad_payload", f"{cls.__name__}: {exc}") from exc
    return Record(schema_id, version, sender, session, seq, t_ns, msg, flags)


class Encoder:
    """Per-sender encoder: one random session per encoder, records numbered from 1 and tagged.

    Every record carries ``flags`` (:class:`RecordFlags`), the process flags
    (:func:`set_process_flags`) and the process's time base (:mod:`drivers.clock`); a stamp
    passed to :meth:`encode` must come from :func:`drivers.clock.stamp_ns`."""

    def __init__(self, sender: str | int, key: AuthKey, flags: int = 0):
        if not isinstance(key, AuthKey):
            raise WireError("no_key", "an Encoder needs the deployment key (drivers.auth.AuthKey)")
        self.sender_id = sender if isinstance(sender, int) else sender_id_for(sender)
        self.session_id = new_session_id()
        self.flags = int(flags)
        self._key = key
        self._seq = 0
        self._lock = threading.Lock()
        self._last: dict[int, tuple[Message, bytes]] = {}  # per schema: the last message sent, its payload

    def encode(self, message: Message, t_mono_ns: int | None = None) -> bytes:
        """Number, stamp and tag ``message``. Messages are frozen: the same object sent again (a
        loop's unchanged guidance, a zero force) reuses its checked payload."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        last = self._last.get(message.SCHEMA_ID)
        payload = last[1] if last is not None and last[0] is message else None
        data = encode(
            message,
            self._key,
            self.sender_id,
            self.session_id,
            seq,
            t_mono_ns,
            self.flags | _process_flags,
            None,
            payload,
        )
        if payload is None:
            self._last[message.SCHEMA_ID] = (message, data[HEADER.size : -TAG_BYTES])
        return data

    @property
    def last_seq(self) -> int:
        return self._seq


class Decoder(Generic[M]):
    """Verifies and decodes records of one expected schema, counting rejects and sequence gaps.

    ``decode`` returns ``None`` for a rejected record (and counts it under its
    reason in ``rejected``); ``last_error`` holds the latest rejection's text.
    Gaps in a stream's sequence numbers are counted in ``missed``. Order, replay
    and stamp rules are :class:`drivers.guard.StreamGuard`'s.
    """

    @overload
    def __init__(self: Decoder[Message], expect: None, key: AuthKey) -> None: ...
    @overload
    def __init__(self: Decoder[M], expect: type[M], key: AuthKey) -> None: ...
    def __init__(self, expect: type[M] | None, key: AuthKey) -> None:
        if not isinstance(key, AuthKey):
            raise WireError("no_key", "a Decoder needs the deployment key (drivers.auth.AuthKey)")
        self.expect = expect
        self._key = key
        self.accepted = 0
        self.rejected: dict[str, int] = {}
        self.missed = 0
        self.last_error: str | None = None
        self._last_seq: dict[tuple[int, int], int] = {}
        self._lock = threading.Lock()

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def count_reject(self, reason: str, text: str) -> None:
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.last_error = text

    def tag_verifies(self, data: bytes) -> bool:
        """True if ``data``'s tag verifies; else the record is counted as rejected (``bad_tag``), as
        :meth:`decode` would count it."""
        if tag_verifies(data, self._key):
            return True
        self.count_reject("bad_tag", BAD_TAG_TEXT)
        return False

    def decode(self, data: bytes | bytearray | memoryview, *, tag_checked: bool = False) -> Record[M] | None:
        """The record, or None (counted under its reason); ``tag_checked``: :meth:`tag_verifies` passed on
        these very bytes."""
        try:
            rec = decode(data, self._key, self.expect, tag_checked=tag_checked)
        except WireError as exc:
            self.count_reject(exc.reason, str(exc))
            return None
        with self._lock:
            self.accepted += 1
            prev = self._last_seq.get(rec.stream)
            if prev is not None and rec.seq > prev + 1:
                self.missed += rec.seq - prev - 1
            if prev is None or rec.seq > prev:
                if prev is None and len(self._last_seq) >= 256:
                    self._last_seq.clear()  # bounded memory: many sessions only after many restarts
                self._last_seq[rec.stream] = rec.seq
        # decode() checked the schema: a Decoder[M] only returns records of M (of any Message when expect is None)
        return cast("Record[M]", rec)
