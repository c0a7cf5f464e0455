"""The mock Meca500's TCP server: :class:`MockMeca500`, its connection and its two threads.

One control connection at a time on 127.0.0.1 (a second one is refused with ``[3001]``, as on the
robot); NUL-framed ASCII both ways. The receive thread runs each command line through
:func:`~drivers.meca500.mock.commands.handle_line`; the engine thread ticks the arm every
``tick_s`` and sends the real-time monitoring stream on the control port every
``monitoring_interval_s``. Every message goes out under one lock, followed by a ``[2007]`` status
push whenever the status changed (with control-port monitoring on), so no push overtakes another.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque

from ik.params import DEFAULT_LIMITS, JointLimits

from .commands import FIRMWARE, handle_line, monitoring_messages, status_message
from .faults import Faults
from .motion import SimulatedArm, record_ticks
from .pose import DEG_PER_RAD


class MockMeca500:
    """The mock robot. ``start()`` binds 127.0.0.1:``port`` (0 = pick a free port).

    ``arm`` is the simulated arm (:class:`~drivers.meca500.mock.motion.SimulatedArm`, guarded by the
    mock's lock), ``faults`` the run-time fault switches, ``received`` the (t_mono_s, command line)
    of the latest commands, ``connections`` the number of connections accepted.
    """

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
    ) -> None:
        if host != "127.0.0.1":
            raise ValueError(f"the mock Meca500 binds 127.0.0.1 only, not {host!r}")
        self.host = host
        self._req_port = int(port)
        self.faults = Faults()
        self.arm: SimulatedArm = SimulatedArm(
            limits=limits, activation_s=activation_s, homing_s=homing_s, record_len=record_len
        )
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._server: socket.socket | None = None
        self._client: socket.socket | None = None
        self.port = 0
        self.tick_s = tick_s
        # monitoring settings (persist across connections, except the control-port switch)
        self.monitoring_interval_s: float = float(monitoring_interval_s)
        self.rt_enabled: set[int] = set()
        self.ctrl_port_monitoring = False
        self._last_status: tuple | None = None
        self._next_monitor = 0.0
        self._frozen: list[str] | None = None
        self.received: deque[tuple[float, str]] = deque(maxlen=2000)  # (t_mono_s, command line), for tests
        self.connections = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> MockMeca500:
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

    def __enter__(self) -> MockMeca500:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    # ------------------------------------------------------------------ test API

    def joints_deg(self) -> list[float]:
        with self._lock:
            return [v * DEG_PER_RAD for v in self.arm.q]

    def status(self) -> tuple[int, ...]:
        with self._lock:
            return self.arm.status_tuple()

    def motion_record(self, since_s: float = 0.0) -> list[tuple[float, tuple, tuple]]:
        """(t_mono_s, q rad, qd rad/s) per engine tick, oldest first."""
        return record_ticks(self.motion_rows(since_s))

    def motion_rows(self, since_s: float = 0.0):
        """The same as one array, a row per tick: t_mono_s, q (6, rad), qd (6, rad/s)."""
        with self._lock:  # found by bisection: a query of the recent past costs its length, not the record's
            return self.arm.record.rows_since(since_s)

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
            self.arm.enter_error(code, text, out)
            self._send_locked(out)

    def inject_motion_error_status_first(
        self, code: int = 3005, text: str = "Motion error (injected).", delay_s: float = 0.02
    ) -> None:
        """A motion error reported status first: the ``[2007]`` push with es=1 goes out at once, the
        ``[code][text]`` message ``delay_s`` later (unless the error was reset in between).

        The robot reports errors on two channels that a client may see in either order; this is the
        order in which a client that takes the code at the first sign of the error finds none."""
        if not delay_s >= 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s}")
        with self._lock:
            out: list[str] = []
            self.arm.enter_error_status_first(code, text, time.monotonic() + delay_s, out)
            self._send_locked(out)  # the status push (es=1), before any error message

    def inject_safety_stop(self, active: bool = True) -> None:
        """A PStop1 safety stop (3069): motion stops and pauses; released with active=False."""
        with self._lock:
            out: list[str] = []
            self.arm.set_safety_stop(active, out)
            self._send_locked(out)

    # ------------------------------------------------------------------ monitoring

    def set_ctrl_port_monitoring(self, on: bool) -> None:
        """``SetCtrlPortMonitoring``: status pushes and the cyclic stream on the control port."""
        self.ctrl_port_monitoring = on
        if on:
            self._last_status = None  # force a push
            self._next_monitor = 0.0

    def _cyclic(self) -> list[str]:
        mode = self.faults.monitoring
        if mode == "drop":
            return []
        if mode == "freeze" and self._frozen is not None:
            return list(self._frozen)
        msgs = monitoring_messages(self)
        self._frozen = msgs
        return msgs

    def _engine_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            time.sleep(self.tick_s)
            now = time.monotonic()
            dt = min(now - last, 0.01)
            last = now
            with self._lock:
                out: list[str] = []
                self.arm.tick(now, dt, out)
                if self.ctrl_port_monitoring and now >= self._next_monitor:
                    self._next_monitor = now + self.monitoring_interval_s
                    out.extend(self._cyclic())
                self._send_locked(out)

    # ------------------------------------------------------------------ networking

    def _accept_loop(self) -> None:
        server = self._server
        if server is None:
            raise RuntimeError("the mock Meca500 is not started")
        while not self._stop.is_set():
            try:
                conn, _ = server.accept()
            except (TimeoutError, OSError):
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
                except TimeoutError:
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
                        handle_line(self, line, out)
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
        self.ctrl_port_monitoring = False
        self.arm.pause_for_lost_connection()

    def _send_locked(self, out: list[str]) -> None:
        """Send messages in order, holding the state lock so no push overtakes another."""
        st = self.arm.status_tuple()
        if self.ctrl_port_monitoring and st != self._last_status:
            out.append(status_message(st))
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
