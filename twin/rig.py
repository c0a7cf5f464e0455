"""Start a shadow-mode rig of real node processes on loopback: the HIL tests', the fault suite's,
the soak's and the benchmarks' one way to bring the system up (and a user's, to try it).

Pieces:

- :func:`free_tcp_port`, :func:`wait_until`, :func:`wait_for_port`: loopback ports and waits on a
  condition, each with a timeout.
- :func:`cpu_seconds_by_process`, :func:`busiest`: who used the machine's CPU over a window (Linux
  ``/proc``), for the message of a test that lagged on a loaded machine.
- :class:`NodeProcess`: one node as a child process (``python -m twin.cli ...``), output to a
  log file, stopped (SIGTERM, then SIGKILL) at the end; ``kill()``, ``pause()``/``resume()``
  (SIGSTOP/SIGCONT) for fault injection.
- :class:`ShadowRig`: the four processes of shadow mode (mock Meca500 with its fault port, the
  Meca500 driver, the mock Falcon driver, the twin node) sharing a deployment key made for the
  run, and this process as listener and operator console, all on 127.0.0.1.

Topology (Zenoh peers do not forward): this process listens on E0, the twin listens on E1 and
connects to E0, the drivers connect to E0 and E1.
"""

from __future__ import annotations

import bisect
import functools
import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.clock import stamp_ns

PYTHON = sys.executable
CLI = [PYTHON, "-m", "twin.cli"]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _receive_time(entry: tuple) -> float:
    return entry[0]


_RACE_S = 0.05  # how far out of order two records' receive times can be appended (callbacks racing to a lock)


def wait_until(predicate, timeout_s: float, what: str, poll_s: float = 0.005, context=None):
    """Poll ``predicate`` until it returns something truthy (returned), or raise TimeoutError.

    The predicate is asked once more at the deadline: a process that was not scheduled for a
    while (a loaded machine) does not time out on a condition that has come true meanwhile.
    ``context`` (a callable returning text, e.g. the nodes' logs) is added to the error."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            break
        time.sleep(poll_s)
    extra = f"\n{context()}" if context is not None else ""
    raise TimeoutError(f"{what} not seen within {timeout_s} s{extra}")


def wait_for_port(port: int, timeout_s: float = 10.0) -> None:
    """Wait until something accepts TCP connections on 127.0.0.1:port."""

    def listening() -> bool:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            return False

    wait_until(listening, timeout_s, f"a listener on 127.0.0.1:{port}", poll_s=0.05)


def cpu_seconds_by_process() -> dict[int, tuple[str, float]]:
    """Every process's CPU time so far (user + system, s) and its command name, from Linux ``/proc``
    (empty elsewhere); processes that end while this reads are left out."""
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01
    out: dict[int, tuple[str, float]] = {}
    try:
        pids = [int(d) for d in os.listdir("/proc") if d.isdigit()]
    except OSError:
        return out
    for pid in pids:
        try:
            raw = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        name = _process_name(pid, raw[raw.find("(") + 1 : raw.rfind(")")])
        fields = raw[raw.rfind(")") + 2 :].split()
        try:
            out[pid] = (name, (int(fields[11]) + int(fields[12])) * tick_s)  # utime, stime
        except (IndexError, ValueError):
            continue
    return out


def _process_name(pid: int, comm: str) -> str:
    """``comm``, or for ``python -m MODULE [COMMAND]`` the module and its command (``twin.cli twin-node``)."""
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return comm
    if b"-m" in args[:-1]:
        i = args.index(b"-m")
        words = [a.decode("utf-8", "replace") for a in args[i + 1 : i + 3] if a and not a.startswith(b"-")]
        return " ".join(words) or comm
    return comm


def busiest(before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]], n: int = 6) -> str:
    """The ``n`` processes that used the most CPU between two :func:`cpu_seconds_by_process` snapshots,
    as "name[pid] seconds" (a process that started in between counts from zero)."""
    used = sorted(
        ((cpu - before.get(pid, (name, 0.0))[1], name, pid) for pid, (name, cpu) in after.items()), reverse=True
    )
    return ", ".join(f"{name}[{pid}] {dt:.2f} s" for dt, name, pid in used[:n] if dt > 0) or "none measured"


class RearmError(RuntimeError):
    """The operator's re-arm was refused (the driver's sentence says why)."""


class NodeProcess:
    """A child process running one node, with its output captured to a log file; it runs in this
    process's working directory, with this process's environment plus ``env``."""

    def __init__(self, args: list[str], log_path: Path, env: dict | None = None):
        self.args = args
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "wb")
        full_env = dict(os.environ)
        full_env["PYTHONUNBUFFERED"] = "1"
        if env:
            full_env.update(env)
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, env=full_env)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self, timeout_s: float = 10.0) -> int:
        """SIGKILL: the node dies at once, without any clean-up of its own (a crash); reaped."""
        if self.proc.poll() is None:
            self.proc.kill()
        return self.proc.wait(timeout=timeout_s)

    def pause(self) -> None:
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        self.proc.send_signal(signal.SIGCONT)

    def rss_bytes(self) -> int | None:
        """The process's resident set size (Linux /proc), None if it is gone."""
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
        except OSError:
            return None
        return None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGCONT)  # a paused process cannot handle SIGTERM
                self.proc.terminate()
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode


# ----------------------------------------------------------------------------- the shadow-mode rig


@dataclass(frozen=True)
class FalconScript:
    """What the mock Falcon's hand does: ``--hand-path`` and its options (see ``falcon-driver --help``)."""

    hand_path: str = "circle"
    waypoints: tuple = ()  # ((t_s, (x, y, z)), ...) for hand_path "waypoints"
    presses: tuple = ()  # ("CENTER@21.1:0.3", ...)
    homing_start_s: float = 1.5
    extra: tuple = ()

    @classmethod
    def clutching(
        cls,
        tip_waypoints,
        clutches,
        presses: tuple = (),
        *,
        button: str = "FORWARD",
        margin_s: float = 0.3,
        homing_start_s: float = 1.5,
        homing_duration_s: float = 0.6,
        extra: tuple = (),
    ) -> FalconScript:
        """A scripted hand that clutches: ``tip_waypoints`` ((t_s, (x, y, z)), ...) is where the tip is
        meant to go (workspace frame, seconds after the homing gesture, linear in between); each of
        ``clutches`` ((t_s, duration_s, (dx, dy, dz)), ...) holds the clutch ``button`` from ``t_s`` for
        ``duration_s`` and meanwhile (from ``margin_s`` after the press to ``margin_s`` before the release)
        moves the grip by the offset, the repositioning a trainee does. The grip is the tip path plus the
        offsets of the clutches so far, so that with the relative mapping (scale 1) the tip follows the tip
        path. The tip path must hold still over each clutch (the arm holds then): ValueError if not.
        ``presses`` are other button presses (``"CENTER@T:DUR"``, T in the same waypoint seconds)."""
        tips = sorted((float(t), np.asarray(p, dtype=float)) for t, p in tip_waypoints)
        if not tips:
            raise ValueError("a clutching script needs at least one tip waypoint")
        tt = np.array([t for t, _ in tips])
        pp = np.array([p for _, p in tips])

        def tip_at(t: float) -> np.ndarray:
            return np.array([np.interp(t, tt, pp[:, i]) for i in range(3)])

        windows = []
        for t0, dur, offset in clutches:
            a, b = float(t0) + margin_s, float(t0) + float(dur) - margin_s
            if not b > a:
                raise ValueError(f"clutch at {t0} s: {dur} s is too short for the {margin_s} s margins")
            if np.linalg.norm(tip_at(float(t0)) - tip_at(float(t0) + float(dur))) > 1e-9 or any(
                float(t0) < t < float(t0) + float(dur) for t in tt
            ):
                raise ValueError(f"the tip path must hold still during the clutch at {t0} s (the arm holds)")
            windows.append((a, b, np.asarray(offset, dtype=float)))

        def offsets_at(t: float) -> np.ndarray:
            return sum((o * min(1.0, max(0.0, (t - a) / (b - a))) for a, b, o in windows), np.zeros(3))

        times = sorted({*tt.tolist(), *(x for a, b, _ in windows for x in (a, b))})
        waypoints = tuple((t, tuple(float(v) for v in tip_at(t) + offsets_at(t))) for t in times)
        end = homing_start_s + homing_duration_s  # waypoint times count from the homing gesture's end
        clutch_presses = tuple(f"{button}@{end + float(t0):.3f}:{float(dur):.3f}" for t0, dur, _ in clutches)
        shifted = []
        for spec in presses:
            name, _, rest = spec.partition("@")
            t, _, dur = rest.partition(":")
            shifted.append(f"{name}@{end + float(t):.3f}" + (f":{dur}" if dur else ""))
        return cls(
            hand_path="waypoints",
            waypoints=waypoints,
            presses=clutch_presses + tuple(shifted),
            homing_start_s=homing_start_s,
            extra=extra,
        )

    def args(self) -> list[str]:
        out = [
            "--mock",
            "--grip",
            "scripted",
            "--hand-path",
            self.hand_path,
            "--homing-start-s",
            str(self.homing_start_s),
        ]
        for t, p in self.waypoints:
            out += ["--waypoint", str(t), *map(str, p)]
        for press in self.presses:
            out += ["--mock-press", press]
        return out + list(self.extra)


class ShadowRig:
    """The four shadow-mode processes plus this process as listener and operator (see module doc).

    ``start()`` brings up mock robot, twin, Meca500 driver and Falcon; ``arm()`` is the operator's
    reset + resume (the driver starts halted). ``close()`` stops everything.
    """

    #: (name, key, schema, sender identity): the listener keeps only what the genuine node published
    #: (the fault suite publishes forgeries on the same keys), with the nodes' own stream rules
    STREAMS = (
        ("approved", "approved_command", "ApprovedCommand", "twin-node"),
        ("state", "robot_state", "RobotState", "meca500-driver"),
        ("robot_event", "robot_event", "Event", "meca500-driver"),
        ("twin_event", "twin_event", "Event", "twin-node/telemetry"),
        ("verdict", "gate_verdict", "GateVerdict", "twin-node/telemetry"),
        ("falcon", "falcon_state", "FalconState", "falcon-driver"),
        ("status", "twin_status", "TwinStatus", "twin-node/telemetry"),
        ("falcon_event", "falcon_event", "Event", "falcon-driver"),
        ("guidance", "falcon_guidance", "HapticGuidance", "twin-node/telemetry"),
        ("force", "falcon_force", "FalconForce", "twin-node/telemetry"),
    )

    def __init__(
        self,
        log_dir: Path | None = None,
        falcon: FalconScript = FalconScript(),
        twin_args: tuple = (),
        driver_args: tuple = (),
        keep_s: float = 120.0,
        record: bool = False,
        network=None,
    ):
        from drivers.auth import write_key_file
        from drivers.bus import ZenohBus
        from drivers.wire import Keys

        self._tmp = None
        if log_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="pcnl-rig-")
            log_dir = Path(self._tmp.name)
        self.log_dir = Path(log_dir)
        self.key_file = self.log_dir / "deploy.key"
        self.key = write_key_file(self.key_file, overwrite=True)
        self.falcon_script = falcon
        self.twin_args = tuple(twin_args)
        #: with ``record``, the twin node records its sessions here (else it runs with --no-record)
        self.sessions_dir = self.log_dir / "sessions" if record else None
        self.driver_args = tuple(driver_args)
        self.robot_port, self.fault_port, e0, e1 = (free_tcp_port() for _ in range(4))
        self.e0, self.e1_port = f"tcp/127.0.0.1:{e0}", e1
        self.e1 = f"tcp/127.0.0.1:{e1}"
        #: a twin.lab.network.LabNetwork: every node (and this process, as operator) links only to its router
        self.network = network
        self.keys = Keys(f"rig{e0}" if network is None else network.prefix)
        self.keep_s = keep_s
        self.nodes: dict[str, NodeProcess] = {}
        self._all: list[NodeProcess] = []
        self._lock = threading.Lock()
        self.received: dict[str, list] = {name: [] for name, _, _, _ in self.STREAMS}
        self.raw_approvals: deque = deque(maxlen=2000)  # (receive time, bytes) of approvals, for replay faults
        self.bus = ZenohBus(listen=[self.e0]) if network is None else network.open_bus("operator")
        self._subscribe()
        from twin.console import OperatorConsole

        self.console = OperatorConsole(self.bus, self.key, self.keys)

    def _subscribe(self) -> None:
        from drivers import wire
        from drivers.guard import InputStream, StreamGuard

        for name, key_attr, cls_name, sender in self.STREAMS:
            guard = StreamGuard.following(f"rig {name}", sender, rebind_after_s=0.3)
            inp = InputStream(getattr(wire, cls_name), self.key, guard, rate_hz=5000.0, burst=256, max_age_s=1.0)
            self.bus.subscribe(getattr(self.keys, key_attr), functools.partial(self._add, name, inp))

    def _add(self, name: str, inp, raw: bytes) -> None:
        rec, _ = inp.offer(raw, stamp_ns())
        if rec is None:
            return
        now = time.monotonic()
        if name == "approved":
            self.raw_approvals.append((now, raw))
        with self._lock:
            lst = self.received[name]
            lst.append((now, rec))
            if now - lst[0][0] > 1.25 * self.keep_s:
                # a long soak: keep the last keep_s only (the analyses look seconds back). A bounded record also
                # bounds this process's garbage collections: millions of kept records made it pause for seconds.
                del lst[: bisect.bisect_left(lst, now - self.keep_s, key=_receive_time)]

    # ------------------------------------------------------------------ nodes

    def _spawn(self, name: str, args: list[str]) -> NodeProcess:
        n = NodeProcess(
            CLI + args, self.log_dir / f"{name}-{len(self._all)}.log", env={"PCNL_KEY_FILE": str(self.key_file)}
        )
        self.nodes[name] = n
        self._all.append(n)
        return n

    def start_mock_robot(self) -> NodeProcess:
        n = self._spawn(
            "mock-meca500", ["mock-meca500", "--port", str(self.robot_port), "--fault-port", str(self.fault_port)]
        )
        wait_for_port(self.fault_port, 20.0)
        return n

    def start_twin(self) -> NodeProcess:
        rec = ["--no-record"] if self.sessions_dir is None else ["--sessions-dir", str(self.sessions_dir)]
        links = self._links("twin", ["--listen", self.e1, "--connect", self.e0])
        n = self._spawn("twin-node", ["twin-node", *links, "--prefix", self.keys.prefix, *rec, *self.twin_args])
        wait_until(
            lambda: "twin-node: running" in n.log() or not n.alive(),
            90.0,
            "the twin node running",
            poll_s=0.05,
            context=self.logs,
        )
        if not n.alive():
            raise RuntimeError(f"the twin node exited:\n{n.log()[-3000:]}")
        return n

    def start_driver(self) -> NodeProcess:
        return self._spawn(
            "meca500-driver",
            [
                "meca500-driver",
                "--robot",
                f"127.0.0.1:{self.robot_port}",
                *self._links("meca500", ["--connect", self.e0, "--connect", self.e1]),
                "--prefix",
                self.keys.prefix,
                *self.driver_args,
            ],
        )

    def start_falcon(self, script: FalconScript | None = None) -> NodeProcess:
        s = script or self.falcon_script
        links = self._links("falcon", ["--connect", self.e0, "--connect", self.e1])
        return self._spawn("falcon-driver", ["falcon-driver", *s.args(), *links, "--prefix", self.keys.prefix])

    def _links(self, role: str, direct: list[str]) -> list[str]:
        """A node's Zenoh options: the direct links, or its configuration in the lab network."""
        return direct if self.network is None else self.network.node_args(role)

    def start(self) -> ShadowRig:
        try:
            self.start_mock_robot()
            self.start_twin()
            self.start_driver()
            self.wait(
                lambda: (s := self.last("state")) is not None and s.flags & _flag("HOMED"),
                "a homed robot from the driver",
            )
            self.start_falcon()
        except BaseException:
            self.close()
            raise
        return self

    def logs(self) -> str:
        """The nodes' logs, then what the twin last said (its status and events: why it blocks)."""
        text = "\n".join(f"--- {name}\n{n.log()[-2500:]}" for name, n in self.nodes.items())
        with self._lock:
            status = self.received["status"][-1:]
            events = self.received["twin_event"][-8:]
            state = self.received["state"][-1:]
            robot_events = self.received["robot_event"][-8:]
            verdicts = self.received["verdict"][-3:]
        now = time.monotonic()
        for t, r in status:
            m = r.message
            text += (
                f"\n--- twin status {now - t:.2f} s ago: stage {m.stage}, phase {m.phase}, follow {m.follow}, "
                f"blocked {m.blocked or '-'} ({m.detail}); {m.approvals} approvals, {m.rejections} rejections"
            )
        for t, r in events:
            m = r.message
            text += f"\n--- twin event {now - t:.2f} s ago: {m.kind}: {m.text}"
        from drivers.wire import RobotFlags

        for t, r in state:
            flags = RobotFlags(r.message.flags)
            names = " ".join(f.name.lower() for f in RobotFlags if f in flags and f.name) or "no flags"
            q_deg = ", ".join(f"{math.degrees(v):.1f}" for v in r.message.q)
            text += f"\n--- robot state {now - t:.2f} s ago: {names}; q = [{q_deg}] deg"
        for t, r in verdicts:
            m = r.message
            text += f"\n--- gate verdict {now - t:.2f} s ago: {'ok' if m.ok else 'rejected'} {m.reasons or ''}"
        for t, r in robot_events:
            m = r.message
            text += f"\n--- robot event {now - t:.2f} s ago: {m.kind}: {m.text}"
        return text

    # ------------------------------------------------------------------ observation

    def get(self, name: str, since_s: float = -1.0) -> list:
        """(receive time, record) of a stream since ``since_s``, oldest first. Found by bisection: the
        harness polls the recent past of streams that hold minutes of records."""
        with self._lock:
            lst = self.received[name]
            # receive times are in order but for callbacks that raced to the lock: start a little earlier
            i = bisect.bisect_left(lst, since_s - _RACE_S, key=_receive_time)
            return [(t, r) for t, r in lst[i:] if t >= since_s]

    def tail(self, name: str, n: int) -> list:
        """The last ``n`` (receive time, record) of a stream."""
        with self._lock:
            return self.received[name][-n:]

    def last(self, name: str):
        with self._lock:
            lst = self.received[name]
            return lst[-1][1].message if lst else None

    def wait(self, predicate, what: str, timeout_s: float = 30.0):
        return wait_until(predicate, timeout_s, what, poll_s=0.005, context=self.logs)

    def events(self, stream: str, since_s: float = -1.0) -> list[str]:
        return [r.message.kind for _, r in self.get(stream, since_s)]

    def rcm_engaged(self) -> bool:
        """The twin said the rcm is engaged: its ``ENGAGED`` event, or the phase of its newest status. Either
        is enough: this listener can miss one record (Zenoh drops to a subscriber that falls behind, and a
        record that reaches it late is refused by its stream rules), and the status repeats a few times a
        second (CI failed once waiting for the event alone while the status said ``rcm``)."""
        status = self.last("status")
        return (status is not None and status.phase == "rcm") or "ENGAGED" in self.events("twin_event")

    def wait_event(self, stream: str, kind: str, since_s: float, timeout_s: float = 30.0):
        return self.wait(lambda: kind in self.events(stream, since_s), f"event {kind} on {stream}", timeout_s)

    def motion_record(self, since_s: float) -> list:
        """The mock robot's own record of its joints: [(t_mono_s, q (6,) rad)]."""
        from drivers.meca500.mock.faults import fetch_motion_record

        return [(float(r[0]), r[1:]) for r in fetch_motion_record(self.fault_port, since_s)]

    def received_commands(self, since_s: float) -> list[tuple[float, str]]:
        """The command lines the mock robot received since ``since_s``: [(t_mono_s, line)]."""
        from drivers.meca500.mock.faults import fetch_received

        return fetch_received(self.fault_port, since_s)

    def fault(self, line: str) -> float:
        """Apply a mock-robot fault; returns when it took effect (the mock's CLOCK_MONOTONIC, s)."""
        from drivers.meca500.mock import fault_request

        reply = fault_request(self.fault_port, line)
        if not reply.get("ok"):
            raise RuntimeError(f"mock fault {line!r} refused: {reply}")
        return float(reply.get("t_applied", time.monotonic()))

    def arm_moving(self, window: int = 20) -> bool:
        """True if the measured joints changed over the last ``window`` robot states."""
        st = self.tail("state", window)
        return len(st) == window and float(np.max(np.abs(np.subtract(st[-1][1].message.q, st[0][1].message.q)))) > 1e-4

    # ------------------------------------------------------------------ the operator

    def arm(self, timeout_s: float = 30.0) -> None:
        """The operator's re-arm: reset (robot error, twin latches), then resume; wait until armed."""
        from drivers.meca500.controller import HALT_KINDS
        from drivers.wire import OperatorOp

        t0 = time.monotonic()
        for op in (OperatorOp.RESET_ERROR, OperatorOp.RESUME_MOTION):
            result = self.console.send(op, timeout_s=timeout_s)
            if not result.ok:
                raise RearmError(f"operator {op.name} refused: {result.kind}: {result.text}")
        t_resumed = time.monotonic()

        def armed_or_halted():
            if any(r.message.flags & _flag("ARMED") for _, r in self.get("state", t0)):
                return ("armed",)
            # halted again before any state said armed (the driver's next tick found a fault): the
            # re-arm did not take, and waiting for it would wait out the timeout
            halts = [r.message for _, r in self.get("robot_event", t_resumed) if r.message.kind in HALT_KINDS]
            return halts and ("halted", halts[0])

        got = self.wait(armed_or_halted, "the driver armed", timeout_s)
        if got[0] == "halted":
            raise RearmError(f"halted again after the operator's resume: {got[1].kind}: {got[1].text}")

    def close(self) -> None:
        for n in reversed(self._all):
            n.stop()
        try:
            self.bus.close()
        finally:
            if self._tmp is not None:
                self._tmp.cleanup()

    def __enter__(self) -> ShadowRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _flag(name: str) -> int:
    from drivers.wire import RobotFlags

    return int(RobotFlags[name])


def first_motion(record: list, tol_rad: float = 1e-6) -> float | None:
    """The time of the first sample of ``record`` ([(t_s, q)]) whose joints differ from the first sample's
    by more than ``tol_rad``: when the arm moved in it; None if it never did."""
    if not record:
        return None
    q0 = record[0][1]
    return next((t for t, q in record if float(np.max(np.abs(q - q0))) > tol_rad), None)


def time_to_rest(record: list, t_fault_s: float, still_for_s: float = 0.2, tol_rad: float = 1e-6) -> float | None:
    """Seconds from ``t_fault_s`` to the last joint change after it, if the arm then stayed still for
    ``still_for_s`` (None if it was still moving at the end of the record)."""
    after = [(t, q) for t, q in record if t >= t_fault_s]
    if len(after) < 2:
        return None
    last_change = t_fault_s
    for (_, q0), (t1, q1) in itertools.pairwise(after):
        if float(np.max(np.abs(q1 - q0))) > tol_rad:
            last_change = t1
    if after[-1][0] - last_change < still_for_s:
        return None
    return last_change - t_fault_s
