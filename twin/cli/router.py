"""``pcnl-twin router``: the lab's Zenoh router, the one place every node connects to (star layout).

    pcnl-twin router --zenoh-config router.json5        # from pcnl-twin zenoh-config --role router
    pcnl-twin router --listen tcp/127.0.0.1:7447        # loopback, no TLS (tests, one machine)

A Zenoh session in router mode (the Python binding runs one; no ``zenohd`` needed). With mutual TLS
it enforces the lab's access control on every link: it forwards a put only from the certificate
allowed to make it. It needs no deployment key (it never reads a record). Runs until SIGTERM/SIGINT
or ``--duration-s``.
"""

from __future__ import annotations

import argparse
import math
import sys

from drivers.stop_signal import StopRequest


def add_arguments(p: argparse.ArgumentParser) -> None:
    from drivers.bus_config import add_bus_arguments
    from drivers.wire import DEFAULT_PREFIX

    add_bus_arguments(p)
    p.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help="key-expression prefix of the default ACL (default %(default)s)"
    )
    p.add_argument(
        "--duration-s", type=float, default=0.0, help="stop after this many seconds (0: until SIGTERM/SIGINT)"
    )


def run(args: argparse.Namespace) -> int:
    from drivers.bus_config import BusConfigError, open_bus, plan_from_args

    if not (math.isfinite(args.duration_s) and args.duration_s >= 0):
        print(f"router: --duration-s must be >= 0, got {args.duration_s}", file=sys.stderr)
        return 2
    try:
        plan = plan_from_args(args, "router")
        if not plan.listen:
            raise BusConfigError("a router needs at least one --listen endpoint (or listen.endpoints in its file)")
        bus = open_bus(plan)
    except BusConfigError as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    stop = StopRequest().install()  # SIGTERM/SIGINT
    try:
        print(f"router: running, {plan.describe()}, zid {bus.session.info.zid()}", flush=True)
        stop.wait(args.duration_s or None)
    finally:
        bus.close()
    print("router: stopped", flush=True)
    return 0
