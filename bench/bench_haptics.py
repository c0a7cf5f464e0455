"""Passivity of the haptic loop: the field rendered beside the Falcon at 1 kHz vs round-tripped through the twin.

Simulated time, so the figures do not depend on the machine's load (only the wall time does): the
real :class:`drivers.falcon.device.FalconDevice` drives the byte-faithful
:class:`drivers.falcon.mock.MockFalcon` in lockstep under a manual clock (1 ms per cycle, the mock
integrating its hand every 0.5 ms and holding each torque until the next command). The grip is held
by the mock's hand model (:class:`drivers.falcon.grips.HandModel`: 0.15 kg, 150 N/m, 6.6 N s/m),
which presses the grip into the field of one straight expert path (the default profile's port
stiffness, 600 N/m in the workspace, its 0.15 N pull and 2 N s/m damping, baked at 1 mm): after the
homing gesture the hand's target steps 2 N of contact force away from the path and is held there.

Rendered three ways, each at the default stiffness and multiples of it (stiffness and pull scaled, the
damping kept; 1x, 2x and 4x among them):

- ``local``: :class:`drivers.falcon.haptics.LocalGuidance` in the device loop, every cycle, from the
  grip position just measured (the twin's guidance message refreshed at 500 Hz);
- ``round trip``: the field's force computed on a 500 Hz tick from the newest Falcon sample (the
  tick's hold) and delivered ``delay`` later as a :class:`drivers.wire.FalconForce`, with ``delay``
  the measured Falcon -> twin -> Falcon path: ``bench/results/twin_node.json``'s Falcon record ->
  approval arrival, median and p90 (2.2 and 4.4 ms in the 2026-12-16 run; 2.5 / 4.0 ms without the
  file). That figure already contains the wait for the twin's tick on average, so with the hold on
  top the round trip is pessimistic by about a millisecond; it is also optimistic in one way: the
  live twin evaluates the field at the measured robot tip, which lags the grip further.

Measured over the held contact (from 1 s after the step to its end, 3 s): the energy the rendered
force put into the hand, ``W = sum F . dx`` (J; a passive rendering of this conservative field with
damping gives W <= 0 once settled), and the grip's oscillation (RMS about its mean over the last
second, and its growth against the second before). A stiffness is rendered **without oscillation**
when the RMS stays below 50 um (the encoders' resolution is about 10 um here) and W <= 1 mJ; the
result is the largest multiple for which that holds for it and every smaller one.

Also the cost of the local rendering per device cycle (:meth:`LocalGuidance.force_device`: map, lookup,
map back), beside one FalconState encode with its HMAC (what the driver already spends each cycle), in
the same run.

Writes ``bench/results/haptics.json``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.common import RESULTS_DIR, print_table, write_result
from drivers import wire
from drivers.falcon import firmware as fw
from drivers.falcon import grips
from drivers.falcon import mock as fm
from drivers.falcon.device import DeviceConfig, FalconDevice
from drivers.falcon.haptics import FieldStore, LocalGuidance
from drivers.falcon.mapping import DEFAULT_MAPPING
from haptics import BakedField, GridSpec, PotentialField, bake_field
from haptics.profile import StiffnessProfile

MULTIPLIERS = (1.0, 1.25, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0)
CYCLE_S = 0.001
TICK_S = 0.002  # the twin's 500 Hz
CONTACT_N = 2.0
GESTURE_S = 0.3  # the homing gesture, from the mock's time 0
CONTACT_AFTER_GESTURE_S = 0.6  # the hand's target steps into the contact this long after the gesture
SETTLE_S = 1.0  # from the contact step to the start of the measurement
HOLD_S = 3.0  # the measurement window
RMS_LIMIT_M = 50e-6
ENERGY_LIMIT_J = 1e-3
PATH_XY_M = (0.18, 0.0)  # the expert path, workspace frame: vertical through the mapping's centre


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def ns(self) -> int:
        return int(round(self.t * 1e9))


class MeteredHand(grips.HandModel):
    """The hand model, counting the work the motors' force does on the grip while ``metering``."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.metering = False
        self.work_j = 0.0

    def step(self, t: float, dt: float, force_n: np.ndarray) -> None:
        before = self.position_m.copy()
        super().step(t, dt, force_n)
        if self.metering:
            self.work_j += float(np.dot(np.asarray(force_n, dtype=float), self.position_m - before))


def base_field() -> BakedField:
    """The field of one straight vertical expert path with the default profile's port stiffness."""
    prof = StiffnessProfile()
    s = np.arange(0.0, 0.09 + 1e-9, 0.5e-3)
    pts = np.stack([np.full_like(s, PATH_XY_M[0]), np.full_like(s, PATH_XY_M[1]), 0.21 - s], axis=1)
    field = PotentialField(pts, prof.port_n_per_m, 1.5e-3, -prof.pull_n * s, prof.damping_n_s_per_m)
    return bake_field(field, GridSpec.covering((0.16, -0.02, 0.11), (0.20, 0.02, 0.21), 1e-3))


def scaled(baked: BakedField, k: float) -> BakedField:
    """``baked`` with stiffness and pull times ``k`` (the field is linear in them; damping kept)."""
    f = baked.field
    assert f is not None
    values = np.array(baked.values, dtype=np.float32)
    values[..., :3] *= k
    field = PotentialField(f.points, f.stiffness * k, f.sigma, f.phi0 * k, f.damping, max_force_n=f.max_force_n)
    return BakedField(
        baked.grid,
        values,
        baked.damping_uniform,
        baked.max_force_n,
        truncation_ratio=baked.truncation_ratio,
        field=field,
    )


@dataclass(frozen=True)
class Run:
    mode: str
    delay_s: float
    multiplier: float
    stiffness_ws_n_per_m: float
    stiffness_device_n_per_m: float
    energy_j: float
    rms_m: float
    growth: float
    p2p_m: float
    mean_force_n: float
    ok: bool


def simulate(field: BakedField, k: float, mode: str, delay_s: float) -> Run:
    clock = _Clock()
    k_dev = StiffnessProfile().port_n_per_m * k * DEFAULT_MAPPING.scale * DEFAULT_MAPPING.force_scale
    on_path = DEFAULT_MAPPING.to_device((PATH_XY_M[0], PATH_XY_M[1], 0.16))
    # workspace +y is device -x: the hand holds the grip CONTACT_N away from the path, against the field
    press = on_path + np.array([-(CONTACT_N / 150.0 + CONTACT_N / k_dev), 0.0, 0.0])

    def hand_target(t_after_gesture: float) -> np.ndarray:
        return press if t_after_gesture >= CONTACT_AFTER_GESTURE_S else on_path

    hand = MeteredHand(target=grips.homing_motion(then=hand_target, start_s=0.0, duration_s=GESTURE_S))
    mock = fm.MockFalcon(grip=hand, clock=clock)
    fw.load_firmware(mock, fw.synthetic_image())
    mock.restart_clock()
    # the reply is always there at once in lockstep: a generous timeout keeps the machine's load out of the result
    dev = FalconDevice(mock, DeviceConfig(reply_timeout_s=1.0), clock_ns=clock.ns)
    t_contact = GESTURE_S + CONTACT_AFTER_GESTURE_S  # the mock's time
    t_measure, t_end = t_contact + SETTLE_S, t_contact + SETTLE_S + HOLD_S
    local = None
    if mode == "local":
        store = FieldStore()
        h = store.add(field)
        local = LocalGuidance(DEFAULT_MAPPING, store, DeviceConfig().stale_force_s)
        dev.guidance = local.force_device
        guidance = wire.HapticGuidance(h, int(wire.GuidanceMode.FIELD))
    in_flight: deque[tuple[int, tuple[float, float, float], int]] = deque()
    positions: list[np.ndarray] = []
    forces: list[float] = []
    n_tick = int(round(TICK_S / CYCLE_S))
    cycle = 0
    while mock.sim_time_s < t_end:
        clock.t += CYCLE_S
        cycle += 1
        now = clock.ns()
        if local is not None and cycle % n_tick == 0:
            local.offer(guidance, now, now)
        if mode == "round trip":
            while in_flight and in_flight[0][0] <= now:
                _, f_ws, stamp = in_flight.popleft()
                dev.set_force_workspace(f_ws, stamp)
            s = dev.latest
            if cycle % n_tick == 0 and s is not None and s.homed:
                p = DEFAULT_MAPPING.to_workspace(s.position_device_m)
                v = DEFAULT_MAPPING.velocity_to_workspace(s.velocity_device_m_s)
                f = field.force_xyz(float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]), float(v[2]))
                in_flight.append((now + int(round(delay_s * 1e9)), f, now))
        dev.step()
        hand.metering = mock.sim_time_s >= t_measure
        if hand.metering:
            positions.append(hand.position_m.copy())
            forces.append(float(np.linalg.norm(mock.force_on_grip())))
        if cycle > 100_000:
            raise RuntimeError("the passivity bench's simulation did not end")
    if not dev.homed:
        raise RuntimeError("the mock Falcon never homed in the passivity bench")
    dev.close()
    pos = np.array(positions)
    n1 = int(round(1.0 / CYCLE_S))
    last, before = pos[-n1:], pos[-2 * n1 : -n1]

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((a - a.mean(axis=0)) ** 2, axis=1))))

    r_last, r_before = rms(last), rms(before)
    dev_x = last[:, 0]
    ok = r_last < RMS_LIMIT_M and hand.work_j <= ENERGY_LIMIT_J
    return Run(
        mode if mode == "local" else f"round trip {delay_s * 1e3:.1f} ms + 500 Hz hold",
        0.0 if mode == "local" else delay_s,
        k,
        StiffnessProfile().port_n_per_m * k,
        k_dev,
        hand.work_j,
        r_last,
        r_last / r_before if r_before > 0 else float("nan"),
        float(dev_x.max() - dev_x.min()),
        float(np.mean(forces)),
        ok,
    )


def render_cost(field: BakedField, n: int = 20_000) -> dict:
    """Median cost of one LocalGuidance.force_device beside one FalconState encode (same run)."""
    from bench.common import gc_paused, stats_us
    from drivers.auth import AuthKey

    store = FieldStore()
    g = LocalGuidance(DEFAULT_MAPPING, store, 0.02)
    g.offer(wire.HapticGuidance(store.add(field), int(wire.GuidanceMode.FIELD)), 0, 0)
    rng = np.random.default_rng(1)
    pos = DEFAULT_MAPPING.to_device((0.18, 0.0, 0.16)) + rng.uniform(-0.01, 0.01, (n, 3))
    vel = rng.uniform(-0.05, 0.05, (n, 3))
    enc = wire.Encoder("falcon-driver", AuthKey.generate())
    state = wire.FalconState((0.0, 0.0, 0.125), (0.18, 0.0, 0.16), (0.0, 0.0, 0.0), 0, 0, 0, 7, 1)
    render = np.empty(n)
    encode = np.empty(n)
    with gc_paused():
        for i in range(n):
            t0 = time.perf_counter()
            g.force_device(pos[i], vel[i], 1000)
            t1 = time.perf_counter()
            enc.encode(state, 1000)
            encode[i] = time.perf_counter() - t1
            render[i] = t1 - t0
    r, e = stats_us(render), stats_us(encode)
    return {"force_device": r, "falcon_state_encode": e, "ratio_median": r["median_us"] / e["median_us"]}


def measured_delays_s() -> tuple[float, float, str]:
    """The Falcon -> twin -> Falcon path, median and p90, from the twin-node bench's last result."""
    path = RESULTS_DIR / "twin_node.json"
    try:
        d = json.loads(Path(path).read_text())["falcon_to_approval_arrival"]
        return d["median_us"] * 1e-6, d["p90_us"] * 1e-6, f"{path.name} ({d['n']} steps)"
    except (OSError, KeyError, ValueError, TypeError):
        return 2.5e-3, 4.0e-3, "defaults (no bench/results/twin_node.json)"


def largest_stable(runs: list[Run]) -> float | None:
    best = None
    for r in sorted(runs, key=lambda r: r.multiplier):
        if not r.ok:
            break
        best = r.multiplier
    return best


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    multipliers = tuple(float(a) for a in argv) or MULTIPLIERS
    t_wall = time.perf_counter()
    base = base_field()
    median_s, p90_s, source = measured_delays_s()
    configs = [("local", 0.0), ("round trip", median_s), ("round trip", p90_s)]
    runs: list[Run] = []
    for mode, delay in configs:
        for k in multipliers:
            runs.append(simulate(scaled(base, k), k, mode, delay))
    by_mode: dict[str, list[Run]] = {}
    for r in runs:
        by_mode.setdefault(r.mode, []).append(r)
    summary = {}
    for mode, rs in by_mode.items():
        best = largest_stable(rs)
        summary[mode] = {
            "largest_stable_multiplier": best,
            "largest_stable_stiffness_ws_n_per_m": None if best is None else StiffnessProfile().port_n_per_m * best,
            "largest_stable_stiffness_device_n_per_m": None
            if best is None
            else StiffnessProfile().port_n_per_m * best * DEFAULT_MAPPING.scale * DEFAULT_MAPPING.force_scale,
        }
    cost = render_cost(base)
    load = os.getloadavg()[0]
    result = {
        "what": "energy injected into the hand over a held 2 N contact, and the grip's oscillation",
        "simulated": True,
        "delays_from": source,
        "round_trip_delays_s": [median_s, p90_s],
        "hand": {"mass_kg": 0.15, "stiffness_n_m": 150.0, "damping_n_s_m": 6.6},
        "criteria": {"rms_limit_m": RMS_LIMIT_M, "energy_limit_j": ENERGY_LIMIT_J},
        "runs": [r.__dict__ for r in runs],
        "summary": summary,
        "render_cost": cost,
        "wall_time_s": time.perf_counter() - t_wall,
        "load_average_1min": load,
    }
    write_result("haptics", result)
    rows = [
        [
            r.mode,
            r.multiplier,
            r.stiffness_device_n_per_m,
            r.energy_j * 1e3,
            r.rms_m * 1e6,
            r.growth,
            r.mean_force_n,
            "ok" if r.ok else "OSCILLATES",
        ]
        for r in runs
    ]
    print_table(
        f"haptic loop passivity, simulated time (delays from {source}; load {load:.1f})",
        ["rendering", "x stiffness", "device N/m", "energy mJ", "rms um", "growth", "mean |F| N", "verdict"],
        rows,
    )
    print("\nlargest stiffness rendered without oscillation (x the default 600 N/m, workspace):")
    for mode, s in summary.items():
        print(f"  {mode}: {s['largest_stable_multiplier']}")
    print_table(
        f"local rendering cost per device cycle (load {load:.1f})",
        ["what", "n", "median us", "p99 us"],
        [
            [
                "LocalGuidance.force_device",
                cost["force_device"]["n"],
                cost["force_device"]["median_us"],
                cost["force_device"]["p99_us"],
            ],
            [
                "peer: FalconState encode + HMAC",
                cost["falcon_state_encode"]["n"],
                cost["falcon_state_encode"]["median_us"],
                cost["falcon_state_encode"]["p99_us"],
            ],
        ],
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
