"""IK benchmark: the RCM solver beside pybullet.calculateInverseKinematics, same targets, one run.

Our solver is measured twice: with the compiled loop (ik/_ckernel.c, "C
kernel") and with the pure-Python reference loop (``backend="python"``, what
runs when no C compiler was available at install time). The headline ratio is
the C kernel's warm-tracking median over pybullet's (jointDamping=1e-3).

- Warm tracking: 10 tip paths x 100 steps of 1 mm through a fixed entry point
  (the RCM), each solve warm-started from the previous answer.
- Cold: 200 targets (FK of random in-limit configurations), every solve from q = 0. Ours is
  ``RcmSolver.solve_cold`` (from q = 0, then, only if that does not converge, restarts from its
  fixed seed configurations, nearest first); the single solve from q = 0 (``solve``) is reported
  beside it ("single start"), and pybullet gets one solve from q = 0.

The reference joint path of each tracked path comes from the RCM solver at
tight tolerance; pybullet is given the full tip pose of that reference (a pose
solver needs an orientation) and the same start; both are judged by the same
FK: success = tip within 0.01 mm, shaft through the rcm within 0.01 mm, joints
inside the limits.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import ik.rcm
from bench.common import gc_paused, print_table, stats_us, write_result
from ik import DEFAULT_LIMITS, Meca500, RcmSolver, point_to_segment_distance
from ik.tracking import FIG5_ENTRY_M, UPRIGHT_GUESS_Q

URDF = Path(__file__).resolve().parents[1] / "assets" / "meca500" / "meca500.urdf"
TOL_M = 1e-5  # 0.01 mm
OURS_C = "pcnl-twin RcmSolver (C kernel)"
OURS_PY = "pcnl-twin RcmSolver (pure Python)"
PB = "pybullet IK (jointDamping=1e-3)"


def make_paths(solver: RcmSolver, entry, n_paths: int, n_steps: int, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """Smooth random tip paths (1 mm steps) below the entry, and reference joints along them."""
    entry = np.asarray(entry)
    paths = []
    q_entry = solver.solve_free(entry + [0, 0, 0.01], UPRIGHT_GUESS_Q).q
    while len(paths) < n_paths:
        p = entry + np.r_[rng.uniform(-0.01, 0.01, 2), -rng.uniform(0.03, 0.05)]
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        pts = [p]
        for _ in range(n_steps):
            d = d + rng.normal(scale=0.15, size=3)
            rel = pts[-1] - entry
            # steer back into a cone below the entry (depth 20..80 mm, radius 30 mm)
            if -rel[2] < 0.02 or -rel[2] > 0.08:
                d[2] = 0.5 * (-0.05 - rel[2]) / 0.03
            if np.hypot(rel[0], rel[1]) > 0.03:
                d[:2] -= rel[:2] / np.hypot(rel[0], rel[1])
            d /= np.linalg.norm(d)
            pts.append(pts[-1] + 0.001 * d)
        pts = np.array(pts)
        ref = RcmSolver(solver.robot, solver.limits, tol_m=1e-10, max_iterations=500)
        q = ref.solve(pts[0], entry, q_entry).q
        qs = []
        good = True
        for t in pts:
            r = ref.solve(t, entry, q)
            good &= r.converged
            q = r.q
            qs.append(q)
        if good:
            paths.append((pts, np.array(qs)))
    return paths


def judge(robot: Meca500, q, tip_target, rcm) -> bool:
    q = np.asarray(q)
    if not DEFAULT_LIMITS.contains(q, strict=False):
        return False
    tip = robot.tip(q)
    flange = robot.flange(q)[:3, 3]
    return (
        np.linalg.norm(tip - tip_target) <= TOL_M
        and point_to_segment_distance(tuple(rcm), tuple(flange), tuple(tip)) <= TOL_M
    )


class PybulletIk:
    def __init__(self, urdf: Path, damping: float | None):
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)
        self.body = p.loadURDF(str(urdf), useFixedBase=True, physicsClientId=self.cid)
        self.movable = [
            j
            for j in range(p.getNumJoints(self.body, physicsClientId=self.cid))
            if p.getJointInfo(self.body, j, physicsClientId=self.cid)[2] == p.JOINT_REVOLUTE
        ]
        names = [
            p.getJointInfo(self.body, j, physicsClientId=self.cid)[12].decode()
            for j in range(p.getNumJoints(self.body, physicsClientId=self.cid))
        ]
        self.tip_link = next(i for i, n in enumerate(names) if "tip" in n)
        self.kw = {"maxNumIterations": 100, "residualThreshold": 1e-7}
        if damping is not None:
            self.kw["jointDamping"] = [damping] * len(self.movable)

    def pose(self, robot: Meca500, q):
        T = robot.frames(q)[-1]
        from scipy.spatial.transform import Rotation

        return tuple(T[:3, 3]), tuple(Rotation.from_matrix(T[:3, :3]).as_quat())

    def solve(self, pos, orn, q_start):
        q = self.p.calculateInverseKinematics(
            self.body, self.tip_link, pos, orn, currentPositions=list(q_start), physicsClientId=self.cid, **self.kw
        )
        return np.array(q[:6])

    def close(self):
        self.p.disconnect(self.cid)


def main(argv=None) -> dict:
    rng = np.random.default_rng(2024)
    robot = Meca500()
    ours = {OURS_PY: RcmSolver(robot, DEFAULT_LIMITS, backend="python")}
    if ik.rcm.ckernel() is not None:
        ours = {OURS_C: RcmSolver(robot, DEFAULT_LIMITS, backend="c"), **ours}
    else:
        print("ik._ckernel is not built (no C compiler at install time): only the pure-Python loop is measured")
    solver = next(iter(ours.values()))
    entry = np.array(FIG5_ENTRY_M)
    paths = make_paths(solver, entry, 10, 100, rng)
    peers = {PB: PybulletIk(URDF, 1e-3), "pybullet IK (default damping)": PybulletIk(URDF, None)}

    results: dict[str, dict] = {}
    # ---- warm tracking
    times: dict[str, list[float]] = {}
    ok: dict[str, int] = {}
    iters: dict[str, list[int]] = {n: [] for n in ours}
    for name in [*ours, *peers]:
        times[name], ok[name] = [], 0
    n_solves = 0
    with gc_paused():
        for pts, qref in paths:
            for name, s in ours.items():
                q = qref[0]
                for t in pts[1:]:
                    t0 = time.perf_counter()
                    r = s.solve(t, entry, q)
                    times[name].append(time.perf_counter() - t0)
                    iters[name].append(r.iterations)
                    ok[name] += judge(robot, r.q, t, entry)
                    q = r.q if r.converged else q
            for name, peer in peers.items():
                q = qref[0]
                for t, qr in zip(pts[1:], qref[1:], strict=True):
                    pos, orn = peer.pose(robot, qr)
                    t0 = time.perf_counter()
                    qs = peer.solve(pos, orn, q)
                    times[name].append(time.perf_counter() - t0)
                    good = judge(robot, qs, t, entry)
                    ok[name] += good
                    q = qs if good else q
            n_solves += len(pts) - 1
    warm = {n: {**stats_us(times[n]), "success": ok[n] / n_solves} for n in times}
    for name in ours:
        warm[name]["median_iterations"] = float(np.median(iters[name]))
    results["warm_tracking_1mm"] = warm

    # ---- cold from q = 0
    cold_targets = []
    while len(cold_targets) < 200:
        lo, hi = DEFAULT_LIMITS.lower_array, DEFAULT_LIMITS.upper_array
        q_true = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
        cold_targets.append((q_true, robot.tip(q_true), robot.point_on_tool(q_true, 0.08)))
    single = {f"{n}, single start": s for n, s in ours.items()}
    times = {n: [] for n in [*ours, *single, *peers]}
    ok = {n: 0 for n in times}
    with gc_paused():
        for q_true, tip, c in cold_targets:
            for name, s in ours.items():
                t0 = time.perf_counter()
                r = s.solve_cold(tip, c, np.zeros(6))
                times[name].append(time.perf_counter() - t0)
                ok[name] += judge(robot, r.q, tip, c)
            for name, s in single.items():
                t0 = time.perf_counter()
                r = s.solve(tip, c, np.zeros(6))
                times[name].append(time.perf_counter() - t0)
                ok[name] += judge(robot, r.q, tip, c)
            for name, peer in peers.items():
                pos, orn = peer.pose(robot, q_true)
                t0 = time.perf_counter()
                qs = peer.solve(pos, orn, np.zeros(6))
                times[name].append(time.perf_counter() - t0)
                ok[name] += judge(robot, qs, tip, c)
    results["cold_from_zero"] = {n: {**stats_us(times[n]), "success": ok[n] / len(cold_targets)} for n in times}
    for peer in peers.values():
        peer.close()

    warm = results["warm_tracking_1mm"]
    pb_median = warm[PB]["median_us"]
    if OURS_C in warm:
        results["warm_ratio_c_kernel_over_pybullet"] = warm[OURS_C]["median_us"] / pb_median
    results["warm_ratio_pure_python_over_pybullet"] = warm[OURS_PY]["median_us"] / pb_median
    rows = []
    for mode in ("warm_tracking_1mm", "cold_from_zero"):
        for n, s in results[mode].items():
            rows.append([mode, n, s["median_us"], s["p99_us"], f"{100 * s['success']:.1f} %"])
    print_table(
        "IK per solve (success: tip and rcm within 0.01 mm, joints in limits)",
        ["mode", "solver", "median us", "p99 us", "success"],
        rows,
    )
    print()
    if OURS_C in warm:
        print(
            f"warm median ratio C kernel / pybullet(1e-3):   {results['warm_ratio_c_kernel_over_pybullet']:.3f}"
            "  (target <= 0.5)"
        )
    print(f"warm median ratio pure Python / pybullet(1e-3): {results['warm_ratio_pure_python_over_pybullet']:.3f}")
    path = write_result("ik", results)
    print(f"wrote {path}")
    return results


if __name__ == "__main__":
    main()
