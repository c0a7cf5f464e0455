"""A mock Meca500 R3 that the official ``mecademicpy`` client cannot tell from a robot.

A TCP server on 127.0.0.1 speaking the Meca500 text protocol as documented in
``shared/reference/meca500-protocol.md`` (verified against mecademicpy 3.0.3):
NUL-framed ASCII ``[code][payload]`` replies, the ``[3000]`` welcome advertising
firmware 10.3, the handshake replies, ``SyncCmdQueue``, ``[2007]`` status pushes on
every flag change, checkpoints (``[3030]``, ``[3040]`` for discarded ones), and the
real-time monitoring stream (2200/2201/2210/2212/2230) on the control port at the
configured interval.

Motion model: each joint moves toward its target under the Meca500 joint speed and
acceleration limits (``ik.params``), scaled by ``SetJointVel``/``SetJointAcc``, in
real time, ticked every ``tick_s``. Velocity mode (``MoveJointsVel``) holds the
commanded velocity for ``SetVelTimeout`` seconds and then decelerates to rest.
A target outside the joint limits (``ik.params.DEFAULT_LIMITS``, the one source of
truth) or an unreachable pose puts the mock in error exactly as the robot does:
the error code, ``[2007]`` with es=1 and pm=1, queue cleared with ``[3040]`` for
queued checkpoints, and every further motion command answered ``[1011]`` until
``ResetError``.

Timestamps are ``time.monotonic_ns() // 1000`` (microseconds since the machine
booted, like the robot's "since robot boot"), so a test on the same machine can
compare them with its own monotonic clock.

Fault injection at run time: :class:`Faults` (reply latency, dropped or frozen
monitoring), :meth:`MockMeca500.drop_connection`, :meth:`MockMeca500.inject_motion_error`,
:meth:`MockMeca500.inject_safety_stop`, ``refuse_connections``; a second control
connection while one is held is always refused with ``[3001]`` as on the robot. For a
mock in another process, :class:`FaultServer` exposes the same switches as one text
line per request on a loopback TCP port.
"""

from __future__ import annotations

import itertools
import json
import math
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ik.kinematics import Meca500
from ik.params import DEFAULT_LIMITS, JOINT_ACCEL_LIMITS_RAD_S2, JOINT_SPEED_LIMITS_RAD_S, JointLimits

FIRMWARE = "10.3.0"
SERIAL = "M500-MOCK-0001"
N = 6
_DEG = 180.0 / math.pi

# Optional real-time codes the mock can stream (SetRealTimeMonitoring).
RT_TARGET_JOINT_VEL = 2202
RT_JOINT_POS = 2210
RT_CART_POS = 2211
RT_JOINT_VEL = 2212
OPTIONAL_RT = {RT_TARGET_JOINT_VEL, RT_JOINT_POS, RT_CART_POS, RT_JOINT_VEL}


class MockError(Exception):
    """A command the mock rejects; ``code`` is the Meca500 error code it replies with."""

    def __init__(self, code: int, text: str):
        super().__init__(text)
        self.code = code
        self.text = text


@dataclass
class Faults:
    """Run-time fault switches (assign attributes from a test at any time).

    ``reply_latency_s``: extra delay before each command is processed (delays its reply).
    ``monitoring``: ``"on"``, ``"drop"`` (no cyclic data at all) or ``"freeze"``
    (cyclic data keeps coming with the same timestamp and values).
    ``refuse_connections``: answer every new connection with ``[3001]`` and close it.
    """

    reply_latency_s: float = 0.0
    monitoring: str = "on"
    refuse_connections: bool = False


@dataclass
class _Motion:
    kind: str  # "joints" | "vel" | "path"
    targets: list = field(default_factory=list)  # list of joint targets (rad) for joints/path
    vel: list = field(default_factory=list)  # rad/s for vel
    deadline: float = 0.0  # monotonic s: velocity command expiry


def _fmt(values) -> str:
    return ",".join(f"{v:.6f}" for v in values)


def _rot_xyz(a: float, b: float, c: float) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rx @ ry @ rz


_FRF_FROM_F6 = np.diag([-1.0, -1.0, 1.0])  # Mecademic's flange frame is MDH frame 6 turned 180 deg about z


def pose_from_joints(kin: Meca500, q_rad) -> tuple[float, ...]:
    """FRF pose in the WRF as the robot reports it: x,y,z mm and mobile XYZ Euler angles deg."""
    t = kin.flange(list(q_rad))
    r = t[:3, :3] @ _FRF_FROM_F6
    b = math.asin(max(-1.0, min(1.0, r[0, 2])))
    if abs(r[0, 2]) < 1.0 - 1e-9:
        a = math.atan2(-r[1, 2], r[2, 2])
        c = math.atan2(-r[0, 1], r[0, 0])
    else:  # gimbal lock: put everything in alpha
        a = math.atan2(r[2, 1], r[1, 1])
        c = 0.0
    p = t[:3, 3] * 1000.0
    return (float(p[0]), float(p[1]), float(p[2]), a * _DEG, b * _DEG, c * _DEG)


def _pose_matrix(pose) -> np.ndarray:
    x, y, z, a, b, c = pose
    m = np.eye(4)
    m[:3, :3] = _rot_xyz(math.radians(a), math.radians(b), math.radians(c)) @ _FRF_FROM_F6.T
    m[:3, 3] = (x / 1000.0, y / 1000.0, z / 1000.0)
    return m


def solve_pose(kin: Meca500, target: np.ndarray, q0, iterations: int = 80, tol_m: float = 1e-6) -> list[float] | None:
    """Damped least-squares IK of MDH frame 6 to the 4x4 ``target`` from ``q0``; None if not reached."""
    q = np.array(q0, dtype=float)
    for _ in range(iterations):
        t = kin.flange(q)
        ep = target[:3, 3] - t[:3, 3]
        re = target[:3, :3] @ t[:3, :3].T
        angle = math.acos(max(-1.0, min(1.0, (np.trace(re) - 1.0) / 2.0)))
        if angle < 1e-9:
            eo = np.zeros(3)
        else:
            axis = np.array([re[2, 1] - re[1, 2], re[0, 2] - re[2, 0], re[1, 0] - re[0, 1]])
            n = np.linalg.norm(axis)
            eo = axis / n * angle if n > 1e-12 else np.zeros(3)
        err = np.concatenate([ep, 0.1 * eo])  # 0.1 m per rad weighting
        if np.linalg.norm(err) < tol_m:
            return [float(v) for v in q]
        jac = np.zeros((6, N))
        h = 1e-6
        for i in range(N):
            dq = q.copy()
            dq[i] += h
            td = kin.flange(dq)
            jac[:3, i] = (td[:3, 3] - t[:3, 3]) / h
            rd = td[:3, :3] @ t[:3, :3].T
            jac[3:, i] = 0.1 * np.array([rd[2, 1] - rd[1, 2], rd[0, 2] - rd[2, 0], rd[1, 0] - rd[0, 1]]) / (2 * h)
        lam = 1e-4
        q = q + jac.T @ np.linalg.solve(jac @ jac.T + lam * np.eye(6), err)
    return None


class MockMeca500:
    """The mock robot. ``start()`` binds 127.0.0.1:``port`` (0 = pick a free port)."""

    def __init__(
        self,
        port: int = 0,
        host: str = "127.0.0.1",
        limits: JointLimits = DEFAULT_LIMITS,
        monitoring_interval_s: float = 0.015,
        activation_s: float = 0.05,
        homing_s: float = 0.05,
        tick_s: float = 0.001,
        record_len: int = 60000,
    ):
        if host != "127.0.0.1":
            raise ValueError(f"the mock Meca500 binds 127.0.0.1 only, not {host!r}")
        self.host = host
        self._req_port = int(port)
        self.limits = limits
        self.faults = Faults()
        self._kin = Meca500()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._server: socket.socket | None = None
        self._client: socket.socket | None = None
        self.port = 0
        self.tick_s = tick_s
        self.activation_s = activation_s
        self.homing_s = homing_s
        self.t0_us = time.monotonic_ns() // 1000
        # robot state (persists across connections)
        self.q = [0.0] * N  # rad
        self.qd = [0.0] * N  # rad/s
        self.activated = self.homed = self.error = self.paused = False
        self.sim_mode = 0
        self.error_code = 0
        self.safety_stop = False
        self.joint_vel_pct = 25.0
        self.joint_acc_pct = 100.0
        self.blending_pct = 100.0
        self.vel_timeout_s = 0.05
        self.monitoring_interval_s = float(monitoring_interval_s)
        self.rt_enabled: set[int] = set()
        self.ctrl_port_monitoring = False
        self.queue: deque = deque()
        self.active: _Motion | None = None
        #: ClearMotion was received: the motion in progress is dropped once the arm is at rest.
        self._clearing = False
        self._activating_at: float | None = None
        #: Home arrived while the activation was under way: homing starts once it completes (as on the robot).
        self._home_after_activation = False
        self._homing_at: float | None = None
        #: (due time, message) of an error message held back by inject_motion_error_status_first
        self._pending_error_message: tuple[float, str] | None = None
        self._last_status: tuple | None = None
        self._next_monitor = 0.0
        self._frozen: list[bytes] | None = None
        self.record: deque = deque(maxlen=record_len)  # (t_mono_s, q tuple rad, qd tuple rad/s)
        self.received: deque = deque(maxlen=2000)  # (t_mono_s, command line), for tests
        self.connections = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "MockMeca500":
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self.host, self._req_port))
        srv.listen(4)
        srv.settimeout(0.1)
        self._server = srv
        self.port = srv.getsockname()[1]
        for target in (self._accept_loop, self._engine_loop):
            t = threading.Thread(target=target, daemon=True, name=f"mock-meca500-{target.__name__}")
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        self.drop_connection()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._server is not None:
            self._server.close()

    def __enter__(self) -> "MockMeca500":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    # ------------------------------------------------------------------ test API

    def joints_deg(self) -> list[float]:
        with self._lock:
            return [v * _DEG for v in self.q]

    def status(self) -> tuple[int, ...]:
        with self._lock:
            return self._status_tuple()

    def motion_record(self, since_s: float = 0.0) -> list[tuple[float, tuple, tuple]]:
        """(t_mono_s, q rad, qd rad/s) per engine tick, oldest first."""
        with self._lock:  # from the newest back: a query of the recent past costs its length, not the record's
            out = list(itertools.takewhile(lambda r: r[0] >= since_s, reversed(self.record)))
        out.reverse()
        return out

    def drop_connection(self) -> None:
        """Sudden disconnect: the socket is shut down without any message."""
        with self._lock:
            c = self._client
            self._client = None
        if c is not None:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
            with self._lock:
                self._on_connection_lost()

    def inject_motion_error(self, code: int = 3005, text: str = "Motion error (injected).") -> None:
        """The robot faults during motion: hard stop, error state until ResetError."""
        with self._lock:
            out: list[str] = []
            self._enter_error(code, text, out)
            self._send_locked(out)

    def inject_motion_error_status_first(self, code: int = 3005, text: str = "Motion error (injected).", delay_s: float = 0.02) -> None:
        """A motion error reported status first: the ``[2007]`` push with es=1 goes out at once, the
        ``[code][text]`` message ``delay_s`` later (unless the error was reset in between).

        The robot reports errors on two channels that a client may see in either order; this is the
        order in which a client that takes the code at the first sign of the error finds none."""
        if not delay_s >= 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s}")
        with self._lock:
            out: list[str] = []
            self.error = True
            self.error_code = code
            self.paused = True
            self._hard_stop()
            self._discard_queue(out)
            self._send_locked(out)  # the status push (es=1), before any error message
            self._pending_error_message = (time.monotonic() + delay_s, f"[{code}][{text}]")

    def inject_safety_stop(self, active: bool = True) -> None:
        """A PStop1 safety stop (3069): motion stops and pauses; released with active=False."""
        with self._lock:
            out: list[str] = [f"[3069][{1 if active else 0}]"]
            self.safety_stop = active
            if active:
                self._hard_stop()
                self.paused = True
            self._send_locked(out)

    # ------------------------------------------------------------------ networking

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except (socket.timeout, OSError):
                continue
            with self._lock:
                busy = self._client is not None
            if busy or self.faults.refuse_connections:
                try:
                    conn.sendall(b"[3001][Another user is already connected, closing connection.]\0")
                    conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                conn.close()
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(1.0)
            with self._lock:
                self._client = conn
                self.connections += 1
                self.ctrl_port_monitoring = False
                self._send_locked([f"[3000][Connected to Meca500 R3 v{FIRMWARE}]"])
            t = threading.Thread(target=self._rx_loop, args=(conn,), daemon=True, name="mock-meca500-rx")
            t.start()
            self._threads.append(t)

    def _rx_loop(self, conn: socket.socket) -> None:
        buf = b""
        try:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except socket.timeout:
                    continue
                if not chunk:
                    break
                buf += chunk
                while True:
                    cut = [i for i in (buf.find(b"\0"), buf.find(b"\n")) if i >= 0]
                    if not cut:
                        break
                    i = min(cut)
                    line, buf = buf[:i], buf[i + 1 :]
                    lat = self.faults.reply_latency_s
                    if lat > 0:
                        time.sleep(lat)
                    with self._lock:
                        if self._client is not conn:
                            return
                        out: list[str] = []
                        self._handle_line(line, out)
                        self._send_locked(out)
                if len(buf) > 65536:
                    with self._lock:
                        self._send_locked(["[1002][Command too long.]"])
                    buf = b""
        except OSError:
            pass
        with self._lock:
            if self._client is conn:
                self._client = None
                try:
                    conn.close()
                except OSError:
                    pass
                self._on_connection_lost()

    def _on_connection_lost(self) -> None:
        # The robot pauses motion whenever the connection drops (Robot.Connect docstring).
        self.ctrl_port_monitoring = False
        if self.activated and not self.paused:
            self.paused = True
            self._stop_velocity_motion()

    def _send_locked(self, out: list[str]) -> None:
        """Send messages in order, holding the state lock so no push overtakes another."""
        st = self._status_tuple()
        if self.ctrl_port_monitoring and st != self._last_status:
            out.append("[2007][" + ",".join(str(v) for v in st) + "]")
            self._last_status = st
        c = self._client
        if not out or c is None:
            return
        data = b"".join(m.encode("ascii") + b"\0" for m in out)
        try:
            c.sendall(data)
        except OSError:
            self._client = None
            try:
                c.close()
            except OSError:
                pass
            self._on_connection_lost()

    # ------------------------------------------------------------------ state helpers

    def _moving(self) -> bool:
        return any(v != 0.0 for v in self.qd)

    def _status_tuple(self) -> tuple[int, ...]:
        eob = int(self.active is None and not self.queue and not self._moving())
        eom = int(not self._moving())
        return (int(self.activated), int(self.homed), int(self.sim_mode), int(self.error), int(self.paused), eob, eom)

    def _discard_queue(self, out: list[str]) -> None:
        for item in self.queue:
            if item[0] == "checkpoint":
                out.append(f"[3040][{item[1]}]")
        self.queue.clear()

    def _hard_stop(self) -> None:
        self.active = None
        self._clearing = False
        self.qd = [0.0] * N

    def _stop_velocity_motion(self) -> None:
        if self.active is not None and self.active.kind == "vel":
            self.active.deadline = 0.0

    def _enter_error(self, code: int, text: str, out: list[str]) -> None:
        out.append(f"[{code}][{text}]")
        self.error = True
        self.error_code = code
        self.paused = True
        self._hard_stop()
        self._discard_queue(out)

    # ------------------------------------------------------------------ commands

    def _handle_line(self, raw: bytes, out: list[str]) -> None:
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
        self.received.append((time.monotonic(), line))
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
        handler = getattr(self, "_cmd_" + name.lower(), None) if name.isidentifier() else None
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
            handler(args, out)
        except MockError as exc:
            if name.lower() == "setcheckpoint" and args:
                out.append(f"[{exc.code}][{exc.text}]")
                out.append(f"[3040][{int(args[0])}]")
            else:
                out.append(f"[{exc.code}][{exc.text} - Command: '{line}']")

    @staticmethod
    def _arity(args, *allowed: int) -> None:
        if len(args) not in allowed:
            want = " or ".join(str(a) for a in allowed)
            raise MockError(1003, f"Argument error: {len(args)} arguments given, {want} expected.")

    def _require_motion_ok(self) -> None:
        if self.error:
            raise MockError(1011, "The robot is in error.")
        if not self.activated:
            raise MockError(1005, "The robot is not activated.")
        if not self.homed:
            raise MockError(1006, "The robot is not homed.")

    def _check_limits(self, q_rad) -> str | None:
        for i, v in enumerate(q_rad):
            lo, hi = self.limits.lower[i], self.limits.upper[i]
            if not lo <= v <= hi:
                return f"Joint {i + 1} over limit ({v * _DEG:.1f} not in [{lo * _DEG:.1f},{hi * _DEG:.1f}])."
        return None

    def _enqueue(self, item: tuple) -> None:
        self.queue.append(item)

    # connection / handshake
    def _cmd_getrobotserial(self, args, out):
        out.append(f"[2083][{SERIAL}]")

    def _cmd_getfwversionfull(self, args, out):
        out.append(f"[2082][{FIRMWARE}.1-mock]")

    def _cmd_getfwversion(self, args, out):
        out.append(f"[2081][v{FIRMWARE}]")

    def _cmd_getproducttype(self, args, out):
        out.append("[2084][Meca500]")

    def _cmd_getrealtimemonitoring(self, args, out):
        out.append("[2117][" + ",".join(str(c) for c in sorted(self.rt_enabled)) + "]")

    def _cmd_setrealtimemonitoring(self, args, out):
        codes = {int(a) for a in args}
        self.rt_enabled = codes & OPTIONAL_RT
        out.append("[2117][" + ",".join(str(c) for c in sorted(self.rt_enabled)) + "]")

    def _cmd_getmonitoringinterval(self, args, out):
        out.append(f"[2116][{self.monitoring_interval_s:.6f}]")

    def _cmd_setmonitoringinterval(self, args, out):
        self._arity(args, 1)
        if not 0.001 <= args[0] <= 1.0:
            raise MockError(1003, f"Argument error: monitoring interval {args[0]} s not in [0.001, 1].")
        self.monitoring_interval_s = args[0]
        out.append(f"[2116][{self.monitoring_interval_s:.6f}]")

    def _cmd_setrtc(self, args, out):
        self._arity(args, 1)

    def _cmd_setctrlportmonitoring(self, args, out):
        self._arity(args, 1)
        out.append(f"[2096][{int(args[0])}]")
        self.ctrl_port_monitoring = bool(args[0])
        if self.ctrl_port_monitoring:
            self._last_status = None  # force a push
            self._next_monitor = 0.0

    def _cmd_synccmdqueue(self, args, out):
        self._arity(args, 1)
        out.append(f"[2097][{int(args[0])}]")

    def _cmd_getstatusrobot(self, args, out):
        out.append("[2007][" + ",".join(str(v) for v in self._status_tuple()) + "]")

    def _cmd_connectionwatchdog(self, args, out):
        self._arity(args, 1)
        out.append("[2177][1]")

    def _cmd_seteob(self, args, out):
        self._arity(args, 1)
        out.append("[2054][End of block is enabled.]" if args[0] else "[2055][End of block is disabled.]")

    def _cmd_seteom(self, args, out):
        self._arity(args, 1)
        out.append("[2052][End of movement is enabled.]" if args[0] else "[2053][End of movement is disabled.]")

    # real-time gets
    def _ts(self) -> int:
        return time.monotonic_ns() // 1000

    def _cmd_getrttargetjointpos(self, args, out):
        out.append(f"[2200][{self._ts()},{_fmt(v * _DEG for v in self.q)}]")

    def _cmd_getrtjointpos(self, args, out):
        out.append(f"[2210][{self._ts()},{_fmt(v * _DEG for v in self.q)}]")

    def _cmd_getrtjointvel(self, args, out):
        out.append(f"[2212][{self._ts()},{_fmt(v * _DEG for v in self.qd)}]")

    def _cmd_getrttargetjointvel(self, args, out):
        out.append(f"[2202][{self._ts()},{_fmt(v * _DEG for v in self.qd)}]")

    def _cmd_getrttargetcartpos(self, args, out):
        out.append(f"[2201][{self._ts()},{_fmt(pose_from_joints(self._kin, self.q))}]")

    def _cmd_getrtcartpos(self, args, out):
        out.append(f"[2211][{self._ts()},{_fmt(pose_from_joints(self._kin, self.q))}]")

    def _cmd_getjoints(self, args, out):
        out.append(f"[2026][{_fmt(v * _DEG for v in self.q)}]")

    def _cmd_getpose(self, args, out):
        out.append(f"[2027][{_fmt(pose_from_joints(self._kin, self.q))}]")

    def _joint_index(self, args) -> int:
        self._arity(args, 1)
        n = int(args[0])
        if n != args[0] or not 1 <= n <= N:
            raise MockError(1003, f"Argument error: joint number {args[0]} not in 1..{N}.")
        return n - 1

    def _cmd_getmodeljointlimits(self, args, out):
        i = self._joint_index(args)
        out.append(f"[2113][{i + 1},{self.limits.lower[i] * _DEG:.6f},{self.limits.upper[i] * _DEG:.6f}]")

    def _cmd_getjointlimits(self, args, out):
        i = self._joint_index(args)
        out.append(f"[2090][{i + 1},{self.limits.lower[i] * _DEG:.6f},{self.limits.upper[i] * _DEG:.6f}]")

    def _cmd_getjointvel(self, args, out):
        out.append(f"[2152][{self.joint_vel_pct:.6f}]")

    def _cmd_getblending(self, args, out):
        out.append(f"[2150][{self.blending_pct:.6f}]")

    def _cmd_getveltimeout(self, args, out):
        out.append(f"[2159][{self.vel_timeout_s:.6f}]")

    # state commands
    def _cmd_activaterobot(self, args, out):
        if self.error:
            raise MockError(1011, "The robot is in error.")
        if self.activated:
            out.append("[2000][Motors already activated.]")
            return
        if self._activating_at is None:
            self._activating_at = time.monotonic() + self.activation_s

    def _cmd_deactivaterobot(self, args, out):
        self._activating_at = self._homing_at = None
        self._home_after_activation = False
        self._discard_queue(out)
        self._hard_stop()
        self.activated = self.homed = False
        self.paused = False
        out.append("[2004][Motors deactivated.]")

    def _cmd_home(self, args, out):
        """Homing; sent while ActivateRobot is still under way it waits for the activation (as
        ``Robot.ActivateAndHome()`` relies on): ``[2000]`` + as=1 push first, then ``[2002]`` + hs=1."""
        if self.error:
            raise MockError(1011, "The robot is in error.")
        if not self.activated and self._activating_at is not None:
            self._home_after_activation = True
            return
        if not self.activated:
            raise MockError(1005, "The robot is not activated.")
        if self.homed:
            out.append("[2003][Homing already done.]")
            return
        if self._homing_at is None:
            self._homing_at = time.monotonic() + self.homing_s

    def _cmd_pausemotion(self, args, out):
        self.paused = True
        self._stop_velocity_motion()
        out.append("[2042][Motion paused.]")

    def _cmd_resumemotion(self, args, out):
        if self.error:
            raise MockError(1011, "The robot is in error.")
        if self.safety_stop:
            raise MockError(1040, "Command failed: a safety stop condition is active.")
        if not self.activated:
            raise MockError(1005, "The robot is not activated.")
        self.paused = False
        self._clearing = False  # a cleared motion still decelerating ends by itself (its deadline passed)
        out.append("[2043][Motion resumed.]")

    def _cmd_clearmotion(self, args, out):
        self._discard_queue(out)
        if self.active is not None:
            self.active = _Motion("vel", vel=[0.0] * N, deadline=0.0)  # decelerate to rest
            self._clearing = True  # then forget it, even while paused: the end of block follows
        self.paused = True
        out.append("[2044][The motion was cleared.]")

    def _cmd_reseterror(self, args, out):
        if not self.error:
            out.append("[2006][There was no error to reset.]")
            return
        self.error = False
        self.error_code = 0
        self._pending_error_message = None
        out.append("[2005][The error was reset.]")

    def _cmd_activatesim(self, args, out):
        self._arity(args, 0, 1)
        if self.activated:
            raise MockError(1026, "The robot must be deactivated.")
        mode = int(args[0]) if args else 1
        if mode not in (1, 2, 3):
            raise MockError(1003, f"Argument error: simulation mode {mode} not in 1..3.")
        self.sim_mode = mode
        out.append("[2045][The simulation mode is enabled.]")

    def _cmd_deactivatesim(self, args, out):
        if self.activated:
            raise MockError(1026, "The robot must be deactivated.")
        self.sim_mode = 0
        out.append("[2046][The simulation mode is disabled.]")

    # queued motion commands
    def _cmd_movejoints(self, args, out):
        self._arity(args, N)
        self._require_motion_ok()
        q = [math.radians(a) for a in args]
        bad = self._check_limits(q)
        if bad:
            self._enter_error(1007, bad, out)
            return
        self._enqueue(("move", _Motion("joints", targets=[q])))

    def _cmd_movejointsrel(self, args, out):
        self._arity(args, N)
        self._require_motion_ok()
        self._enqueue(("rel", [math.radians(a) for a in args]))

    def _cmd_movepose(self, args, out):
        self._arity(args, N)
        self._require_motion_ok()
        self._enqueue(("pose", list(args), False))

    def _cmd_movelin(self, args, out):
        self._arity(args, N)
        self._require_motion_ok()
        self._enqueue(("pose", list(args), True))

    def _cmd_movejointsvel(self, args, out):
        self._arity(args, N)
        self._require_motion_ok()
        self._enqueue(("vel", [math.radians(a) for a in args]))

    def _cmd_setcheckpoint(self, args, out):
        self._arity(args, 1)
        n = int(args[0])
        if n != args[0] or not 1 <= n <= 8191:
            raise MockError(1003, f"Argument error: checkpoint id {args[0]} not in 1..8191.")
        if self.error:
            raise MockError(1011, "The robot is in error.")
        if not self.activated:
            raise MockError(1005, "The robot is not activated.")
        self._enqueue(("checkpoint", n))

    def _setting(self, args, lo, hi, what) -> float:
        self._arity(args, 1)
        if not lo <= args[0] <= hi:
            raise MockError(1003, f"Argument error: {what} {args[0]} not in [{lo}, {hi}].")
        return args[0]

    def _queued_setting(self, attr: str, value: float) -> None:
        if self.activated:
            self._enqueue(("set", attr, value))
        else:
            setattr(self, attr, value)

    def _cmd_setjointvel(self, args, out):
        self._queued_setting("joint_vel_pct", self._setting(args, 0.001, 100.0, "joint velocity %"))

    def _cmd_setjointacc(self, args, out):
        self._queued_setting("joint_acc_pct", self._setting(args, 0.001, 150.0, "joint acceleration %"))

    def _cmd_setblending(self, args, out):
        self._queued_setting("blending_pct", self._setting(args, 0.0, 100.0, "blending %"))

    def _cmd_setveltimeout(self, args, out):
        self._queued_setting("vel_timeout_s", self._setting(args, 0.001, 1.0, "velocity timeout s"))

    def _cmd_delay(self, args, out):
        t = self._setting(args, 0.0, 3600.0, "delay s")
        self._require_motion_ok()
        self._enqueue(("delay", t))

    def _ignored_setting(arity: tuple[int, ...]):  # noqa: N805 - helper for settings the mock accepts and ignores
        def handler(self, args, out):
            self._arity(args, *arity)

        return handler

    _cmd_setcartlinvel = _ignored_setting((1,))
    _cmd_setcartangvel = _ignored_setting((1,))
    _cmd_setcartacc = _ignored_setting((1,))
    _cmd_setautoconf = _ignored_setting((1,))
    _cmd_setautoconfturn = _ignored_setting((1,))
    _cmd_setconf = _ignored_setting((3,))
    _cmd_setconfturn = _ignored_setting((1,))
    _cmd_settrf = _ignored_setting((6,))
    _cmd_setwrf = _ignored_setting((6,))
    _cmd_setjointvellimit = _ignored_setting((1,))
    del _ignored_setting

    # ------------------------------------------------------------------ engine

    def _engine_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            time.sleep(self.tick_s)
            now = time.monotonic()
            dt = min(now - last, 0.01)
            last = now
            with self._lock:
                out: list[str] = []
                self._advance(now, dt, out)
                self.record.append((now, tuple(self.q), tuple(self.qd)))
                if self.ctrl_port_monitoring and now >= self._next_monitor:
                    self._next_monitor = now + self.monitoring_interval_s
                    out.extend(self._cyclic())
                self._send_locked(out)

    def _cyclic(self) -> list[str]:
        mode = self.faults.monitoring
        if mode == "drop":
            return []
        if mode == "freeze" and self._frozen is not None:
            return list(self._frozen)
        ts = self._ts()
        jd = _fmt(v * _DEG for v in self.q)
        pose = _fmt(pose_from_joints(self._kin, self.q))
        msgs = [f"[2200][{ts},{jd}]", f"[2201][{ts},{pose}]"]
        vd = _fmt(v * _DEG for v in self.qd)
        if RT_TARGET_JOINT_VEL in self.rt_enabled:
            msgs.append(f"[2202][{ts},{vd}]")
        if RT_JOINT_POS in self.rt_enabled:
            msgs.append(f"[2210][{ts},{jd}]")
        if RT_CART_POS in self.rt_enabled:
            msgs.append(f"[2211][{ts},{pose}]")
        if RT_JOINT_VEL in self.rt_enabled:
            msgs.append(f"[2212][{ts},{vd}]")
        msgs.append(f"[2230][{ts}]")
        self._frozen = msgs
        return msgs

    def _vmax(self, i: int, scale_pct: float) -> float:
        return JOINT_SPEED_LIMITS_RAD_S[i] * scale_pct / 100.0

    def _amax(self, i: int) -> float:
        return JOINT_ACCEL_LIMITS_RAD_S2[i] * self.joint_acc_pct / 100.0

    def _advance(self, now: float, dt: float, out: list[str]) -> None:
        pending = self._pending_error_message
        if pending is not None and now >= pending[0]:
            self._pending_error_message = None
            if self.error:
                out.append(pending[1])
        if self._activating_at is not None and now >= self._activating_at:
            self._activating_at = None
            self.activated = True
            self.paused = False
            self.vel_timeout_s = 0.05
            out.append("[2000][Motors activated.]")
            if self._home_after_activation:
                self._home_after_activation = False
                if not self.error:
                    self._homing_at = now + self.homing_s
            # homing ends on a later tick, so the client sees the as=1 push before [2002]
        elif self._homing_at is not None and now >= self._homing_at:
            self._homing_at = None
            if self.activated:
                self.homed = True
                out.append("[2002][Homing done.]")
        if self.error or not self.activated:
            self.qd = [0.0] * N
            return
        if self.paused:
            # decelerate whatever is moving, keep the queue
            self._step_velocity([0.0] * N, dt)
            if self._clearing and not self._moving():
                # a cleared motion is over once the arm is at rest: end of block (eob=1)
                self.active = None
                self._clearing = False
            return
        # dequeue instant items and the next motion
        while True:
            if self.active is not None and self.active.kind == "vel" and self.queue and self.queue[0][0] == "vel":
                self.active.vel = self.queue.popleft()[1]
                self.active.deadline = now + self.vel_timeout_s
                continue
            if self.active is not None or not self.queue:
                break
            item = self.queue.popleft()
            kind = item[0]
            if kind == "checkpoint":
                out.append(f"[3030][{item[1]}]")
            elif kind == "set":
                setattr(self, item[1], item[2])
            elif kind == "delay":
                self.active = _Motion("vel", vel=[0.0] * N, deadline=now + item[1])
            elif kind == "move":
                self.active = item[1]
            elif kind == "rel":
                q = [a + b for a, b in zip(self.q, item[1])]
                bad = self._check_limits(q)
                if bad:
                    self._enter_error(1007, bad, out)
                    return
                self.active = _Motion("joints", targets=[q])
            elif kind == "vel":
                self.active = _Motion("vel", vel=item[1], deadline=now + self.vel_timeout_s)
            elif kind == "pose":
                path = self._plan_pose(item[1], linear=item[2])
                if isinstance(path, str):
                    self._enter_error(1016, path, out)
                    return
                self.active = _Motion("joints", targets=path)
        m = self.active
        if m is None:
            self._step_velocity([0.0] * N, dt)
            return
        if m.kind == "vel":
            want = m.vel if now < m.deadline else [0.0] * N
            want = [max(-self._vmax(i, 100.0), min(self._vmax(i, 100.0), v)) for i, v in enumerate(want)]
            self._step_velocity(want, dt)
            bad = self._check_limits(self.q)
            if bad:
                self._enter_error(1007, bad, out)
                return
            if now >= m.deadline and not self._moving():
                self.active = None
        else:
            if self._step_position(m.targets[0], dt):
                m.targets.pop(0)
                if not m.targets:
                    self.active = None

    def _plan_pose(self, pose, linear: bool) -> list | str:
        if not linear:
            q = solve_pose(self._kin, _pose_matrix(pose), self.q)
            if q is None:
                return f"Pose {tuple(round(p, 3) for p in pose)} is out of reach."
            bad = self._check_limits(q)
            return f"Pose out of reach: {bad}" if bad else [q]
        start = np.array(pose_from_joints(self._kin, self.q))
        goal = np.array(pose, dtype=float)
        steps = int(min(50, max(2, math.ceil(np.linalg.norm(goal[:3] - start[:3]) / 5.0))))
        # position on the straight line, orientation by slerp (Euler angles are degenerate at beta = 90 deg)
        from scipy.spatial.transform import Rotation, Slerp

        r0 = Rotation.from_matrix(_pose_matrix(start)[:3, :3] @ _FRF_FROM_F6)
        r1 = Rotation.from_matrix(_pose_matrix(goal)[:3, :3] @ _FRF_FROM_F6)
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))
        path, q = [], list(self.q)
        for k in range(1, steps + 1):
            s = k / steps
            target = np.eye(4)
            target[:3, :3] = slerp([s]).as_matrix()[0] @ _FRF_FROM_F6.T
            target[:3, 3] = ((1 - s) * start[:3] + s * goal[:3]) / 1000.0
            q = solve_pose(self._kin, target, q)
            if q is None:
                return f"Linear path to {tuple(round(v, 3) for v in pose)} leaves the workspace."
            bad = self._check_limits(q)
            if bad:
                return f"Linear path out of reach: {bad}"
            path.append(q)
        return path

    def _step_velocity(self, want, dt: float) -> None:
        qd = list(self.qd)
        for i in range(N):
            dv = want[i] - qd[i]
            a = self._amax(i) * dt
            qd[i] = want[i] if abs(dv) <= a else qd[i] + math.copysign(a, dv)
            self.q[i] += qd[i] * dt
        self.qd = qd

    def _step_position(self, target, dt: float) -> bool:
        """One tick of a per-joint trapezoidal move; True when every joint is at rest on target."""
        done = True
        qd = list(self.qd)
        for i in range(N):
            e = target[i] - self.q[i]
            vmax = self._vmax(i, self.joint_vel_pct)
            amax = self._amax(i)
            if abs(e) <= max(1e-9, amax * dt * dt) and abs(qd[i]) <= amax * dt:
                self.q[i] = target[i]
                qd[i] = 0.0
                continue
            done = False
            v_want = math.copysign(min(vmax, math.sqrt(2.0 * amax * abs(e))), e)
            dv = v_want - qd[i]
            qd[i] = v_want if abs(dv) <= amax * dt else qd[i] + math.copysign(amax * dt, dv)
            step = qd[i] * dt
            if abs(step) >= abs(e) and (step > 0) == (e > 0):
                self.q[i] = target[i]
                qd[i] = 0.0
            else:
                self.q[i] += step
        self.qd = qd
        return done


# ---------------------------------------------------------------------- subprocess fault control


class FaultServer:
    """One text line per request on 127.0.0.1:port, one JSON line back.

    Requests: ``latency <s>``, ``monitoring on|drop|freeze``, ``refuse on|off``,
    ``disconnect``, ``motion_error [code]``, ``motion_error_status_first [code [delay_s]]``
    (:meth:`MockMeca500.inject_motion_error_status_first`), ``safety_stop on|off``,
    ``record <since_mono_s>`` (the motion record as ``[[t, [q...]], ...]``),
    ``status`` (the 2007 tuple and joints).
    """

    def __init__(self, mock: MockMeca500, port: int):
        self.mock = mock
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", port))
        self._srv.listen(2)
        self._srv.settimeout(0.2)
        self.port = self._srv.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="mock-meca500-faults")
        self._thread.start()

    def handle(self, line: str) -> dict:
        parts = line.split()
        if not parts:
            return {"ok": False, "error": "empty request"}
        op, rest = parts[0], parts[1:]
        m = self.mock
        try:
            if op == "latency":
                m.faults.reply_latency_s = float(rest[0])
            elif op == "monitoring" and rest and rest[0] in ("on", "drop", "freeze"):
                m.faults.monitoring = rest[0]
            elif op == "refuse" and rest and rest[0] in ("on", "off"):
                m.faults.refuse_connections = rest[0] == "on"
            elif op == "disconnect":
                m.drop_connection()
            elif op == "motion_error":
                m.inject_motion_error(int(rest[0]) if rest else 3005)
            elif op == "motion_error_status_first":
                m.inject_motion_error_status_first(int(rest[0]) if rest else 3005, delay_s=float(rest[1]) if len(rest) > 1 else 0.02)
            elif op == "safety_stop" and rest and rest[0] in ("on", "off"):
                m.inject_safety_stop(rest[0] == "on")
            elif op == "record":
                since = float(rest[0]) if rest else 0.0
                return {"ok": True, "record": [[t, list(q)] for t, q, _ in m.motion_record(since)]}
            elif op == "status":
                return {"ok": True, "status": list(m.status()), "joints_deg": m.joints_deg()}
            else:
                return {"ok": False, "error": f"unknown fault request {line!r}"}
        except (IndexError, ValueError) as exc:
            return {"ok": False, "error": f"bad fault request {line!r}: {exc}"}
        return {"ok": True, "t_applied": time.monotonic()}  # when the fault took effect (CLOCK_MONOTONIC)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except (socket.timeout, OSError):
                continue
            with conn:
                conn.settimeout(2.0)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                f = conn.makefile("rwb")
                try:
                    for raw in f:
                        reply = self.handle(raw.decode("ascii", "replace").strip())
                        f.write(json.dumps(reply).encode() + b"\n")
                        f.flush()
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._srv.close()


def fault_request(port: int, line: str, timeout_s: float = 5.0) -> dict:
    """Send one request to a :class:`FaultServer` and return its JSON reply."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        f = s.makefile("rwb")
        f.write(line.encode("ascii") + b"\n")
        f.flush()
        reply = f.readline()
    if not reply:
        raise ConnectionError(f"fault server on port {port} closed without replying to {line!r}")
    return json.loads(reply)
