"""``pcnl-twin meca500-driver``: the Meca500 driver as a node (thin shell over :class:`Meca500Driver`).

    pcnl-twin meca500-driver --robot 127.0.0.1:10100 --connect tcp/127.0.0.1:7447 --key-file lab.key [--sim]

Needs the deployment key (``--key-file`` or ``$PCNL_KEY_FILE``) and refuses to run without it.
Starts halted: nothing moves until the operator's ``pcnl-twin operator resume``.
Runs until SIGTERM/SIGINT; on exit it stops the arm (zero velocity, PauseMotion) and disconnects.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from drivers.bus_config import add_bus_arguments, bus_from_args
from drivers.stop_signal import StopRequest
from drivers.wire import DEFAULT_PREFIX


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", required=True, help="robot address: ip or ip:port (an IP literal; no default)")
    add_bus_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key-expression prefix")
    p.add_argument("--sim", action="store_true", help="firmware simulation (ActivateSim): commands run, motors off")
    p.add_argument("--no-activate", action="store_true", help="do not activate and home at start")
    p.add_argument("--loop-rate-hz", type=float, default=500.0)
    p.add_argument("--monitoring-interval-s", type=float, default=0.002)
    p.add_argument(
        "--staleness-s", type=float, default=0.03, help="age beyond which an approval is stale (default %(default)s)"
    )
    p.add_argument(
        "--vel-timeout-s", type=float, default=0.03, help="the robot's own velocity-mode timeout (default %(default)s)"
    )
    p.add_argument(
        "--approver",
        default="twin-node",
        help="identity of the only node allowed to approve motion (default %(default)s)",
    )
    p.add_argument(
        "--operator",
        action="append",
        default=None,
        metavar="NAME",
        help="identity whose operator commands are obeyed, repeatable (default: operator)",
    )
    p.add_argument("--key-file", default=None, help="the deployment key (default $PCNL_KEY_FILE); required")
    p.add_argument("--stats-json", default=None, help="write the driver's counters here at exit")
    p.add_argument(
        "--monitor-stale-s",
        type=float,
        default=0.03,
        help="no new robot sample for this long stops the arm (default %(default)s)",
    )


def run(args: argparse.Namespace) -> int:
    from drivers.auth import KeyFileError, resolve_key_file
    from drivers.meca500.driver import DriverConfig, DriverConfigError, Meca500Driver, RobotSetupError

    try:
        key = resolve_key_file(args.key_file)
        cfg = DriverConfig(
            robot_address=args.robot,
            prefix=args.prefix,
            sim=args.sim,
            activate=not args.no_activate,
            loop_rate_hz=args.loop_rate_hz,
            monitoring_interval_s=args.monitoring_interval_s,
            staleness_s=args.staleness_s,
            vel_timeout_s=args.vel_timeout_s,
            monitor_stale_s=args.monitor_stale_s,
            approver=args.approver,
            operators=tuple(args.operator or ("operator",)),
            key=key,
        )
    except (DriverConfigError, KeyFileError) as exc:
        print(f"meca500-driver: {exc}", file=sys.stderr)
        return 2
    done = StopRequest().install()  # SIGTERM/SIGINT
    try:
        bus = bus_from_args(args, "meca500")
    except ValueError as exc:
        print(f"meca500-driver: {exc}", file=sys.stderr)
        return 2
    driver = Meca500Driver(cfg, bus)
    try:
        driver.start()
    except RobotSetupError as exc:
        print(f"meca500-driver: {exc}", file=sys.stderr)
        bus.close()
        return 1
    print(
        f"meca500-driver: running, robot {cfg.robot_address}, prefix {cfg.prefix!r}, key {key.key_id}; "
        "halted until the operator resumes",
        flush=True,
    )
    try:
        done.wait()
    finally:
        driver.stop()
        bus.close()
        stats = driver.stats()
        print(f"meca500-driver: stopped; {json.dumps(stats)}", flush=True)
        if args.stats_json:
            Path(args.stats_json).write_text(json.dumps(stats, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="meca500-driver", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
