"""A lab's Zenoh layout on one machine, for tests, benchmarks and trying a deployment out.

:meth:`LabNetwork.create` makes the lab certificates (:mod:`twin.lab.certs`) and one Zenoh
configuration per role (:func:`drivers.bus_config.role_config`, what ``pcnl-twin zenoh-config``
writes) in a folder: in the star layout every node is a client of one router on a loopback
``tls/`` port; in the direct layout each role listens on its own ``tls/`` port and dials the
roles given. Nodes then run with :meth:`LabNetwork.node_args`, the router with
:meth:`router_command`, and this process opens a role's bus with :meth:`open_bus`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from drivers.bus import ZenohBus
from drivers.bus_config import open_bus, plan_bus, role_config, role_config_text
from drivers.wire import DEFAULT_PREFIX
from drivers.zenoh_acl import ROLES, ROUTER_ROLE
from twin.lab.certs import write_lab_certificates


@dataclass(frozen=True)
class LabNetwork:
    """Certificates and per-role Zenoh configurations in ``directory`` (see the module docstring)."""

    directory: Path
    prefix: str
    certs_dir: Path
    configs: Mapping[str, Path]
    router_endpoint: str | None  # the star layout's router, None for direct links
    listen_endpoints: Mapping[str, str]  # the direct layout: role -> its tls/ endpoint

    @classmethod
    def create(
        cls,
        directory: str | os.PathLike[str],
        prefix: str = DEFAULT_PREFIX,
        router_port: int | None = None,
        direct: Mapping[str, Sequence[str]] | None = None,
        roles: Sequence[str] = ROLES,
        time_base: str | None = None,
    ) -> LabNetwork:
        """Make the lab in ``directory``: the star layout around a router on ``router_port`` (a free
        port by default), or, with ``direct`` (role -> the roles it dials), direct links between
        roles that each listen on a free loopback port. ``time_base`` (if given) is declared in every
        role's file (``metadata.pcnl_time_base``): the nodes started with them stamp in it."""
        from twin.rig import free_tcp_port

        d = Path(directory)
        certs = write_lab_certificates(d / "certs", roles)
        configs: dict[str, Path] = {}
        router = None
        listens: dict[str, str] = {}
        if direct is None:
            router = f"tls/127.0.0.1:{router_port or free_tcp_port()}"
        else:
            listens = {role: f"tls/127.0.0.1:{free_tcp_port()}" for role in roles if role != ROUTER_ROLE}
        for role in roles:
            if direct is None:
                if role == ROUTER_ROLE:
                    cfg = role_config(role, certs.directory, listen=[router or ""], prefix=prefix, time_base=time_base)
                else:
                    cfg = role_config(role, certs.directory, router=router, prefix=prefix, time_base=time_base)
            elif role == ROUTER_ROLE:
                continue
            else:
                dials = [listens[r] for r in direct.get(role, ())]
                cfg = role_config(
                    role, certs.directory, listen=[listens[role]], connect=dials, prefix=prefix, time_base=time_base
                )
            path = d / f"{role}.json5"
            path.write_text(role_config_text(role, cfg, header=["Made by twin.lab.network.LabNetwork."]))
            configs[role] = path
        return cls(d, prefix, certs.directory, MappingProxyType(configs), router, MappingProxyType(listens))

    def node_args(self, role: str) -> list[str]:
        """The command-line options that put a node of ``role`` on this network."""
        return ["--zenoh-config", str(self.configs[role])]

    def router_command(self) -> list[str]:
        """``pcnl-twin`` arguments that run this network's router."""
        if self.router_endpoint is None:
            raise ValueError("this lab network has direct links only; it has no router")
        return ["router", "--prefix", self.prefix, *self.node_args(ROUTER_ROLE)]

    def open_bus(self, role: str) -> ZenohBus:
        """A bus of ``role`` in this process (a test's observer, a benchmark's peer)."""
        return open_bus(plan_bus(role, config_file=self.configs[role], prefix=self.prefix))
