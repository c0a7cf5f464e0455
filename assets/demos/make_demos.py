"""Generate the default expert demonstrations for the default scene (one per stone).

    python assets/demos/make_demos.py            # (re)write assets/demos/*.csv
    python assets/demos/make_demos.py --check    # compare with the committed files, exit 1 if they differ

Each demonstration is what an expert would record on the robot (paper section 3.1 and
the procedure of section 4.4), as joint angles at 50 Hz:

1. phase 1, tool vertical (``RcmSolver.solve_free``): the tip comes straight down the port
   axis from 60 mm above the port to the port centre (minimum-jerk timing, 5 s);
2. phase 2: 0.5 s at rest in the port (the button press fixing the RCM);
3. phase 3, RCM at the port (``RcmSolver.solve``): the tip follows a quadratic Bezier from
   the port (tangent to the port axis, so the tool turns smoothly from vertical) to the
   stone centre, at about 10 mm/s with minimum-jerk timing.

Every sample is judged by the safety gate (``twin.gate.SafetyGate.check_pose``, which
includes the 20 degree tool-to-kidney-surface limit) and every IK solve must converge;
otherwise the script fails and writes nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

SAMPLE_RATE_HZ = 50.0
APPROACH_HEIGHT_M = 0.060
APPROACH_DURATION_S = 5.0
PAUSE_S = 0.5
INSERTION_SPEED_M_S = 0.010
BEZIER_CONTROL_FRACTION = 0.4


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def _samples(duration_s: float) -> np.ndarray:
    n = max(2, int(round(duration_s * SAMPLE_RATE_HZ)) + 1)
    return np.linspace(0.0, 1.0, n)


def demonstration_for(scene, stone: str, solver, gate):
    """(Demonstration, worst gate verdict text or None) for one stone."""
    from haptics.demos import Demonstration

    port = np.asarray(scene.port.center_m, dtype=float)
    axis = np.asarray(scene.port.axis, dtype=float)
    stone_c = np.asarray(scene.stone_centers[stone], dtype=float)
    start = port - APPROACH_HEIGHT_M * axis

    # Tip targets and phases.
    tau_a = _min_jerk(_samples(APPROACH_DURATION_S))
    tips_a = start + tau_a[:, None] * (port - start)
    n_pause = int(round(PAUSE_S * SAMPLE_RATE_HZ))
    tips_p = np.repeat(port[None, :], n_pause, axis=0)
    ctrl = port + BEZIER_CONTROL_FRACTION * np.linalg.norm(stone_c - port) * axis
    chord = float(np.linalg.norm(stone_c - port))
    tau_b = _min_jerk(_samples(1.2 * chord / INSERTION_SPEED_M_S))[1:]
    b = tau_b[:, None]
    tips_b = (1 - b) ** 2 * port + 2 * (1 - b) * b * ctrl + b**2 * stone_c

    q = np.asarray(solver.solve_free(start, scene.home_q).q)
    qs, problems = [], []
    for phase, tips in (("free", tips_a), ("free", tips_p), ("rcm", tips_b)):
        for tip in tips:
            r = solver.solve_free(tip, q) if phase == "free" else solver.solve(tip, port, q)
            if not r.converged or r.tip_error > 1e-6 or r.rcm_error > 1e-6:
                raise RuntimeError(
                    f"{stone}: IK did not converge at tip {tip.tolist()} ({phase}): "
                    f"tip error {r.tip_error:.3g} m, rcm error {r.rcm_error:.3g} m"
                )
            q = np.asarray(r.q)
            verdict = gate.check_pose(q, port if phase == "rcm" else None)
            if not verdict.ok:
                problems.append(f"{stone} at tip {np.round(tip, 5).tolist()}: {verdict.codes}")
            qs.append(q.copy())
    q_path = np.array(qs)
    t = np.arange(q_path.shape[0]) / SAMPLE_RATE_HZ
    demo = Demonstration(stone, t, q_path, float(scene.tool_length_m), source=f"generated:{stone}")
    return demo, problems


def generate(scene=None):
    """The default demonstrations (one per stone, sorted by stone name)."""
    from ik import RcmSolver
    from twin.gate import SafetyGate
    from twin.scene import load_scene

    scene = scene if scene is not None else load_scene()
    solver = RcmSolver(scene.robot(), limits=scene.limits)
    gate = SafetyGate(scene)
    demos, problems = [], []
    for stone in sorted(scene.stone_centers):
        d, p = demonstration_for(scene, stone, solver, gate)
        demos.append(d)
        problems.extend(p)
    if problems:
        raise RuntimeError("the safety gate rejects demonstration samples:\n  " + "\n  ".join(problems[:20]))
    return demos


def file_name(demo) -> str:
    return f"{demo.name}.csv"


def main(argv=None) -> int:
    from haptics.defaults import DEFAULT_DEMOS_DIR
    from haptics.demos import format_demonstration, load_demonstration

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare with the committed files instead of writing")
    ap.add_argument(
        "--out", type=Path, default=DEFAULT_DEMOS_DIR, help="output directory (default: the demos folder of the assets)"
    )
    args = ap.parse_args(argv)
    demos = generate()
    if args.check:
        bad = 0
        for d in demos:
            path = args.out / file_name(d)
            try:
                old = load_demonstration(path)
            except ValueError as exc:
                print(f"differs: {exc}")
                bad += 1
                continue
            if (
                old.q_rad.shape != d.q_rad.shape
                or np.max(np.abs(old.q_rad - d.q_rad)) > 1e-9
                or np.max(np.abs(old.t_s - d.t_s)) > 1e-9
            ):
                print(f"differs: {path}")
                bad += 1
        return 1 if bad else 0
    args.out.mkdir(parents=True, exist_ok=True)
    for d in demos:
        (args.out / file_name(d)).write_text(format_demonstration(d), encoding="utf-8")
        print(f"wrote {args.out / file_name(d)} ({d.n_samples} samples)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
