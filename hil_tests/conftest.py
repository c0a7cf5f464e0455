"""Shared fixtures for hardware-in-the-loop tests: free loopback ports, node processes, deployment keys.

Every node runs in its own process (``python -m ...`` or ``pcnl-twin ...``), on
127.0.0.1 only, and is terminated (then killed) at teardown. Nodes refuse to run
without the deployment key: give each one ``key_file.args`` (``--key-file PATH``).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivers.auth import AuthKey, write_key_file

REPO = Path(__file__).resolve().parents[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s: float, what: str, poll_s: float = 0.005, context=None):
    """Poll ``predicate`` until it returns something truthy (returned), or raise TimeoutError.

    ``context`` (a callable returning text, e.g. the nodes' logs) is added to the error."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    extra = f"\n{context()}" if context is not None else ""
    raise TimeoutError(f"{what} not seen within {timeout_s} s{extra}")


def wait_for_port(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listened on 127.0.0.1:{port} within {timeout_s} s")


class NodeProcess:
    """A child process running one node, with its output captured to a log file."""

    def __init__(self, args: list[str], log_path: Path, env: dict | None = None):
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")
        full_env = dict(os.environ)
        full_env["PYTHONUNBUFFERED"] = "1"
        if env:
            full_env.update(env)
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO, env=full_env)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self, timeout_s: float = 5.0) -> int:
        """SIGKILL: the node dies at once, without any clean-up of its own (a crash)."""
        if self.proc.poll() is None:
            self.proc.kill()
        return self.proc.wait(timeout=timeout_s)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode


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
