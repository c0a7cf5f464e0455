"""Tracking a tip path through a fixed entry point, and the Fig. 5 joint-limit experiment.

Pure functions on numpy arrays (no I/O): ``twin.cli.ik_limits`` writes the
CSV and the figure.

Fig. 5 of the paper: the same reference tip path is tracked through the same
entry point (the RCM) once with the default joint limits and once with joint 1
limited to [-1.00, 0.40] rad (Table 2, modified set). With the modified
limits the arctangent saturation (eqs. 10-14) keeps joint 1 inside its range
and the other joints compensate, using the free roll about the tool axis.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .kinematics import FloatArray, Meca500
from .params import DEFAULT_LIMITS, MODIFIED_LIMITS, JointLimits
from .rcm import RcmSolver

#: The experiment's entry point (RCM), robot base frame, metres: the top of
#: the paper's phantom (x 0.16..0.20, y -0.05..0.05, z up to 0.14).
FIG5_ENTRY_M = (0.18, 0.0, 0.14)

#: A configuration with the tool roughly vertical above the entry; the
#: starting guess for the phase-1 solve that puts the tip at the entry.
UPRIGHT_GUESS_Q = (0.35, 0.16, -0.28, -1.5, 1.09, -0.13)


def fig5_reference_path(entry: npt.ArrayLike = FIG5_ENTRY_M, n_points: int = 401) -> FloatArray:
    """(n, 3) tip path below the entry: 30 -> 50 mm deep while sweeping
    +-20 mm sideways in y and 10 mm in x.

    Chosen so that under the default limits joint 1 swings past 0.40 rad
    while no joint comes near its limit, and so that with joint 1 limited
    to [-1.00, 0.40] rad the remaining joints can still track it.
    """
    e = np.asarray(entry, dtype=float)
    t = np.linspace(0.0, 1.0, int(n_points))
    path: FloatArray = e + np.c_[-0.01 * np.sin(np.pi * t), 0.02 * np.sin(2 * np.pi * t), -(0.03 + 0.02 * t)]
    return path


@dataclass(frozen=True)
class TrackingRun:
    """Joint trajectory and errors of one tracked path (errors in metres)."""

    limits: JointLimits
    path: FloatArray  # (n, 3) tip targets
    q: FloatArray  # (n, 6)
    tip_error: FloatArray  # (n,)
    rcm_error: FloatArray  # (n,)
    iterations: npt.NDArray[np.int_]  # (n,)
    converged: npt.NDArray[np.bool_]  # (n,) bool


def track_path(
    robot: Meca500,
    limits: JointLimits,
    path: npt.ArrayLike,
    entry: Iterable[float],
    q_guess: Iterable[float] = UPRIGHT_GUESS_Q,
    max_iterations: int = 500,
) -> TrackingRun:
    """Put the tip at the entry (phase 1), then track ``path`` with the RCM at ``entry`` (phase 3)."""
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 1:
        raise ValueError(f"path must be an (n, 3) array of tip targets, got shape {path.shape}")
    solver = RcmSolver(robot, limits, max_iterations=max_iterations)
    q = solver.solve_free(entry, q_guess).q
    n = len(path)
    qs = np.empty((n, 6))
    te, re, its, conv = np.empty(n), np.empty(n), np.empty(n, dtype=int), np.empty(n, dtype=bool)
    for i, target in enumerate(path):
        r = solver.solve(target, entry, q)
        q = r.q
        qs[i], te[i], re[i], its[i], conv[i] = r.q, r.tip_error, r.rcm_error, r.iterations, r.converged
    return TrackingRun(limits, path, qs, te, re, its, conv)


def fig5_experiment(
    robot: Meca500 | None = None, entry: tuple[float, float, float] = FIG5_ENTRY_M, n_points: int = 401
) -> tuple[TrackingRun, TrackingRun]:
    """Both runs of Fig. 5: (default, modified)."""
    robot = robot or Meca500()
    path = fig5_reference_path(entry, n_points)
    return track_path(robot, DEFAULT_LIMITS, path, entry), track_path(robot, MODIFIED_LIMITS, path, entry)
