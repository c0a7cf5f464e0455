"""``pcnl-twin clock-check``: how far each node's clock is from this machine's, from its records (read-only).

    pcnl-twin clock-check --zenoh-config viewer.json5 --key-file lab.key --duration-s 10 --round-trip-ms 0.4

Listens to every record under the prefix for ``--duration-s`` (:class:`twin.lab.probe.ClockWatch`)
and prints, per sender, the bound on (this clock minus the sender's): the smallest receive time
minus stamp, less the link's round trip (``--round-trip-ms``, from ``ping``; without it the bound is
one-sided). Run it in the lab's time base (``synced`` across machines: the Zenoh file says so, or
``--time-base synced``) on one of the lab's machines, with a certificate that may subscribe (the
viewer's). Exit 0 when every sender is within ``--tolerance-ms`` (the guards' 5 ms future
tolerance by default), 1 when one is not or cannot be bounded without the round trip (what to do
is printed), 2 when nothing was heard or the input is bad. See docs/deploying.md, "Time base".
"""

from __future__ import annotations

import argparse
import math
import sys

from drivers.stop_signal import StopRequest


def add_arguments(p: argparse.ArgumentParser) -> None:
    from drivers.bus_config import add_bus_arguments
    from drivers.wire import DEFAULT_PREFIX
    from twin.lab.probe import DEFAULT_TOLERANCE_S

    add_bus_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key-expression prefix (default %(default)s)")
    p.add_argument("--key-file", default=None, help="the deployment key (default $PCNL_KEY_FILE), to verify records")
    p.add_argument("--duration-s", type=float, default=10.0, help="how long to listen (default %(default)s s)")
    p.add_argument(
        "--round-trip-ms", type=float, default=None, help="the link's round trip (ping), to bound the offset both ways"
    )
    p.add_argument(
        "--tolerance-ms",
        type=float,
        default=DEFAULT_TOLERANCE_S * 1e3,
        help="the offset the lab tolerates (default %(default)s ms: the guards' future tolerance)",
    )


def run(args: argparse.Namespace) -> int:
    from drivers import clock
    from drivers.auth import KeyFileError, resolve_key_file
    from drivers.bus_config import bus_from_args
    from twin.lab.probe import ClockWatch

    for name in ("duration_s", "tolerance_ms") + (("round_trip_ms",) if args.round_trip_ms is not None else ()):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            print(f"clock-check: --{name.replace('_', '-')} must be a number >= 0, got {value}", file=sys.stderr)
            return 2
    try:
        key = resolve_key_file(args.key_file)
        bus = bus_from_args(args, "viewer")
    except (KeyFileError, ValueError) as exc:
        print(f"clock-check: {exc}", file=sys.stderr)
        return 2
    stop = StopRequest().install()  # SIGTERM/SIGINT
    watch = ClockWatch(key)
    try:
        bus.subscribe(f"{args.prefix}/**", watch.on_payload)
        print(
            f"clock-check: listening to {args.prefix}/** for {args.duration_s:g} s "
            f"(time base {clock.time_base().value})",
            flush=True,
        )
        stop.wait(args.duration_s)
    finally:
        bus.close()
    rtt = None if args.round_trip_ms is None else args.round_trip_ms * 1e-3
    offsets = watch.offsets(round_trip_s=rtt)
    if watch.other_base:
        print(
            f"clock-check: {watch.other_base} records stamped in another time base than this one's "
            f"({clock.time_base().value}): {clock.CONFIGURE}"
        )
    if not offsets:
        print("clock-check: no verified record heard: is the lab running, the prefix and the key right?")
        return 2
    tolerance_s = args.tolerance_ms * 1e-3
    for o in offsets:
        print(f"  {o.advice(tolerance_s)}")
    return 0 if all(o.within(tolerance_s) for o in offsets) else 1
