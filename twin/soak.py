"""The soak: minutes of shadow-mode teleoperation with faults injected at random.

Runs a :class:`twin.faults.FaultMatrix` rig (a circling Falcon keeps the arm moving) and, until
``duration_s`` is up, waits a random few seconds of teleoperation and injects a random fault of
:data:`SOAK_FAULTS` (each run recovers as the matrix does: nodes restarted, the operator re-arms).
The warm-up is ``warmup_s`` of teleoperation, then every fault once in a random order
(:func:`warmup_round`; judged like the rest); the memory baseline is taken after it.
At the end the Meca500 driver is stopped with SIGTERM so that it writes its counters, and the
summary checks:

- every stop fault brought the arm to rest and nothing moved before the re-arm; every refuse
  fault was refused;
- 0 approvals lost (sequence gaps within a twin session, as the driver received them and as this
  process received them) and 0 accepted out of order;
- the resident memory of each node that lived through the whole soak (the twin, the Meca500
  driver, the mock robot) grew by at most ``max_rss_growth`` from its value after the warm-up
  (long enough for the bounded buffers to fill, the mock's 60 s motion record and the twin's 40 s
  of tick timings, and for what each fault allocates the first time it happens);
- the approvals the driver received had no sequence gap and none was accepted out of order (the
  driver's own counters). Gaps seen by this process (an observer that Zenoh may drop samples to
  when it falls behind: congestion control "drop") are reported, not judged.

The faults that kill the twin or the driver are left out (their counters and memory would die
with them); the matrix covers them. ``pcnl-twin soak`` is the command line; ``make soak`` runs
ten minutes.
"""

from __future__ import annotations

import json
import random
import time
from dataclasses import dataclass, field

from twin.faults import FaultMatrix, FaultResult
from twin.rig import wait_until

SOAK_FAULTS = tuple(
    f for f in FaultMatrix.FAULTS if f not in ("kill -9 twin", "kill -9 meca500 driver", "falcon unplug")
)
LONG_LIVED = ("twin-node", "meca500-driver", "mock-meca500")


@dataclass(frozen=True)
class SoakSummary:
    duration_s: float
    faults: dict = field(default_factory=dict)  # name -> count
    failures: tuple = ()  # FaultResult that did not hold
    approvals_accepted: int = 0
    approvals_lost: int = 0
    approvals_out_of_order: int = 0
    listener_gaps: int = 0
    rss_growth: dict = field(default_factory=dict)  # node -> fraction
    rss_samples: tuple = ()  # (s since the start, {node: RSS bytes or None}) after each measured fault
    spurious_stops: int = 0
    spurious_causes: dict = field(default_factory=dict)  # the first stop reported after the re-arm -> count
    max_rss_growth: float = 0.05

    @property
    def ok(self) -> bool:
        return (
            not self.failures
            and self.approvals_lost == 0
            and self.approvals_out_of_order == 0
            and all(g <= self.max_rss_growth for g in self.rss_growth.values())
            and self.approvals_accepted > 0
        )

    def line(self) -> str:
        n = sum(self.faults.values())
        rss = ", ".join(f"{k} {v * 100:+.1f} %" for k, v in self.rss_growth.items())
        if unjudged := [n for n in LONG_LIVED if n not in self.rss_growth]:
            rss += f"{', ' if rss else ''}not judged for {', '.join(unjudged)} (another process at the end)"
        return (
            f"soak {'PASS' if self.ok else 'FAIL'}: {self.duration_s:.0f} s, {n} faults of {len(self.faults)} kinds, "
            f"{len(self.failures)} failed; {self.approvals_accepted} approvals accepted, {self.approvals_lost} lost, "
            f"{self.approvals_out_of_order} out of order ({self.listener_gaps} missed by the observer); RSS {rss}; "
            f"{self.spurious_stops} spurious stops"
            + (f" ({causes})" if (causes := _causes_text(self.spurious_causes)) else "")
        )


def _causes_text(causes: dict) -> str:
    return ", ".join(f"{k} {n}" for k, n in sorted(causes.items(), key=lambda kv: -kv[1]))


def _listener_gaps(rig) -> int:
    """Sequence gaps in the twin's approval stream as this process received it, per session."""
    last: dict[int, int] = {}
    gaps = 0
    for _, rec in rig.get("approved"):
        prev = last.get(rec.session_id)
        if prev is not None and rec.seq > prev + 1:
            gaps += rec.seq - prev - 1
        last[rec.session_id] = max(prev or 0, rec.seq)
    return gaps


def warmup_round(rng: random.Random) -> list[str]:
    """Every soak fault once, in a random order: the warm-up before the memory baseline. What a fault
    allocates the first time it happens (a buffer that grows to a burst's size and stays) is then in
    the baseline, and growth after it is what the soak judges: memory that keeps growing with faults
    (the twin's still did, at its later SIGSTOPs: README, The soak)."""
    order = list(SOAK_FAULTS)
    rng.shuffle(order)
    return order


def run_soak(
    duration_s: float, seed: int = 1, log_dir=None, warmup_s: float = 30.0, max_rss_growth: float = 0.05, progress=print
) -> SoakSummary:
    rng = random.Random(seed)
    fm = FaultMatrix.start(log_dir, flood_s=2.0)
    rig = fm.rig
    stats_path = rig.log_dir / "driver-stats.json"
    counts: dict[str, int] = {}
    failures: list[FaultResult] = []
    rss_samples: list[tuple[float, dict]] = []

    def inject(name: str, phase: str) -> None:
        pause = rng.uniform(2.0, 8.0)
        t_pause = time.monotonic()
        wait_until(
            lambda: time.monotonic() - t_pause >= pause,
            pause + 5.0,
            "teleoperation between faults",
        )
        try:
            r = fm.run(name)
        except Exception as exc:  # broad on purpose: an unrecoverable fault is a failure, reported
            r = FaultResult(name, "stop", detail=f"{type(exc).__name__}: {str(exc)[:300]}")
        counts[name] = counts.get(name, 0) + 1
        if not r.ok:
            failures.append(r)
        progress(
            f"  {time.monotonic() - t_start:6.0f} s  {phase}{name}: {'ok' if r.ok else 'FAILED'}"
            + (f", at rest after {r.time_to_rest_s * 1e3:.0f} ms" if r.time_to_rest_s is not None else "")
            + ("" if r.ok else f" ({r.detail})")
        )

    try:
        # the driver that lives through the soak writes its counters at the end
        rig.nodes["meca500-driver"].stop()
        rig.driver_args = (*rig.driver_args, "--stats-json", str(stats_path))
        rig.start_driver()
        fm.ready()
        t_start = time.monotonic()
        # the warm-up: teleoperation (the bounded buffers fill: the mock's 60 s motion record, the twin's
        # 40 s of tick timings; the fault round takes minutes more), then every fault once
        wait_until(lambda: time.monotonic() - t_start >= warmup_s, warmup_s + 5.0, "the warm-up")
        for name in warmup_round(rng):
            inject(name, "warm-up: ")
        rss0 = {n: (fm.rig.nodes[n].pid, fm.rig.nodes[n].rss_bytes()) for n in LONG_LIVED}
        progress(f"  {time.monotonic() - t_start:6.0f} s  the memory baseline (after the warm-up)")
        while time.monotonic() - t_start < duration_s:
            inject(rng.choice(SOAK_FAULTS), "")
            rss = {n: node.rss_bytes() if (node := fm.rig.nodes.get(n)) else None for n in LONG_LIVED}
            rss_samples.append((time.monotonic() - t_start, rss))
        if fm.rig is not rig:  # the rig had to be replaced: its counters and memory are not the soak's
            causes = "; ".join(fm.rig_restart_causes)[:600]
            failures.append(
                FaultResult("rig restart", "stop", detail=f"{fm.rig_restarts} whole-rig restarts ({causes})")
            )
            rig = fm.rig
        rss1 = {n: (rig.nodes[n].pid, rig.nodes[n].rss_bytes()) for n in LONG_LIVED}
        gaps = _listener_gaps(rig)
        rig.nodes["meca500-driver"].stop()
        stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        # the same process at both ends only (after a rig restart its nodes are other processes: not judged)
        growth = {
            n: (b - a) / a for n in LONG_LIVED if rss0[n][0] == rss1[n][0] and (a := rss0[n][1]) and (b := rss1[n][1])
        }
        return SoakSummary(
            duration_s=time.monotonic() - t_start,
            faults=counts,
            failures=tuple(failures),
            approvals_accepted=int(stats.get("approvals_accepted", 0)),
            approvals_lost=int(stats.get("approvals_lost", -1)),
            approvals_out_of_order=int(stats.get("approvals_out_of_order", -1)),
            listener_gaps=gaps,
            rss_growth=growth,
            rss_samples=tuple(rss_samples),
            spurious_stops=fm.spurious_stops,
            spurious_causes=dict(fm.spurious_causes),
            max_rss_growth=max_rss_growth,
        )
    finally:
        fm.close()
