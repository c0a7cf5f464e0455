"""The mock Meca500's command table: one command line in, its replies out.

:func:`handle_line` parses a line (``Name`` or ``Name(a,b,...)``, numbers only), looks the name
up in :data:`COMMANDS` (case-insensitive, as on the robot) and answers a malformed line, an
unknown name or bad arguments with the robot's error reply (``[1001]``, ``[1002]``, ``[1003]``;
a refused ``SetCheckpoint`` is also discarded with ``[3040]``). Most commands are rows of small
tables: :data:`GETTERS` (a reply built from the state), :data:`ACKNOWLEDGED` (a reply built from
the one argument), :data:`QUEUED_SETTINGS` (a ranged setting, queued behind the motion once
activated) and :data:`IGNORED_SETTINGS` (accepted, argument count checked); the commands that
change the robot's state are the functions below them.

Handlers take the :class:`~drivers.meca500.mock.server.MockMeca500` (its ``arm`` and its
monitoring settings), the arguments (finite floats) and ``out``, the list of messages to send.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING

from .motion import Motion
from .pose import DEG_PER_RAD, N_JOINTS, pose_from_joints

if TYPE_CHECKING:
    from .server import MockMeca500

FIRMWARE = "10.3.0"
SERIAL = "M500-MOCK-0001"

# Optional real-time codes the mock can stream (SetRealTimeMonitoring).
RT_TARGET_JOINT_VEL = 2202
RT_JOINT_POS = 2210
RT_CART_POS = 2211
RT_JOINT_VEL = 2212
OPTIONAL_RT = {RT_TARGET_JOINT_VEL, RT_JOINT_POS, RT_CART_POS, RT_JOINT_VEL}

Handler = Callable[["MockMeca500", list, list], None]


class MockError(Exception):
    """A command the mock rejects; ``code`` is the Meca500 error code it replies with."""

    def __init__(self, code: int, text: str):
        super().__init__(text)
        self.code = code
        self.text = text


# ---------------------------------------------------------------------- message text


def robot_time_us() -> int:
    """The robot's timestamp: microseconds of CLOCK_MONOTONIC (like the robot's "since robot boot")."""
    return time.monotonic_ns() // 1000


def _values(values) -> str:
    return ",".join(f"{v:.6f}" for v in values)


def _degrees(rad) -> str:
    return _values(v * DEG_PER_RAD for v in rad)


def _pose(m: MockMeca500) -> str:
    return _values(pose_from_joints(m.arm.kin, m.arm.q))


def status_message(status: tuple[int, ...]) -> str:
    return "[2007][" + ",".join(str(v) for v in status) + "]"


def _rt_codes_message(m: MockMeca500) -> str:
    return "[2117][" + ",".join(str(c) for c in sorted(m.rt_enabled)) + "]"


def monitoring_messages(m: MockMeca500) -> list[str]:
    """One cycle of the real-time monitoring stream: 2200, 2201, the optional codes enabled, 2230."""
    ts = robot_time_us()
    jd = _degrees(m.arm.q)
    pose = _pose(m)
    msgs = [f"[2200][{ts},{jd}]", f"[2201][{ts},{pose}]"]
    vd = _degrees(m.arm.qd)
    if RT_TARGET_JOINT_VEL in m.rt_enabled:
        msgs.append(f"[2202][{ts},{vd}]")
    if RT_JOINT_POS in m.rt_enabled:
        msgs.append(f"[2210][{ts},{jd}]")
    if RT_CART_POS in m.rt_enabled:
        msgs.append(f"[2211][{ts},{pose}]")
    if RT_JOINT_VEL in m.rt_enabled:
        msgs.append(f"[2212][{ts},{vd}]")
    msgs.append(f"[2230][{ts}]")
    return msgs


# ---------------------------------------------------------------------- argument checks


def _arity(args, *allowed: int) -> None:
    if len(args) not in allowed:
        want = " or ".join(str(a) for a in allowed)
        raise MockError(1003, f"Argument error: {len(args)} arguments given, {want} expected.")


def _in_range(args, lo: float, hi: float, what: str) -> float:
    _arity(args, 1)
    if not lo <= args[0] <= hi:
        raise MockError(1003, f"Argument error: {what} {args[0]} not in [{lo}, {hi}].")
    return args[0]


def _joint_index(args) -> int:
    _arity(args, 1)
    n = int(args[0])
    if n != args[0] or not 1 <= n <= N_JOINTS:
        raise MockError(1003, f"Argument error: joint number {args[0]} not in 1..{N_JOINTS}.")
    return n - 1


def _require_not_in_error_and_activated(m: MockMeca500) -> None:
    if m.arm.error:
        raise MockError(1011, "The robot is in error.")
    if not m.arm.activated:
        raise MockError(1005, "The robot is not activated.")


def _require_motion_ok(m: MockMeca500) -> None:
    _require_not_in_error_and_activated(m)
    if not m.arm.homed:
        raise MockError(1006, "The robot is not homed.")


# ---------------------------------------------------------------------- tables

#: Commands answered with one line built from the state; their arguments are not looked at.
GETTERS: Mapping[str, Callable[[MockMeca500], str]] = MappingProxyType(
    {
        "GetRobotSerial": lambda m: f"[2083][{SERIAL}]",
        "GetFwVersionFull": lambda m: f"[2082][{FIRMWARE}.1-mock]",
        "GetFwVersion": lambda m: f"[2081][v{FIRMWARE}]",
        "GetProductType": lambda m: "[2084][Meca500]",
        "GetRealTimeMonitoring": _rt_codes_message,
        "GetMonitoringInterval": lambda m: f"[2116][{m.monitoring_interval_s:.6f}]",
        "GetStatusRobot": lambda m: status_message(m.arm.status_tuple()),
        "GetRtTargetJointPos": lambda m: f"[2200][{robot_time_us()},{_degrees(m.arm.q)}]",
        "GetRtJointPos": lambda m: f"[2210][{robot_time_us()},{_degrees(m.arm.q)}]",
        "GetRtJointVel": lambda m: f"[2212][{robot_time_us()},{_degrees(m.arm.qd)}]",
        "GetRtTargetJointVel": lambda m: f"[2202][{robot_time_us()},{_degrees(m.arm.qd)}]",
        "GetRtTargetCartPos": lambda m: f"[2201][{robot_time_us()},{_pose(m)}]",
        "GetRtCartPos": lambda m: f"[2211][{robot_time_us()},{_pose(m)}]",
        "GetJoints": lambda m: f"[2026][{_degrees(m.arm.q)}]",
        "GetPose": lambda m: f"[2027][{_pose(m)}]",
        "GetJointVel": lambda m: f"[2152][{m.arm.joint_vel_pct:.6f}]",
        "GetBlending": lambda m: f"[2150][{m.arm.blending_pct:.6f}]",
        "GetVelTimeout": lambda m: f"[2159][{m.arm.vel_timeout_s:.6f}]",
    }
)

#: One-argument commands answered with one line built from that argument.
ACKNOWLEDGED: Mapping[str, Callable[[float], str]] = MappingProxyType(
    {
        "SyncCmdQueue": lambda v: f"[2097][{int(v)}]",
        "ConnectionWatchdog": lambda v: "[2177][1]",
        "SetEob": lambda v: "[2054][End of block is enabled.]" if v else "[2055][End of block is disabled.]",
        "SetEom": lambda v: "[2052][End of movement is enabled.]" if v else "[2053][End of movement is disabled.]",
    }
)


@dataclass(frozen=True)
class QueuedSetting:
    """A setting of the arm (``attribute``) in ``[low, high]``; ``what`` names it in the error text."""

    attribute: str
    low: float
    high: float
    what: str


#: Settings queued behind the motion while activated (applied at once otherwise); no reply.
QUEUED_SETTINGS: Mapping[str, QueuedSetting] = MappingProxyType(
    {
        "SetJointVel": QueuedSetting("joint_vel_pct", 0.001, 100.0, "joint velocity %"),
        "SetJointAcc": QueuedSetting("joint_acc_pct", 0.001, 150.0, "joint acceleration %"),
        "SetBlending": QueuedSetting("blending_pct", 0.0, 100.0, "blending %"),
        "SetVelTimeout": QueuedSetting("vel_timeout_s", 0.001, 1.0, "velocity timeout s"),
    }
)

#: Settings the mock accepts (with this many arguments) and ignores; no reply.
IGNORED_SETTINGS: Mapping[str, tuple[int, ...]] = MappingProxyType(
    {
        "SetRtc": (1,),
        "SetCartLinVel": (1,),
        "SetCartAngVel": (1,),
        "SetCartAcc": (1,),
        "SetAutoConf": (1,),
        "SetAutoConfTurn": (1,),
        "SetConf": (3,),
        "SetConfTurn": (1,),
        "SetTrf": (6,),
        "SetWrf": (6,),
        "SetJointVelLimit": (1,),
    }
)


def _getter(build: Callable[[MockMeca500], str]) -> Handler:
    def handler(m, args, out):
        out.append(build(m))

    return handler


def _acknowledged(build: Callable[[float], str]) -> Handler:
    def handler(m, args, out):
        _arity(args, 1)
        out.append(build(args[0]))

    return handler


def _queued_setting(setting: QueuedSetting) -> Handler:
    def handler(m, args, out):
        value = _in_range(args, setting.low, setting.high, setting.what)
        if m.arm.activated:
            m.arm.queue.append(("set", setting.attribute, value))
        else:
            setattr(m.arm, setting.attribute, value)

    return handler


def _ignored_setting(arity: tuple[int, ...]) -> Handler:
    def handler(m, args, out):
        _arity(args, *arity)

    return handler


# ---------------------------------------------------------------------- the other commands

_HANDLERS: dict[str, Handler] = {}


def _command(name: str) -> Callable[[Handler], Handler]:
    def register(handler: Handler) -> Handler:
        _HANDLERS[name] = handler
        return handler

    return register


def _joint_limits_reply(code: int) -> Handler:
    def handler(m, args, out):
        i = _joint_index(args)
        lim = m.arm.limits
        out.append(f"[{code}][{i + 1},{lim.lower[i] * DEG_PER_RAD:.6f},{lim.upper[i] * DEG_PER_RAD:.6f}]")

    return handler


_HANDLERS["GetModelJointLimits"] = _joint_limits_reply(2113)
_HANDLERS["GetJointLimits"] = _joint_limits_reply(2090)


@_command("SetRealTimeMonitoring")
def _set_real_time_monitoring(m, args, out):
    codes = {int(a) for a in args}
    m.rt_enabled = codes & OPTIONAL_RT
    out.append(_rt_codes_message(m))


@_command("SetMonitoringInterval")
def _set_monitoring_interval(m, args, out):
    _arity(args, 1)
    if not 0.001 <= args[0] <= 1.0:
        raise MockError(1003, f"Argument error: monitoring interval {args[0]} s not in [0.001, 1].")
    m.monitoring_interval_s = args[0]
    out.append(f"[2116][{m.monitoring_interval_s:.6f}]")


@_command("SetCtrlPortMonitoring")
def _set_ctrl_port_monitoring(m, args, out):
    _arity(args, 1)
    out.append(f"[2096][{int(args[0])}]")
    m.set_ctrl_port_monitoring(bool(args[0]))


@_command("ActivateRobot")
def _activate_robot(m, args, out):
    arm = m.arm
    if arm.error:
        raise MockError(1011, "The robot is in error.")
    if arm.activated:
        out.append("[2000][Motors already activated.]")
        return
    if arm.activating_at is None:
        arm.activating_at = time.monotonic() + arm.activation_s


@_command("DeactivateRobot")
def _deactivate_robot(m, args, out):
    arm = m.arm
    arm.activating_at = arm.homing_at = None
    arm.home_after_activation = False
    arm.discard_queue(out)
    arm.hard_stop()
    arm.activated = arm.homed = False
    arm.paused = False
    out.append("[2004][Motors deactivated.]")


@_command("Home")
def _home(m, args, out):
    """Homing; sent while ActivateRobot is still under way it waits for the activation (as
    ``Robot.ActivateAndHome()`` relies on): ``[2000]`` + as=1 push first, then ``[2002]`` + hs=1."""
    arm = m.arm
    if arm.error:
        raise MockError(1011, "The robot is in error.")
    if not arm.activated and arm.activating_at is not None:
        arm.home_after_activation = True
        return
    if not arm.activated:
        raise MockError(1005, "The robot is not activated.")
    if arm.homed:
        out.append("[2003][Homing already done.]")
        return
    if arm.homing_at is None:
        arm.homing_at = time.monotonic() + arm.homing_s


@_command("PauseMotion")
def _pause_motion(m, args, out):
    m.arm.paused = True
    m.arm.stop_velocity_motion()
    out.append("[2042][Motion paused.]")


@_command("ResumeMotion")
def _resume_motion(m, args, out):
    arm = m.arm
    if arm.error:
        raise MockError(1011, "The robot is in error.")
    if arm.safety_stop:
        raise MockError(1040, "Command failed: a safety stop condition is active.")
    if not arm.activated:
        raise MockError(1005, "The robot is not activated.")
    arm.paused = False
    arm.clearing = False  # a cleared motion still decelerating ends by itself (its deadline passed)
    out.append("[2043][Motion resumed.]")


@_command("ClearMotion")
def _clear_motion(m, args, out):
    arm = m.arm
    arm.discard_queue(out)
    if arm.active is not None:
        arm.active = Motion("vel", vel=[0.0] * N_JOINTS, deadline=0.0)  # decelerate to rest
        arm.clearing = True  # then forget it, even while paused: the end of block follows
    arm.paused = True
    out.append("[2044][The motion was cleared.]")


@_command("ResetError")
def _reset_error(m, args, out):
    arm = m.arm
    if not arm.error:
        out.append("[2006][There was no error to reset.]")
        return
    arm.error = False
    arm.error_code = 0
    arm.pending_error_message = None
    out.append("[2005][The error was reset.]")


@_command("ActivateSim")
def _activate_sim(m, args, out):
    _arity(args, 0, 1)
    if m.arm.activated:
        raise MockError(1026, "The robot must be deactivated.")
    mode = int(args[0]) if args else 1
    if mode not in (1, 2, 3):
        raise MockError(1003, f"Argument error: simulation mode {mode} not in 1..3.")
    m.arm.sim_mode = mode
    out.append("[2045][The simulation mode is enabled.]")


@_command("DeactivateSim")
def _deactivate_sim(m, args, out):
    if m.arm.activated:
        raise MockError(1026, "The robot must be deactivated.")
    m.arm.sim_mode = 0
    out.append("[2046][The simulation mode is disabled.]")


@_command("MoveJoints")
def _move_joints(m, args, out):
    _arity(args, N_JOINTS)
    _require_motion_ok(m)
    q = [math.radians(a) for a in args]
    bad = m.arm.limit_violation(q)
    if bad:
        m.arm.enter_error(1007, bad, out)
        return
    m.arm.queue.append(("move", Motion("joints", targets=[q])))


@_command("MoveJointsRel")
def _move_joints_rel(m, args, out):
    _arity(args, N_JOINTS)
    _require_motion_ok(m)
    m.arm.queue.append(("rel", [math.radians(a) for a in args]))


@_command("MovePose")
def _move_pose(m, args, out):
    _arity(args, N_JOINTS)
    _require_motion_ok(m)
    m.arm.queue.append(("pose", list(args), False))


@_command("MoveLin")
def _move_lin(m, args, out):
    _arity(args, N_JOINTS)
    _require_motion_ok(m)
    m.arm.queue.append(("pose", list(args), True))


@_command("MoveJointsVel")
def _move_joints_vel(m, args, out):
    _arity(args, N_JOINTS)
    _require_motion_ok(m)
    m.arm.queue.append(("vel", [math.radians(a) for a in args]))


@_command("SetCheckpoint")
def _set_checkpoint(m, args, out):
    _arity(args, 1)
    n = int(args[0])
    if n != args[0] or not 1 <= n <= 8191:
        raise MockError(1003, f"Argument error: checkpoint id {args[0]} not in 1..8191.")
    _require_not_in_error_and_activated(m)
    m.arm.queue.append(("checkpoint", n))


@_command("Delay")
def _delay(m, args, out):
    t = _in_range(args, 0.0, 3600.0, "delay s")
    _require_motion_ok(m)
    m.arm.queue.append(("delay", t))


def _by_lower_case_name(*tables: Mapping[str, Handler]) -> Mapping[str, Handler]:
    merged: dict[str, Handler] = {}
    for table in tables:
        for name, handler in table.items():
            if name.lower() in merged:
                raise RuntimeError(f"the mock Meca500 defines command {name} twice")
            merged[name.lower()] = handler
    return MappingProxyType(merged)


#: Every command the mock knows, by its lower-case name -> handler(mock, args, out).
COMMANDS: Mapping[str, Handler] = _by_lower_case_name(
    {name: _getter(build) for name, build in GETTERS.items()},
    {name: _acknowledged(build) for name, build in ACKNOWLEDGED.items()},
    {name: _queued_setting(setting) for name, setting in QUEUED_SETTINGS.items()},
    {name: _ignored_setting(arity) for name, arity in IGNORED_SETTINGS.items()},
    _HANDLERS,
)


# ---------------------------------------------------------------------- one line


def handle_line(m: MockMeca500, raw: bytes, out: list[str]) -> None:
    """Parse and run one command line (without its NUL); the replies go to ``out``."""
    raw = raw.rstrip(b"\r")
    try:
        line = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        out.append("[1001][Empty command or command unrecognized. - Command: '<non-ASCII bytes>']")
        return
    if line.startswith("-"):
        line = line[1:]
    if not line:
        return  # the client's lone NUL after connecting
    m.received.append((time.monotonic(), line))
    name, args_text = line, None
    if "(" in line:
        if not line.endswith(")") or line.count("(") != 1 or line.count(")") != 1:
            out.append(f"[1002][Syntax error, parenthesis or comma missing. - Command: '{line}']")
            return
        name, args_text = line[:-1].split("(", 1)
        name = name.strip()
    elif ")" in line:
        out.append(f"[1002][Syntax error, parenthesis or comma missing. - Command: '{line}']")
        return
    handler = COMMANDS.get(name.lower())
    if handler is None:
        out.append(f"[1001][Empty command or command unrecognized. - Command: '{line}']")
        return
    args: list[float] = []
    if args_text is not None and args_text.strip():
        for a in args_text.split(","):
            try:
                v = float(a.strip())
            except ValueError:
                out.append(f"[1003][Argument error: {a.strip()!r} is not a number. - Command: '{line}']")
                return
            if not math.isfinite(v):
                out.append(f"[1003][Argument error: {a.strip()!r} is not a finite number. - Command: '{line}']")
                return
            args.append(v)
    try:
        handler(m, args, out)
    except MockError as exc:
        if name.lower() == "setcheckpoint" and args:
            out.append(f"[{exc.code}][{exc.text}]")
            out.append(f"[3040][{int(args[0])}]")
        else:
            out.append(f"[{exc.code}][{exc.text} - Command: '{line}']")
