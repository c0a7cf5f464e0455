"""``pcnl-twin mock-meca500``: the mock Meca500 stand-alone, on 127.0.0.1 only.

    pcnl-twin mock-meca500 --port 10100 [--fault-port 10101]

With ``--fault-port`` the run-time fault switches of :class:`drivers.meca500.mock.faults.FaultServer`
are reachable from another process (one text line per request).
"""

from __future__ import annotations

import argparse

from drivers.stop_signal import StopRequest


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, required=True, help="control port on 127.0.0.1")
    p.add_argument("--fault-port", type=int, default=None, help="fault-injection port on 127.0.0.1 (off by default)")
    p.add_argument("--monitoring-interval-s", type=float, default=0.015)
    p.add_argument("--activation-s", type=float, default=0.05)
    p.add_argument("--homing-s", type=float, default=0.05)


def run(args: argparse.Namespace) -> int:
    from drivers.meca500.mock import FaultServer, MockMeca500

    mock = MockMeca500(
        port=args.port,
        monitoring_interval_s=args.monitoring_interval_s,
        activation_s=args.activation_s,
        homing_s=args.homing_s,
    ).start()
    faults = FaultServer(mock, args.fault_port) if args.fault_port is not None else None
    done = StopRequest().install()  # SIGTERM/SIGINT
    extra = f", faults on 127.0.0.1:{faults.port}" if faults else ""
    print(f"mock-meca500: listening on {mock.address}{extra}", flush=True)
    try:
        done.wait()
    finally:
        if faults:
            faults.close()
        mock.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mock-meca500", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
