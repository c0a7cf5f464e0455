"""``pcnl-twin operator``: the operator console (authenticated operator commands, system state).

    pcnl-twin operator --connect tcp/127.0.0.1:7447 --connect tcp/127.0.0.1:7448 --key-file lab.key status
    pcnl-twin operator ... resume        # re-arm the robot driver after a start, a stop or a fault
    pcnl-twin operator ... reset         # reset a robot error and the twin's latches (divergence, unsafe pose)
    pcnl-twin operator ... stop          # stop the arm now
    pcnl-twin operator ... home          # home the robot
    pcnl-twin operator ... scale 0.5     # the twin's motion scale (0.1 to 2), only while clutched or disabled

Connect to every node that must hear the command (the Meca500 driver for all but ``scale``, the
twin for ``reset`` and ``scale``): Zenoh peers do not forward for each other. Exit status: 0 done, 1 refused or
failed (the driver's sentence is printed), 2 bad arguments, key or no answer.
"""

from __future__ import annotations

import argparse
import sys

from drivers.bus_config import add_bus_arguments, bus_from_args
from drivers.wire import DEFAULT_PREFIX


def add_arguments(p: argparse.ArgumentParser) -> None:
    from twin.console import VERBS

    p.add_argument("action", choices=["status", *VERBS, "scale"], help="what to do")
    p.add_argument("value", nargs="?", type=float, default=None, help="scale: the new motion scale (0.1 to 2)")
    add_bus_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key-expression prefix (default %(default)s)")
    p.add_argument("--key-file", default=None, help="the deployment key (default $PCNL_KEY_FILE); required")
    p.add_argument("--name", default="operator", help="operator identity the nodes obey (default %(default)s)")
    p.add_argument("--timeout-s", type=float, default=10.0, help="how long to wait for the nodes (default %(default)s)")
    p.add_argument(
        "--listen-s", type=float, default=1.0, help="status: how long to gather events (default %(default)s)"
    )


def run(args: argparse.Namespace) -> int:
    import time

    from drivers.auth import KeyFileError, resolve_key_file
    from drivers.wire import Keys
    from twin.console import VERBS, ConsoleError, OperatorConsole

    if (args.action == "scale") != (args.value is not None):
        print("operator: 'scale' takes one value (e.g. 'scale 0.5'); the other actions take none", file=sys.stderr)
        return 2
    try:
        key = resolve_key_file(args.key_file)
        bus = bus_from_args(args, "operator")
    except (KeyFileError, ValueError) as exc:
        print(f"operator: {exc}", file=sys.stderr)
        return 2
    try:
        console = OperatorConsole(bus, key, Keys(args.prefix), name=args.name)
        if args.action == "status":
            console.wait_for(lambda: console.robot is not None and console.twin is not None, args.timeout_s)
            time.sleep(
                max(0.0, args.listen_s)
            )  # gather what the nodes say for a moment (a display, not a synchronisation)
            for line in console.status_lines():
                print(line)
            return 0 if console.robot is not None else 1
        if args.action == "scale":
            result = console.set_scale(args.value, timeout_s=args.timeout_s)
        else:
            result = console.send(VERBS[args.action], timeout_s=args.timeout_s)
        print(f"{args.action}: {'done' if result.ok else 'refused'}: {result.kind}: {result.text}")
        return 0 if result.ok else 1
    except ConsoleError as exc:
        print(f"operator: {exc}", file=sys.stderr)
        return 2
    finally:
        bus.close()
