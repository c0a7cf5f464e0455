"""Shared fixtures for hardware-in-the-loop tests: free loopback ports, node processes, deployment keys,
and the shadow-mode rig of the end-to-end modules.

Every node runs in its own process (``python -m ...`` or ``pcnl-twin ...``), on
127.0.0.1 only, and is terminated (then killed) at teardown. Nodes refuse to run
without the deployment key: give each one ``key_file.args`` (``--key-file PATH``).

:func:`shadow_run` starts the four shadow-mode processes (:class:`twin.rig.ShadowRig`: mock Meca500,
twin node, Meca500 driver, mock Falcon, over Zenoh on loopback) the way ``test_shadow_mode.py``,
``test_recording.py`` and ``test_clutch.py`` all need them, with what differs between them as its
parameters (the mock Falcon's script, extra twin-node arguments, recording or not, the Falcon started
now or by the test), and hands back a :class:`ShadowRun`: the rig plus the operator's waits on it.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.auth import AuthKey, write_key_file
from drivers.wire import RobotFlags

# the process rig is product code (twin.rig): the benches, the fault suite and users start nodes with it too;
# the test modules import these names from here
from twin.rig import FalconScript, NodeProcess, ShadowRig, free_tcp_port, wait_for_port, wait_until

__all__ = [
    "NodeProcess",
    "free_tcp_port",
    "wait_for_port",
    "wait_until",
    "KeyFile",
    "make_key_file",
    "PYTHON",
    "HOMING_START_S",
    "HOMING_END_S",
    "RELAXED_TWIN_ARGS",
    "RELAXED_DRIVER_ARGS",
    "scripted_grip",
    "ShadowRun",
    "shadow_run",
]


@dataclass(frozen=True)
class KeyFile:
    """A deployment key file (mode 0600) and the key it holds."""

    path: Path
    key: AuthKey

    @property
    def args(self) -> list[str]:
        """The command-line arguments that give a node this key."""
        return ["--key-file", str(self.path)]


def make_key_file(directory) -> KeyFile:
    """Write a fresh deployment key to ``directory``/deploy.key (as ``pcnl-twin keygen`` does)."""
    path = Path(directory) / "deploy.key"
    return KeyFile(path, write_key_file(path))


@pytest.fixture
def key_file(tmp_path) -> KeyFile:
    """A fresh deployment key for one test's nodes (pass ``key_file.args`` to every node)."""
    return make_key_file(tmp_path)


@pytest.fixture
def tcp_port() -> int:
    return free_tcp_port()


@pytest.fixture
def zenoh_endpoint() -> str:
    """A loopback Zenoh endpoint for one test's router/listener node."""
    return f"tcp/127.0.0.1:{free_tcp_port()}"


@pytest.fixture
def spawn_node(tmp_path):
    """Start node processes; all are stopped at teardown. Usage: spawn_node([python, -m, mod, ...])."""
    nodes: list[NodeProcess] = []

    def _spawn(args: list[str], name: str = "node", env: dict | None = None) -> NodeProcess:
        node = NodeProcess(args, tmp_path / f"{name}-{len(nodes)}.log", env)
        nodes.append(node)
        return node

    yield _spawn
    for node in nodes:
        node.stop()


PYTHON = sys.executable


# ----------------------------------------------------------------------------- the shadow-mode rig

HOMING_START_S = 1.5
"""When the mock Falcon's hand starts its homing gesture (s of mock time). The mock's clock starts when it
is built, before its firmware upload and bus set-up: at 1.5 s the device loop is surely running (with the
driver's default 0.3 s a slow start on a loaded machine can miss the gesture: never homed)."""
HOMING_END_S = HOMING_START_S + 0.6
"""The end of the homing gesture: a scripted grip's waypoint and press times count from here."""

RELAXED_TWIN_ARGS = ("--rate-hz", "500", "--falcon-stale-ms", "300", "--robot-stale-ms", "300", "--valid-for-ms", "300")
"""The twin node at 500 Hz, its stale limits with room for a loaded 2-core machine, so that a descheduled node
does not stop the run: the modules on :func:`shadow_run` are about the gate's path, the recording and the clutch,
not fault timing (``test_fault_matrix.py`` runs the tight defaults)."""
RELAXED_DRIVER_ARGS = ("--staleness-s", "0.3", "--monitor-stale-s", "0.3")
"""The Meca500 driver's stale limits, relaxed as :data:`RELAXED_TWIN_ARGS`."""


def scripted_grip(
    waypoints: Sequence[tuple[float, tuple[float, float, float]]],
    presses: Sequence[tuple[str, float, float]] = (),
    duration_s: float = 90.0,
) -> FalconScript:
    """The mock Falcon's scripted grip: through ``waypoints`` ((t_s, (x, y, z)) in the workspace frame,
    seconds after the homing gesture, linear in between), with button ``presses`` ((button, t_s,
    duration_s), t_s in the same seconds); the driver exits after ``duration_s``."""
    return FalconScript(
        hand_path="waypoints",
        waypoints=tuple(waypoints),
        presses=tuple(f"{button}@{HOMING_END_S + t_s}:{dur_s}" for button, t_s, dur_s in presses),
        homing_start_s=HOMING_START_S,
        extra=("--duration-s", f"{duration_s:g}"),
    )


class ShadowRun:
    """A started :class:`twin.rig.ShadowRig` and the operator's waits on it.

    The modules run their phases as separate tests in order on one run; ``handed`` is what a phase
    hands on to a later one (e.g. the time the twin was killed, a recording's path)."""

    def __init__(self, rig: ShadowRig, timeout_s: float):
        from twin.scene import load_scene

        self.rig = rig
        self.robot = load_scene().robot()
        self.timeout_s = timeout_s
        self.t_falcon: float | None = None  # when the mock Falcon was started (this process's monotonic clock)
        self.recoveries = 0
        self._last_recovery = -1e9
        self.handed: dict[str, Any] = {}

    def start_falcon(self) -> None:
        self.t_falcon = time.monotonic()
        self.rig.start_falcon()

    def wait(self, predicate: Callable[[], Any], what: str, timeout_s: float | None = None, recover: bool = True):
        """Wait for ``predicate()`` (its value is returned); with ``recover``, act as the operator if the
        driver stopped the arm (on a shared 2-core machine a node can be descheduled past a staleness
        limit): re-arm, at most once a second, and count it in ``recoveries``."""

        def check():
            v = predicate()
            st = self.rig.last("state")
            if (
                not v
                and recover
                and st is not None
                and not st.flags & RobotFlags.ARMED
                and time.monotonic() - self._last_recovery > 1.0
            ):
                self._last_recovery = time.monotonic()
                self.recoveries += 1
                self.rig.arm()
            return v

        return self.rig.wait(check, what, self.timeout_s if timeout_s is None else timeout_s)

    def falcon_at(self, p, tol_m: float = 1e-3) -> bool:
        """The grip (the last Falcon state, workspace frame) within ``tol_m`` of ``p``."""
        f = self.rig.last("falcon")
        return f is not None and bool(np.linalg.norm(np.array(f.position_workspace_m) - np.asarray(p)) < tol_m)

    def tip(self) -> np.ndarray:
        """The tool tip at the last measured joints."""
        return self.robot.tip(np.array(self.rig.last("state").q))

    def sessions(self) -> list[Path]:
        """The twin node's session recordings so far (none without ``record``)."""
        d = self.rig.sessions_dir
        return [] if d is None else sorted(d.glob("*/session.mcap"))

    def close(self) -> None:
        """Stop every node (idempotent). What the rig received stays readable (``rig.get``, ``rig.events``),
        so a module whose live part is over closes it early and its analysis has the machine to itself."""
        self.rig.close()


@contextlib.contextmanager
def shadow_run(
    log_dir: Path,
    falcon: FalconScript,
    *,
    twin_args: Sequence[str] = (),
    record: bool = False,
    start_falcon: bool = True,
    timeout_s: float = 30.0,
) -> Iterator[ShadowRun]:
    """The four shadow-mode processes on loopback, logs (and with ``record`` the twin's sessions) in
    ``log_dir``: mock Meca500, twin node (:data:`RELAXED_TWIN_ARGS` + ``twin_args``), Meca500 driver
    (:data:`RELAXED_DRIVER_ARGS`), once the driver reports the robot homed the mock Falcon running
    ``falcon`` (with ``start_falcon=False`` the test starts it: :meth:`ShadowRun.start_falcon`). The
    driver is halted until the operator's :meth:`~twin.rig.ShadowRig.arm`; ``timeout_s`` is the default
    of :meth:`ShadowRun.wait`. Every node is stopped at the end."""
    rig = ShadowRig(
        log_dir,
        falcon=falcon,
        record=record,
        twin_args=RELAXED_TWIN_ARGS + tuple(twin_args),
        driver_args=RELAXED_DRIVER_ARGS,
    )
    try:
        run = ShadowRun(rig, timeout_s)
        rig.start_mock_robot()
        rig.start_twin()
        rig.start_driver()
        rig.wait(
            lambda: (s := rig.last("state")) is not None and s.flags & RobotFlags.HOMED, "a homed robot", timeout_s
        )
        if start_falcon:
            run.start_falcon()
        yield run
    finally:
        rig.close()
