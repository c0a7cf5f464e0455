"""Falcon benchmark: the device loop's rate and jitter against the mock, and per-cycle compute cost.

1. Loop: the real :class:`FalconDevice` thread (1 kHz target, default pacing:
   absolute deadlines, sleep then a 0.2 ms spin) against the mock Falcon with a
   hand model, for 10 s. Peer in the same run: the same loop paced by sleep
   only (``spin_s=0``) for 5 s. Periods are differences of cycle start times.
2. Cost per cycle of each piece the driver runs each cycle (command encode,
   reply decode through the frame reader, warm-started FK, force -> motor
   commands), of the mock's side (IK + force from commands) and of one whole
   unpaced ``step()`` against the mock; beside them the shared wire encoder's
   cost for one FalconState record, and the 1 ms budget.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from bench.common import gc_paused, print_table, stats_us, write_result
from drivers import wire
from drivers.auth import AuthKey
from drivers.falcon import codec, grips
from drivers.falcon import firmware as fw
from drivers.falcon import kinematics as kin
from drivers.falcon import mock as fm
from drivers.falcon.device import DeviceConfig, FalconDevice

LOOP_S = 10.0
PEER_S = 5.0


def _hand_mock() -> fm.MockFalcon:
    def wander(t):
        return (0.02 * math.sin(1.3 * t), 0.015 * math.cos(0.9 * t), 0.125 + 0.01 * math.sin(0.7 * t))

    m = fm.MockFalcon(grip=grips.HandModel(target=grips.homing_motion(then=wander, start_s=0.05, duration_s=0.4)))
    fw.load_firmware(m, fw.synthetic_image())
    return m


def run_loop(duration_s: float, spin_s: float) -> dict:
    m = _hand_mock()
    dev = FalconDevice(m, DeviceConfig(spin_s=spin_s))
    t0 = time.monotonic()
    dev.start()
    while not dev.homed and time.monotonic() - t0 < 5:
        time.sleep(0.01)
    dev.period_log = []
    dev.set_force_device((0.0, 0.0, 0.0))
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        dev.set_force_device((0.0, 0.5, 0.5))  # a live force stream, as in use
        time.sleep(0.005)
    starts = np.array(dev.period_log, dtype=np.int64)
    dev.close()
    periods = np.diff(starts) * 1e-9
    span = (starts[-1] - starts[0]) * 1e-9
    return {
        "spin_s": spin_s,
        "duration_s": span,
        "cycles": int(periods.size),
        "rate_hz": float(periods.size / span),
        "period": stats_us(periods),
        "period_p1_us": float(np.percentile(periods, 1) * 1e6),
        "jitter_std_us": float(np.std(periods) * 1e6),
        "median_error_pct": float((np.median(periods) - 1e-3) / 1e-3 * 100),
        "within_10pct": float(np.mean(np.abs(periods - 1e-3) < 1e-4)),
        "over_2ms": int(np.sum(periods > 2e-3)),
        "missed_replies": dev.stats.missed_replies,
        "overruns": dev.stats.overruns,
        "homed": dev.homed,
    }


def _time(fn, n: int) -> dict:
    samples = np.empty(n)
    with gc_paused():
        for i in range(n):
            t0 = time.perf_counter()
            fn(i)
            samples[i] = time.perf_counter() - t0
    return stats_us(samples)


def run_costs(n: int = 5000) -> dict:
    path = [
        np.array([0.02 * math.sin(i / 300), 0.015 * math.cos(i / 200), 0.125 + 0.01 * math.sin(i / 150)])
        for i in range(n)
    ]
    enc = [tuple(int(round(float(c))) for c in kin.position_to_encoders(p)) for p in path]
    replies = [codec.encode_reply(e, 0, 7) for e in enc]
    reader = codec.FrameReader()
    fk = kin.ForwardKinematics()
    fk.solve_encoders(enc[0])
    force = (0.5, -1.0, 2.0)
    state = wire.FalconState((0.0, 0.0, 0.12), (0.18, 0.0, 0.16), (0.0, 0.0, 0.0), 0, 0, 0, 7, 1)
    encoder = wire.Encoder("bench", AuthKey.generate())
    m = _hand_mock()
    dev = FalconDevice(m)
    for _ in range(50):
        dev.step()
    out = {
        "encode_command": _time(lambda i: codec.encode_command((i % 4000, -1000, 17), 3), n),
        "decode_reply (frame reader)": _time(lambda i: reader.feed(replies[i]), n),
        "fk warm (tracking)": _time(lambda i: fk.solve_encoders(enc[i]), n),
        "force -> motor commands": _time(lambda i: kin.motor_commands(path[i], force), n),
        "mock: ik + force from commands": _time(
            lambda i: (kin.position_to_encoders(path[i]), kin.force_from_commands(path[i], (100, -200, 300))), n
        ),
        "device step vs mock (unpaced)": _time(lambda i: dev.step(), n),
        "peer: wire.encode FalconState": _time(lambda i: encoder.encode(state), n),
    }
    dev.close()
    return out


def main(argv=None) -> dict:
    load_before = os.getloadavg()[0]
    costs = run_costs()
    loop = run_loop(LOOP_S, DeviceConfig().spin_s)
    peer = run_loop(PEER_S, 0.0)
    driver_sum = sum(
        costs[k]["median_us"]
        for k in ("encode_command", "decode_reply (frame reader)", "fk warm (tracking)", "force -> motor commands")
    )
    print_table(
        "Falcon device loop against the mock (target 1 kHz = 1000 us)",
        [
            "pacing",
            "seconds",
            "rate Hz",
            "median us",
            "p1 us",
            "p99 us",
            "max us",
            "std us",
            "median err %",
            "within 10 %",
            ">2 ms",
        ],
        [
            [
                f"sleep+spin {r['spin_s'] * 1e3:.1f} ms",
                f"{r['duration_s']:.2f}",
                f"{r['rate_hz']:.1f}",
                f"{r['period']['median_us']:.1f}",
                f"{r['period_p1_us']:.0f}",
                f"{r['period']['p99_us']:.0f}",
                f"{r['period']['max_us']:.0f}",
                f"{r['jitter_std_us']:.0f}",
                f"{r['median_error_pct']:+.3f}",
                f"{r['within_10pct']:.3f}",
                r["over_2ms"],
            ]
            for r in (loop, peer)
        ],
    )
    print_table(
        "Cost per call (us)",
        ["piece", "median", "p90", "p99", "median / 1 ms budget"],
        [[k, v["median_us"], v["p90_us"], v["p99_us"], v["median_us"] / 1000.0] for k, v in costs.items()],
    )
    print(
        f"\ndriver compute per cycle (sum of medians: encode + decode + FK + force map): {driver_sum:.1f} us "
        f"= {driver_sum / 10:.1f} % of the 1 ms cycle; "
        f"{driver_sum / costs['peer: wire.encode FalconState']['median_us']:.1f} x one wire encode"
    )
    result = {
        "loop": loop,
        "loop_peer_sleep_only": peer,
        "median_period_ratio_vs_sleep_only": loop["period"]["median_us"] / peer["period"]["median_us"],
        "cost_per_call": costs,
        "driver_compute_per_cycle_median_us": driver_sum,
        "target": {"rate_hz": 1000.0, "median_period_within_pct": 2.0},
        "meets_target": abs(loop["median_error_pct"]) <= 2.0,
        "load_average_1min": {"before": load_before, "after": os.getloadavg()[0]},
    }
    print(
        f"1-min load average before/after: {load_before:.2f} / {result['load_average_1min']['after']:.2f} "
        f"on {os.cpu_count()} CPUs"
    )
    path = write_result("falcon", result)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
