"""Shared fixtures for hardware-in-the-loop tests: free loopback ports, node processes, deployment keys.

Every node runs in its own process (``python -m ...`` or ``pcnl-twin ...``), on
127.0.0.1 only, and is terminated (then killed) at teardown. Nodes refuse to run
without the deployment key: give each one ``key_file.args`` (``--key-file PATH``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivers.auth import AuthKey, write_key_file

# the process rig is product code (twin.rig): the benches, the fault suite and users start nodes with it too;
# the test modules import these names from here
from twin.rig import NodeProcess, free_tcp_port, wait_for_port, wait_until

__all__ = ["NodeProcess", "free_tcp_port", "wait_for_port", "wait_until", "KeyFile", "make_key_file", "PYTHON"]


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
