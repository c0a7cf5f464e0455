"""Safety-gate benchmark: decision time per command on a 1 kHz stream, beside its raw fcl calls.

The stream: the tip moves at 10 mm/s (about twice the paper's mean of 5.3 mm/s, Table 3)
on the straight line from 2 mm inside the port to a stone, the shaft through the port
(the rcm); one joint command per millisecond from the RCM IK, each judged by
``SafetyGate.check(q_prev, q_next, rcm_point=port)`` with the default 1 ms period.

The peers, in the same run: the reference gate (``SafetyGate(scene, reference=True)``: none of
the exact shortcuts, i.e. the gate as it was before them; the same verdicts, checked here on
every command), and the python-fcl calls each gate made for each command (recorded in a
separate pass, then replayed on the same objects with the same transforms, each call timed
alone). ``gate - fcl`` is the cost of the gate's own Python (kinematics, broad phase,
transforms, the exact crossing tests, verdict building). Two interleaved rounds each.
Goals: median <= 150 us and p99 <= 1 ms per check on this 2-core machine; median <= 60 us
(issue 14).

``python -m bench gate`` or ``python -m bench.bench_gate [--stone NAME] [--speed-m-s V]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bench.common import gc_paused, print_table, stats_us, write_result

GOAL_MEDIAN_US = 150.0
GOAL_P99_US = 1000.0
GOAL_MEDIAN_ISSUE14_US = 60.0


def make_stream(scene, stone: str, speed_m_s: float, period_s: float = 1e-3) -> np.ndarray:
    from ik import RcmSolver

    solver = RcmSolver(scene.robot(), scene.limits)
    port = scene.port.center_m
    goal = scene.stone_centers[stone]
    d = (goal - port) / np.linalg.norm(goal - port)
    start = port + 0.002 * d
    n = int(np.linalg.norm(goal - start) / (speed_m_s * period_s)) + 1
    q = solver.solve(start, port, scene.home_q).q
    qs = []
    for k in range(n):
        r = solver.solve(start + (goal - start) * k / (n - 1), port, q)
        if not r.converged:
            raise RuntimeError(f"IK failed at stream step {k}")
        q = r.q
        qs.append(q)
    return np.array(qs)


class _Recorder:
    """Stands in for the fcl module inside twin.gate.core / twin.gate.geometry and records calls."""

    def __init__(self, fcl):
        self._fcl = fcl
        self.calls = []

    def __getattr__(self, name):
        return getattr(self._fcl, name)

    def _snap(self, o):
        return (np.array(o.getRotation()), np.array(o.getTranslation()))

    def collide(self, o1, o2, req, res):
        self.calls.append(("collide", o1, o2, req, self._snap(o1), self._snap(o2)))
        return self._fcl.collide(o1, o2, req, res)

    def distance(self, o1, o2, req, res):
        self.calls.append(("distance", o1, o2, req, self._snap(o1), self._snap(o2)))
        return self._fcl.distance(o1, o2, req, res)


def record_fcl_calls(gate, stream, rcm) -> list[list]:
    import fcl

    import twin.gate.core as gate_core
    import twin.gate.geometry as gate_geometry

    rec = _Recorder(fcl)
    per_cmd = []
    gate_core.fcl, gate_geometry.fcl = rec, rec
    try:
        for k in range(1, len(stream)):
            rec.calls = []
            gate.check(stream[k - 1], stream[k], rcm)
            per_cmd.append(rec.calls)
    finally:
        gate_core.fcl, gate_geometry.fcl = fcl, fcl
    return per_cmd


def replay_fcl(per_cmd) -> np.ndarray:
    """Per command: the summed time of its fcl calls, each timed alone (transforms set untimed)."""
    import fcl

    perf = time.perf_counter
    out = np.empty(len(per_cmd))
    for i, calls in enumerate(per_cmd):
        total = 0.0
        for kind, o1, o2, req, (R1, t1), (R2, t2) in calls:
            o1.setTransform(fcl.Transform(R1, t1))
            o2.setTransform(fcl.Transform(R2, t2))
            if kind == "collide":
                t0 = perf()
                fcl.collide(o1, o2, req, fcl.CollisionResult())
                total += perf() - t0
            else:
                t0 = perf()
                fcl.distance(o1, o2, req, fcl.DistanceResult())
                total += perf() - t0
        out[i] = total
    return out


def time_gate(gate, stream, rcm) -> tuple[np.ndarray, np.ndarray, int, int]:
    perf = time.perf_counter
    outer = np.empty(len(stream) - 1)
    inner = np.empty(len(stream) - 1)
    accepted = 0
    samples = 0
    for k in range(1, len(stream)):
        t0 = perf()
        v = gate.check(stream[k - 1], stream[k], rcm)
        outer[k - 1] = perf() - t0
        inner[k - 1] = v.check_time_s
        accepted += v.ok
        samples += v.samples_checked
    return outer, inner, accepted, samples


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="bench_gate", description=__doc__.splitlines()[0])
    ap.add_argument("--stone", default="stone_lower")
    ap.add_argument("--speed-m-s", type=float, default=0.010)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv or [])

    from twin.gate import SafetyGate
    from twin.scene import load_scene

    scene = load_scene()
    t0 = time.perf_counter()
    gate = SafetyGate(scene)
    build_s = time.perf_counter() - t0
    reference = SafetyGate(scene, reference=True)
    stream = make_stream(scene, args.stone, args.speed_m_s)
    rcm = scene.port.center_m
    for k in range(1, len(stream)):  # the same verdicts on this stream (unit_tests/test_gate_differential.py at large)
        a, b = gate.check(stream[k - 1], stream[k], rcm), reference.check(stream[k - 1], stream[k], rcm)
        if (a.ok, a.reasons, a.min_clearance_m, a.surface_angle_deg) != (
            b.ok,
            b.reasons,
            b.min_clearance_m,
            b.surface_angle_deg,
        ):
            raise RuntimeError(f"the gate and its reference disagree at command {k}: {a} vs {b}")
    gates = {"gate": gate, "reference": reference}
    per_cmd = {name: record_fcl_calls(g, stream, rcm) for name, g in gates.items()}
    n_calls = {name: np.array([len(c) for c in pc]) for name, pc in per_cmd.items()}

    outer: dict[str, list] = {n: [] for n in gates}
    inner: dict[str, list] = {n: [] for n in gates}
    fcl_t: dict[str, list] = {n: [] for n in gates}
    accepted = samples = 0
    load_before = os.getloadavg()
    with gc_paused():
        for _ in range(args.rounds):
            for name, g in gates.items():
                o, i, a, s_ = time_gate(g, stream, rcm)
                outer[name].append(o)
                inner[name].append(i)
                if name == "gate":
                    accepted += a
                    samples += s_
                fcl_t[name].append(replay_fcl(per_cmd[name]))
    load_after = os.getloadavg()
    res = {n: stats_us(np.concatenate(outer[n])) for n in gates}
    res_inner = {n: stats_us(np.concatenate(inner[n])) for n in gates}
    res_fcl = {n: stats_us(np.concatenate(fcl_t[n])) for n in gates}
    gate_outer = np.concatenate(outer["gate"])
    n_checks = len(gate_outer)
    columns = ("median_us", "p90_us", "p99_us", "max_us")
    rows = [
        ["gate.check (caller's clock)", *(res["gate"][c] for c in columns)],
        ["gate.check (verdict.check_time_s)", *(res_inner["gate"][c] for c in columns)],
        ["  its raw fcl calls, replayed", *(res_fcl["gate"][c] for c in columns)],
        ["reference gate.check (before the shortcuts)", *(res["reference"][c] for c in columns)],
        ["  its raw fcl calls, replayed", *(res_fcl["reference"][c] for c in columns)],
    ]
    print(
        f"stream: {len(stream)} commands, port -> {args.stone} at {args.speed_m_s * 1e3:g} mm/s, 1 kHz; "
        f"{args.rounds} rounds; accepted {accepted}/{n_checks} (the reference: the same verdicts); "
        f"fcl calls per check: median {np.median(n_calls['gate']):g}, max {n_calls['gate'].max()} "
        f"(reference {np.median(n_calls['reference']):g}, {n_calls['reference'].max()}); gate build {build_s:.2f} s"
    )
    print_table("safety gate per check (us)", ["what", "median", "p90", "p99", "max"], rows)
    over_1ms = float(np.mean(gate_outer > 1e-3))
    print(
        f"\nchecks over 1 ms: {100 * over_1ms:.2f} %; load average (1 min) {load_before[0]:.2f} before, "
        f"{load_after[0]:.2f} after, on {os.cpu_count()} cpus (other work on the machine shows up in p99/max)"
    )
    med = res["gate"]["median_us"]
    overhead = med - res_fcl["gate"]["median_us"]
    ratio = med / res_fcl["gate"]["median_us"] if res_fcl["gate"]["median_us"] > 0 else float("nan")
    speedup = res["reference"]["median_us"] / med if med > 0 else float("nan")
    print(
        f"\ngate's own Python: {overhead:.1f} us of the median ({ratio:.2f}x its fcl time); "
        f"{speedup:.2f}x faster than the reference (median); "
        f"goal median <= {GOAL_MEDIAN_US:g} us: {'met' if med <= GOAL_MEDIAN_US else 'NOT met'}, "
        f"<= {GOAL_MEDIAN_ISSUE14_US:g} us: {'met' if med <= GOAL_MEDIAN_ISSUE14_US else 'NOT met'}, "
        f"p99 <= {GOAL_P99_US:g} us: {'met' if res['gate']['p99_us'] <= GOAL_P99_US else 'NOT met'}"
    )
    result = {
        "stream": {
            "stone": args.stone,
            "speed_m_s": args.speed_m_s,
            "commands": int(len(stream)),
            "rounds": args.rounds,
            "checks": int(n_checks),
            "accepted": int(accepted),
            "samples_checked_mean": samples / n_checks,
            "fcl_calls_per_check_median": float(np.median(n_calls["gate"])),
            "fcl_calls_per_check_max": int(n_calls["gate"].max()),
            "reference_fcl_calls_per_check_median": float(np.median(n_calls["reference"])),
        },
        "gate_build_s": build_s,
        "checks_over_1ms_fraction": over_1ms,
        "load_average_1min": {"before": load_before[0], "after": load_after[0]},
        "gate_check_us": res["gate"],
        "gate_check_self_timed_us": res_inner["gate"],
        "fcl_calls_replayed_us": res_fcl["gate"],
        "reference_gate_check_us": res["reference"],
        "reference_fcl_calls_replayed_us": res_fcl["reference"],
        "gate_python_overhead_median_us": overhead,
        "gate_over_fcl_median_ratio": ratio,
        "reference_over_gate_median_ratio": speedup,
        "goal": {"median_us": GOAL_MEDIAN_US, "p99_us": GOAL_P99_US, "median_issue14_us": GOAL_MEDIAN_ISSUE14_US},
    }
    path = write_result("gate", result)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
