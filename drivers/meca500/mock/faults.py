"""The mock Meca500's fault switches, and their control from another process.

:class:`Faults` holds the switches a test flips at run time on an in-process mock. For a mock in
another process (``pcnl-twin mock-meca500 --fault-port F``), :class:`FaultServer` exposes the same
switches, and the fault injections of :class:`~drivers.meca500.mock.server.MockMeca500`, as one text
line per request on a loopback TCP port; :func:`fault_request` sends one, and
:func:`fetch_motion_record` reads the arm's motion record.
"""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ik.params import N_JOINTS

if TYPE_CHECKING:
    from .server import MockMeca500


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


#: the most command lines one ``received`` request returns (the newest)
RECEIVED_MAX = 400


class FaultServer:
    """One text line per request on 127.0.0.1:port, one JSON line back.

    Requests: ``latency <s>``, ``monitoring on|drop|freeze``, ``refuse on|off``,
    ``disconnect``, ``motion_error [code]``, ``motion_error_status_first [code [delay_s]]``
    (:meth:`MockMeca500.inject_motion_error_status_first`), ``safety_stop on|off``,
    ``record <since_mono_s>`` (the motion record's rows ``t, q (6)`` as base64 of little-endian
    float64, ``rows_f64_b64``: one buffer, not a Python object per sample: the harness asks for
    seconds of 1 kHz record after every fault, and a reply built of lists and floats raised the
    mock's resident memory by 1-2 MB in steps that it never gave back),
    ``status`` (the 2007 tuple and joints), ``received <since_mono_s>`` (the command lines the mock
    received since then, ``[t_mono_s, line]``, the newest :data:`RECEIVED_MAX` at most).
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
                m.inject_motion_error_status_first(
                    int(rest[0]) if rest else 3005, delay_s=float(rest[1]) if len(rest) > 1 else 0.02
                )
            elif op == "safety_stop" and rest and rest[0] in ("on", "off"):
                m.inject_safety_stop(rest[0] == "on")
            elif op == "record":
                since = float(rest[0]) if rest else 0.0
                rows = np.ascontiguousarray(m.motion_rows(since)[:, : 1 + N_JOINTS], dtype="<f8")
                return {"ok": True, "rows_f64_b64": base64.b64encode(rows.tobytes()).decode("ascii")}
            elif op == "received":
                since = float(rest[0]) if rest else 0.0
                lines = [[t, ln] for t, ln in list(m.received) if t >= since][-RECEIVED_MAX:]
                return {"ok": True, "lines": lines}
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
            except (TimeoutError, OSError):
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


def fetch_motion_record(port: int, since_s: float, timeout_s: float = 5.0) -> np.ndarray:
    """The mock's motion record since ``since_s`` (CLOCK_MONOTONIC, s) from its fault server: one row
    per engine tick, ``t_mono_s, q (6, rad)``, oldest first."""
    reply = fault_request(port, f"record {since_s!r}", timeout_s)
    if not reply.get("ok"):
        raise RuntimeError(f"the mock's fault server refused the motion record: {reply}")
    flat = np.frombuffer(base64.b64decode(reply["rows_f64_b64"]), dtype="<f8")
    return flat.reshape(-1, 1 + N_JOINTS).astype(np.float64)


def fetch_received(port: int, since_s: float, timeout_s: float = 5.0) -> list[tuple[float, str]]:
    """The command lines the mock received since ``since_s`` (CLOCK_MONOTONIC, s), oldest first."""
    reply = fault_request(port, f"received {since_s!r}", timeout_s)
    if not reply.get("ok"):
        raise RuntimeError(f"the mock's fault server refused the received commands: {reply}")
    return [(float(t), str(line)) for t, line in reply["lines"]]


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
