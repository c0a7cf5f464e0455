"""Fault matrix benchmark: time from each fault to the arm at rest, median and maximum over rounds.

Runs :class:`twin.faults.FaultMatrix` (the four-process shadow-mode rig on loopback, a circling
Falcon) ``ROUNDS`` times over every fault (``python -m bench.bench_faults [rounds]``). For stop
faults: the time from injection to the arm at rest, from the mock robot's own motion record,
and whether anything moved before the operator's re-arm. For refuse faults: records accepted
(goal 0); for the floods, the twin's approval rate and the p95 tip-to-grip tracking error beside
the same window before the flood, and a control: the same flooder publishing on a key nobody
subscribes to (what the flooder's own CPU costs the rig on this machine). Peer, in the same
run: the driver's staleness limit plus the deceleration, i.e. the stop a dead twin gets without
the twin's active STOP (the ``kill -9 twin`` row itself). Goal: every stop fault at rest within 60 ms.

Writes ``bench/results/faults.json``.
"""

from __future__ import annotations

import os
import sys

import numpy as np

ROUNDS = 3
GOAL_S = 0.060


def main(argv: list[str] | None = None) -> None:
    from bench.common import print_table, write_result
    from twin.faults import FaultMatrix

    argv = list(sys.argv[1:] if argv is None else argv)
    rounds = int(argv[0]) if argv else ROUNDS
    fm = FaultMatrix.start()
    names = FaultMatrix.FAULTS + FaultMatrix.CONTROLS
    results: dict[str, list] = {name: [] for name in names}
    try:
        for _ in range(rounds):
            for name in names:
                try:
                    results[name].append(fm.run(name))
                except Exception as exc:  # broad on purpose: a row that could not run is reported as such
                    print(f"  {name}: could not run: {type(exc).__name__}: {str(exc)[:200]}")
    finally:
        spurious, restarts, causes = fm.spurious_stops, fm.rig_restarts, list(fm.rig_restart_causes)
        spurious_causes = dict(fm.spurious_causes)
        voided = fm.voided_injections
        fm.close()
    for cause in causes:
        print(f"  rig restarted (could not be brought back): {cause}")
    rows, out = [], {}
    for name in names:
        rs = results[name]
        if name in FaultMatrix.STOP_FAULTS:
            t = [r.time_to_rest_s for r in rs if r.time_to_rest_s is not None]
            moved = sum(r.moved_before_rearm for r in rs)
            med = float(np.median(t)) * 1e3 if t else float("nan")
            mx = float(np.max(t)) * 1e3 if t else float("nan")
            rows.append(
                [
                    name,
                    len(rs),
                    med,
                    mx,
                    f"{moved} moved before re-arm",
                    "ok" if t and mx <= GOAL_S * 1e3 and not moved else "MISS",
                ]
            )
            out[name] = {
                "n": len(rs),
                "rest_median_ms": med,
                "rest_max_ms": mx,
                "moved_before_rearm": moved,
                "not_at_rest": len(rs) - len(t),
            }
        else:
            acc = sum(r.accepted for r in rs)
            ratios = [r.approval_rate_ratio for r in rs if r.approval_rate_ratio is not None]
            trk = [r.tracking_p95_m for r in rs if r.tracking_p95_m is not None]
            extra = ""
            if ratios:
                extra = (
                    f"approval rate {min(ratios) * 100:.0f} % (min), {np.median(ratios) * 100:.0f} % (median), "
                    f"tracking p95 {np.median([a for a, _ in trk]) * 1e3:.1f} -> "
                    f"{np.median([b for _, b in trk]) * 1e3:.1f} mm"
                )
            rows.append(
                [
                    name,
                    len(rs),
                    "-",
                    "-",
                    f"{acc} accepted {extra}",
                    "control"
                    if name in FaultMatrix.CONTROLS
                    else "ok"
                    if acc == 0 and all(x >= 0.95 for x in ratios)
                    else "MISS",
                ]
            )
            out[name] = {
                "n": len(rs),
                "accepted": acc,
                "approval_rate_ratio_min": min(ratios) if ratios else None,
                "approval_rate_ratio_median": float(np.median(ratios)) if ratios else None,
                "tracking_p95_m": trk,
            }
    print_table(
        f"fault matrix ({rounds} rounds, load {os.getloadavg()[0]:.1f}; "
        f"spurious stops {spurious}; rig restarts {restarts}; injections voided (arm at rest) {voided})",
        ["fault", "n", "rest median ms", "rest max ms", "check", "goal"],
        rows,
    )
    slow = [
        r
        for name in FaultMatrix.STOP_FAULTS
        for r in results[name]
        if r.time_to_rest_s is None or r.time_to_rest_s > GOAL_S or r.moved_before_rearm
    ]
    for r in slow:  # a miss says what happened
        rest = "not at rest" if r.time_to_rest_s is None else f"at rest after {r.time_to_rest_s * 1e3:.0f} ms"
        print(f"  {r.fault}: {rest}: {r.detail}")
    path = write_result(
        "faults",
        {
            "rounds": rounds,
            "goal_rest_s": GOAL_S,
            "spurious_stops": spurious,
            "spurious_causes": spurious_causes,
            "rig_restarts": restarts,
            "rig_restart_causes": causes,
            "voided_injections": voided,
            "faults": out,
            "misses": [{"fault": r.fault, "rest_s": r.time_to_rest_s, "detail": r.detail} for r in slow],
        },
    )
    print(f"  written {path}")


if __name__ == "__main__":
    main()
