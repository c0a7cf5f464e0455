"""Calibrate the simulated trainee population to the paper's group 1 (Table 3), reproducibly.

``python -m twin.training.calibrate [--out assets/cohort_calibration.json] [--trainees 6] [--seed 0]
[--max-evaluations 80]`` fits the means of the parameters in :data:`FITTED` (in log space, Nelder-Mead,
scipy.optimize) so that a seeded simulated group 1 (no haptics, five trials, scored on the last two like
the paper) has the paper's group-1 means: the objective is the sum over the six criteria of
``z ** 2 + 10 * max(0, |z| - 0.5) ** 2`` with ``z = (sim mean - paper mean) / paper sd`` (:func:`objective`).
Everything else is fixed by :data:`PRIOR` (documented assumptions, docs/cohort.md). Each evaluation runs
the trainee model on the fast path (:func:`twin.training.cohort.simulate_hand_path`: the model alone, no
IK/gate/arm) on the same seeded cohort (common random numbers: the objective is deterministic) and scores it with
:func:`twin.assessment.score_trial` at the study's rate and window. The result, with the fit's record
(start, end, objective, band check, evaluations), is written as JSON; ``assets/cohort_calibration.json``
(:func:`twin.training.cohort.calibration_file`) is what the study and the tests load.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from twin.training.cohort import (
    CRITERION_NAMES,
    PAPER_TABLE3,
    STUDY_RATE_HZ,
    STUDY_SG_WINDOW_S,
    STUDY_STONE,
    BandCheck,
    ParamSpread,
    TraineePopulation,
    TrialGeometry,
    band_check,
    calibration_file,
    fast_group_scores,
)

#: The population before the fit: the fitted parameters' starting means, and every other parameter's
#: value (assumptions, not fitted: Table 3 has only the last two trials, so it cannot tell learning or
#: the haptic response apart from the rest; docs/cohort.md).
PRIOR = TraineePopulation(
    speed_m_s=ParamSpread(0.0032, 0.3),
    reaction_delay_s=ParamSpread(0.4, 0.25),
    hesitation_s=ParamSpread(3.3, 0.5),
    aim_error_fraction=ParamSpread(0.1, 0.3),
    wander_amplitude_m=ParamSpread(0.007, 0.3),
    wander_period_s=ParamSpread(2.7, 0.2),
    tremor_amplitude_m=ParamSpread(6.5e-5, 0.3),
    tremor_frequency_hz=ParamSpread(10.0, 0.1),
    learning_rate_per_trial=ParamSpread(0.1, 0.3),
    haptic_compliance=ParamSpread(1.0, 0.2),
    haptic_learning_gain=ParamSpread(0.5, 0.3),
    corrections_near_kidney=2,
    wander_period_spread=0.5,
)

#: The population means the fit moves (each within its bounds, SI units).
FITTED: dict[str, tuple[float, float]] = {
    "speed_m_s": (0.0005, 0.02),
    "hesitation_s": (0.0, 20.0),
    "wander_amplitude_m": (0.0002, 0.01),
    "wander_period_s": (0.5, 10.0),
    "tremor_amplitude_m": (1e-6, 5e-4),
}


@dataclass(frozen=True)
class CalibrationResult:
    population: TraineePopulation
    check: BandCheck
    objective: float
    evaluations: int
    start_objective: float


#: Criteria further than this from the paper's mean (in paper sds) cost extra: the fast path's margin, since the
#: full rehearsal's gate, holding a tip that wanders into a wall, shortens paths (docs/cohort.md, "The fast path").
MARGIN_Z = 0.5


def objective(check: BandCheck) -> float:
    """Sum over the criteria of the squared distance to the paper's mean in paper standard deviations, plus
    ten times the squared excess over :data:`MARGIN_Z`."""
    return float(sum(r.z**2 + 10.0 * max(0.0, abs(r.z) - MARGIN_Z) ** 2 for r in check.rows))


def _population(x: np.ndarray, prior: TraineePopulation) -> TraineePopulation:
    means = {}
    for (name, (lo, hi)), v in zip(FITTED.items(), x, strict=True):
        means[name] = float(min(max(math.exp(v), lo), hi)) if name != "hesitation_s" else float(min(max(v, lo), hi))
    return prior.with_means(**means)


def _x0(prior: TraineePopulation) -> np.ndarray:
    return np.array(
        [getattr(prior, n).mean if n == "hesitation_s" else math.log(getattr(prior, n).mean) for n in FITTED]
    )


def calibrate(
    geometry: TrialGeometry,
    *,
    prior: TraineePopulation = PRIOR,
    trainees: int = 6,
    trials: int = 5,
    seed: int = 0,
    rate_hz: float = STUDY_RATE_HZ,
    sg_window_s: float = STUDY_SG_WINDOW_S,
    max_evaluations: int = 80,
    log=None,
) -> CalibrationResult:
    """Fit :data:`FITTED` of ``prior`` to the paper's group 1 (module docstring)."""
    from scipy.optimize import minimize

    def check_of(pop: TraineePopulation) -> BandCheck:
        scores = fast_group_scores(
            pop, geometry, trainees=trainees, trials=trials, seed=seed, rate_hz=rate_hz, sg_window_s=sg_window_s
        )
        return band_check(scores, "group1")

    count = 0

    def f(x: np.ndarray) -> float:
        nonlocal count
        count += 1
        pop = _population(x, prior)
        val = objective(check_of(pop))
        if log is not None:
            means = ", ".join(f"{n}={getattr(pop, n).mean:.4g}" for n in FITTED)
            log(f"[{count:3d}] objective {val:8.3f}  {means}")
        return val

    x0 = _x0(prior)
    start = f(x0)
    res = minimize(f, x0, method="Nelder-Mead", options={"maxfev": max_evaluations, "xatol": 1e-3, "fatol": 1e-3})
    best = _population(np.asarray(res.x), prior)
    check = check_of(best)
    return CalibrationResult(best, check, objective(check), count, start)


def calibration_document(
    result: CalibrationResult, *, trainees: int, trials: int, seed: int, rate_hz: float, sg_window_s: float, stone: str
) -> dict:
    return {
        "format": "pcnl-twin-cohort-calibration",
        "format_version": 1,
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "how": (
            "python -m twin.training.calibrate: Nelder-Mead (scipy.optimize.minimize) over the log of the fitted "
            "population means, objective = sum over the six criteria of ((sim mean - paper mean) / paper sd)^2 "
            "for a seeded simulated group 1 on the fast path (trainee model alone), scored with "
            "twin.assessment.score_trial; see docs/cohort.md"
        ),
        "fitted": list(FITTED),
        "cohort": {"group": "group1", "trainees": trainees, "trials": trials, "seed": seed, "stone": stone},
        "rate_hz": rate_hz,
        "sg_window_s": sg_window_s,
        "evaluations": result.evaluations,
        "objective_start": result.start_objective,
        "objective": result.objective,
        "band_check": {
            r.criterion: {
                "sim_mean": r.sim_mean,
                "sim_std": r.sim_std,
                "paper_mean": r.paper_mean,
                "paper_std": r.paper_std,
                "z": r.z,
                "inside": r.inside,
            }
            for r in result.check.rows
        },
        "population": result.population.to_json(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m twin.training.calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="default: assets/cohort_calibration.json")
    p.add_argument("--trainees", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-evaluations", type=int, default=80)
    p.add_argument("--sg-window-s", type=float, default=STUDY_SG_WINDOW_S)
    args = p.parse_args(argv)
    out = calibration_file() if args.out is None else args.out
    from twin.scene import load_scene

    geometry = TrialGeometry.from_scene(load_scene(), STUDY_STONE)
    result = calibrate(
        geometry,
        trainees=args.trainees,
        seed=args.seed,
        sg_window_s=args.sg_window_s,
        max_evaluations=args.max_evaluations,
        log=lambda s: print(s, flush=True),
    )
    print(result.check.describe())
    doc = calibration_document(
        result,
        trainees=args.trainees,
        trials=5,
        seed=args.seed,
        rate_hz=STUDY_RATE_HZ,
        sg_window_s=args.sg_window_s,
        stone=STUDY_STONE,
    )
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")
    assert set(CRITERION_NAMES) == set(PAPER_TABLE3["group1"])
    return 0 if result.check.ok else 1


if __name__ == "__main__":
    sys.exit(main())
