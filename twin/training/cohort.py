"""A population of simulated trainees, the paper's Table 3, and the one-standard-deviation band check.

Pure numpy on top of :mod:`twin.trainee` and :mod:`twin.assessment` (no I/O):

- :data:`PAPER_TABLE3`: the paper's Table 3 (mean and standard deviation of each criterion over the
  last two trials of every participant, per group), in SI units, keyed by the criteria's names in
  :class:`twin.assessment.TrialScore`.
- :class:`ParamSpread` and :class:`TraineePopulation`: the mean and spread of each parameter of
  :class:`twin.trainee.TraineeParams` over trainees; :meth:`TraineePopulation.sample` draws a seeded
  cohort. The calibrated population is :func:`load_calibration`'s (fitted by
  :mod:`twin.training.calibrate`, stored in ``assets/cohort_calibration.json``).
- :data:`PROTOCOL`: the paper's three groups (section 4.3): group 1 without haptics, group 2 with
  haptics in every trial, group 3 trained with haptics and evaluated without; the evaluation trials
  are the last two (:func:`trial_plan`).
- :func:`simulate_hand_path`: the trainee model alone (no IK, gate or arm), the fast path the
  calibration runs; :func:`score_path` scores a path with the study's scoring window.
- :func:`band_check`: is a simulated group's mean inside the paper's mean +- one standard deviation
  on every criterion?
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.assessment import TrialScore, score_trial
from twin.trainee import TraineeParams

#: The criteria of Table 3, in the paper's order: (TrialScore field, label, factor to the paper's unit).
CRITERIA: tuple[tuple[str, str, float], ...] = (
    ("t_tot_s", "t_tot (s)", 1.0),
    ("path_length_m", "path length (mm)", 1e3),
    ("mean_velocity_m_s", "mean velocity (mm/s)", 1e3),
    ("mean_acceleration_m_s2", "mean acceleration (mm/s^2)", 1e3),
    ("mean_deviation_m", "mean deviation (mm)", 1e3),
    ("targeting_accuracy_m", "targeting accuracy (mm)", 1e3),
)
CRITERION_NAMES = tuple(c[0] for c in CRITERIA)

#: The groups of the paper's protocol, in order.
GROUPS = ("group1", "group2", "group3")

#: The paper's Table 3 in SI units: group -> criterion -> (mean, standard deviation).
PAPER_TABLE3: dict[str, dict[str, tuple[float, float]]] = {
    "group1": {
        "t_tot_s": (52.07, 28.09),
        "path_length_m": (257.65e-3, 64.92e-3),
        "mean_velocity_m_s": (5.28e-3, 1.91e-3),
        "mean_acceleration_m_s2": (22.58e-3, 8.65e-3),
        "mean_deviation_m": (1.63e-3, 0.32e-3),
        "targeting_accuracy_m": (1.13e-3, 3.03e-3),
    },
    "group2": {
        "t_tot_s": (32.98, 10.89),
        "path_length_m": (178.32e-3, 29.81e-3),
        "mean_velocity_m_s": (5.32e-3, 1.49e-3),
        "mean_acceleration_m_s2": (21.66e-3, 5.12e-3),
        "mean_deviation_m": (1.28e-3, 0.33e-3),
        "targeting_accuracy_m": (2.22e-3, 1.26e-3),
    },
    "group3": {
        "t_tot_s": (44.49, 16.83),
        "path_length_m": (232.97e-3, 58.84e-3),
        "mean_velocity_m_s": (5.31e-3, 2.01e-3),
        "mean_acceleration_m_s2": (24.53e-3, 11.46e-3),
        "mean_deviation_m": (1.48e-3, 0.23e-3),
        "targeting_accuracy_m": (0.72e-3, 0.94e-3),
    },
}

#: Participants per group in the paper (section 4.3).
PAPER_GROUP_SIZES = {"group1": 6, "group2": 5, "group3": 5}

#: The Savitzky-Golay window (s) the study scores criterion 5 with. The paper gives no window;
#: :func:`twin.assessment.score_trial`'s default (0.5 s) cannot give the paper's deviation with its
#: velocity and acceleration (docs/cohort.md, "The scoring window"), a window of seconds can.
STUDY_SG_WINDOW_S = 6.0

#: The control rate (Hz) of the study's rehearsals and of the calibration's fast path.
STUDY_RATE_HZ = 50.0

#: The stone the study's trainees reach (the paper: "the same scenario in each trial").
STUDY_STONE = "stone_lower"


class CohortError(ValueError):
    """A bad population, protocol or cohort argument (the message names it)."""


@dataclass(frozen=True)
class ParamSpread:
    """One parameter over trainees: log-normal with this mean and coefficient of variation (0: constant)."""

    mean: float
    cv: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mean) and self.mean >= 0.0):
            raise CohortError(f"a parameter's mean must be finite and >= 0, got {self.mean!r}")
        if not (math.isfinite(self.cv) and 0.0 <= self.cv <= 3.0):
            raise CohortError(f"a parameter's coefficient of variation must be in [0, 3], got {self.cv!r}")

    def draw(self, rng: np.random.Generator) -> float:
        """One trainee's value (always draws one normal, so a cohort's draws do not depend on the spreads)."""
        z = float(rng.standard_normal())
        if self.mean == 0.0 or self.cv == 0.0:
            return float(self.mean)
        s2 = math.log1p(self.cv * self.cv)
        return float(math.exp(math.log(self.mean) - s2 / 2.0 + math.sqrt(s2) * z))


#: TraineeParams fields that a population spreads (in this order of draws).
POPULATION_FIELDS = (
    "speed_m_s",
    "reaction_delay_s",
    "hesitation_s",
    "aim_error_fraction",
    "wander_amplitude_m",
    "wander_period_s",
    "tremor_amplitude_m",
    "tremor_frequency_hz",
    "learning_rate_per_trial",
    "haptic_compliance",
    "haptic_learning_gain",
)


@dataclass(frozen=True)
class TraineePopulation:
    """Mean and spread of each trainee parameter over a population (SI units in the names).

    ``wander_period_s`` is the centre of a trainee's wander periods; each trainee's periods are drawn in
    ``centre * (1 - wander_period_spread, 1 + wander_period_spread)``. ``corrections_near_kidney`` is
    the same for every trainee."""

    speed_m_s: ParamSpread
    reaction_delay_s: ParamSpread
    hesitation_s: ParamSpread
    aim_error_fraction: ParamSpread
    wander_amplitude_m: ParamSpread
    wander_period_s: ParamSpread
    tremor_amplitude_m: ParamSpread
    tremor_frequency_hz: ParamSpread
    learning_rate_per_trial: ParamSpread
    haptic_compliance: ParamSpread
    haptic_learning_gain: ParamSpread
    corrections_near_kidney: int = 2
    wander_period_spread: float = 0.5
    port_focus_radius_m: float = 0.015
    stone_focus_radius_m: float = 0.01
    inside_wander_fraction: float = 0.5

    def __post_init__(self) -> None:
        for name in POPULATION_FIELDS:
            if not isinstance(getattr(self, name), ParamSpread):
                raise CohortError(f"population field {name} must be a ParamSpread, got {getattr(self, name)!r}")
        if self.learning_rate_per_trial.mean >= 0.9:
            raise CohortError(f"learning_rate_per_trial's mean must be < 0.9, got {self.learning_rate_per_trial.mean}")
        if not (0.0 <= self.wander_period_spread < 1.0):
            raise CohortError(f"wander_period_spread must be in [0, 1), got {self.wander_period_spread!r}")
        if self.speed_m_s.mean <= 0 or self.wander_period_s.mean <= 0 or self.tremor_frequency_hz.mean <= 0:
            raise CohortError("speed_m_s, wander_period_s and tremor_frequency_hz need a mean > 0")

    def sample(self, n: int, seed: int) -> tuple[TraineeParams, ...]:
        """``n`` trainees drawn with ``seed`` (trainee ``i``'s own model seed is ``seed * 1000 + i``).

        Trainee ``i`` is the same for any ``n`` > ``i``, and for any spreads' values (common random numbers:
        the calibration compares populations on the same draws)."""
        if not (isinstance(n, int) and n >= 1):
            raise CohortError(f"a cohort needs at least one trainee, got {n!r}")
        out = []
        for i in range(n):
            rng = np.random.default_rng([int(seed), i])
            values = {name: getattr(self, name).draw(rng) for name in POPULATION_FIELDS}
            centre = values.pop("wander_period_s")
            values["learning_rate_per_trial"] = min(values["learning_rate_per_trial"], 0.9)
            out.append(
                TraineeParams(
                    **values,
                    wander_period_s=(
                        centre * (1.0 - self.wander_period_spread),
                        centre * (1.0 + self.wander_period_spread),
                    ),
                    corrections_near_kidney=self.corrections_near_kidney,
                    port_focus_radius_m=self.port_focus_radius_m,
                    stone_focus_radius_m=self.stone_focus_radius_m,
                    inside_wander_fraction=self.inside_wander_fraction,
                    seed=int(seed) * 1000 + i,
                )
            )
        return tuple(out)

    def to_json(self) -> dict:
        d: dict = {name: dataclasses.asdict(getattr(self, name)) for name in POPULATION_FIELDS}
        d["corrections_near_kidney"] = self.corrections_near_kidney
        d["wander_period_spread"] = self.wander_period_spread
        d["port_focus_radius_m"] = self.port_focus_radius_m
        d["stone_focus_radius_m"] = self.stone_focus_radius_m
        d["inside_wander_fraction"] = self.inside_wander_fraction
        return d

    @classmethod
    def from_json(cls, d: Mapping) -> TraineePopulation:
        try:
            kwargs = {name: ParamSpread(float(d[name]["mean"]), float(d[name]["cv"])) for name in POPULATION_FIELDS}
            return cls(
                **kwargs,
                corrections_near_kidney=int(d["corrections_near_kidney"]),
                wander_period_spread=float(d["wander_period_spread"]),
                port_focus_radius_m=float(d["port_focus_radius_m"]),
                stone_focus_radius_m=float(d["stone_focus_radius_m"]),
                inside_wander_fraction=float(d["inside_wander_fraction"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CohortError(f"not a trainee population: {exc}") from None

    def with_means(self, **means: float) -> TraineePopulation:
        """The same population with some parameters' means replaced (their spreads kept)."""
        unknown = set(means) - set(POPULATION_FIELDS)
        if unknown:
            raise CohortError(f"unknown population parameter(s) {sorted(unknown)}")
        changes: dict[str, object] = {k: ParamSpread(float(v), getattr(self, k).cv) for k, v in means.items()}
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]  # only ParamSpread fields, checked above


#: The uncalibrated model: today's default trainee (TraineeParams()) for everybody, no spread.
UNCALIBRATED_POPULATION = TraineePopulation(
    speed_m_s=ParamSpread(TraineeParams.speed_m_s),
    reaction_delay_s=ParamSpread(0.0),
    hesitation_s=ParamSpread(0.0),
    aim_error_fraction=ParamSpread(0.0),
    wander_amplitude_m=ParamSpread(TraineeParams.wander_amplitude_m),
    wander_period_s=ParamSpread(4.5),
    tremor_amplitude_m=ParamSpread(TraineeParams.tremor_amplitude_m),
    tremor_frequency_hz=ParamSpread(10.0),
    learning_rate_per_trial=ParamSpread(0.0),
    haptic_compliance=ParamSpread(1.0),
    haptic_learning_gain=ParamSpread(0.0),
    corrections_near_kidney=0,
    wander_period_spread=2.5 / 4.5,
    port_focus_radius_m=TraineeParams.port_focus_radius_m,
    stone_focus_radius_m=0.0,
    inside_wander_fraction=1.0,
)

#: The fitted population's file in the shipped assets (written by ``python -m twin.training.calibrate``).
CALIBRATION_ASSET = "cohort_calibration.json"


def calibration_file() -> Path:
    """Where the fitted population is stored: ``assets/cohort_calibration.json``."""
    import assets

    return assets.path(CALIBRATION_ASSET)


def load_calibration(path: Path | None = None) -> tuple[TraineePopulation, dict]:
    """The calibrated population and the calibration's record (how it was found, its result)."""
    path = calibration_file() if path is None else Path(path)
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CohortError(f"cannot read the cohort calibration {path}: {exc}") from None
    if doc.get("format") != "pcnl-twin-cohort-calibration" or doc.get("format_version") != 1:
        raise CohortError(f"{path} is not a pcnl-twin cohort calibration (format version 1)")
    return TraineePopulation.from_json(doc["population"]), doc


# --------------------------------------------------------------------------- the protocol


@dataclass(frozen=True)
class PlannedTrial:
    """One trial of a trainee in the study's protocol."""

    trial_index: int  # 1-based
    haptics: bool
    phase: str  # "train" or "test" (the evaluation trials)


def trial_plan(group: str, trials: int) -> tuple[PlannedTrial, ...]:
    """The trials of one trainee of ``group`` (section 4.3): the last ``min(2, trials)`` are the evaluation.

    group1: never haptics; group2: haptics in every trial; group3: haptics in the training trials, none in
    the evaluation trials."""
    if group not in GROUPS:
        raise CohortError(f"unknown group {group!r}; the protocol has {list(GROUPS)}")
    if not (isinstance(trials, int) and 1 <= trials <= 50):
        raise CohortError(f"trials per trainee must be 1..50, got {trials!r}")
    n_test = min(2, trials)
    plan = []
    for k in range(1, trials + 1):
        test = k > trials - n_test
        haptics = {"group1": False, "group2": True, "group3": not test}[group]
        plan.append(PlannedTrial(k, haptics, "test" if test else "train"))
    return tuple(plan)


def practice_before(params: TraineeParams, plan: Sequence[PlannedTrial], trial_index: int) -> float:
    """Practice before trial ``trial_index``: 1 per earlier trial, ``1 + haptic_learning_gain`` with haptics."""
    return float(
        sum(1.0 + (params.haptic_learning_gain if t.haptics else 0.0) for t in plan if t.trial_index < trial_index)
    )


def params_for_trial(params: TraineeParams, plan: Sequence[PlannedTrial], trial_index: int) -> TraineeParams:
    """The trainee as it is at the start of trial ``trial_index`` (its practice set; its own seed per trial)."""
    return dataclasses.replace(
        params, practice_trials=practice_before(params, plan, trial_index), seed=params.seed * 100 + trial_index
    )


# --------------------------------------------------------------------------- fast path and scoring


@dataclass(frozen=True)
class TrialGeometry:
    """Where a trial starts (the tip at the scene's home pose), the port's centre and the stone (m)."""

    start_m: tuple[float, float, float]
    port_m: tuple[float, float, float]
    stone_m: tuple[float, float, float]

    @classmethod
    def from_scene(cls, scene, stone: str = STUDY_STONE) -> TrialGeometry:
        if stone not in scene.stone_centers:
            raise CohortError(f"unknown stone {stone!r}; the scene has {sorted(scene.stone_centers)}")
        tip = scene.robot().tip(np.asarray(scene.home_q, float))
        v3 = lambda v: (float(v[0]), float(v[1]), float(v[2]))  # noqa: E731 - a one-line converter
        return cls(v3(tip), v3(scene.port.center_m), v3(scene.stone_centers[stone]))


def simulate_hand_path(params: TraineeParams, geometry: TrialGeometry, rate_hz: float = STUDY_RATE_HZ) -> np.ndarray:
    """The trainee's hand path (M, 3) without haptics, IK, gate or arm: the calibration's fast path.

    The tip follows the hand closely when nothing is rejected (the rehearsal's teleoperation and arm add
    little: docs/cohort.md, "The fast path")."""
    from twin.trainee import SimulatedTrainee

    dt = 1.0 / float(rate_hz)
    op = SimulatedTrainee(geometry.start_m, geometry.port_m, geometry.stone_m, params)
    xs = []
    t = 0.0
    zero = (0.0, 0.0, 0.0)
    while not op.done(t):
        t += dt
        xs.append(op.step(t, dt, zero))
    return np.array(xs)


def score_path(tip_m: np.ndarray, rate_hz: float, stone_m, sg_window_s: float = STUDY_SG_WINDOW_S) -> TrialScore:
    """The six criteria of a trial's tip path with the study's scoring window (:data:`STUDY_SG_WINDOW_S`)."""
    return score_trial(tip_m, 1.0 / float(rate_hz), stone_m, sg_window_s=sg_window_s)


# --------------------------------------------------------------------------- the band check


@dataclass(frozen=True)
class BandRow:
    criterion: str
    sim_mean: float
    sim_std: float
    paper_mean: float
    paper_std: float

    @property
    def inside(self) -> bool:
        """The simulated mean is within the paper's mean +- one standard deviation."""
        return abs(self.sim_mean - self.paper_mean) <= self.paper_std

    @property
    def z(self) -> float:
        """(simulated mean - paper mean) / paper standard deviation."""
        return (self.sim_mean - self.paper_mean) / self.paper_std


@dataclass(frozen=True)
class BandCheck:
    group: str
    trials: int  # scored trials in the simulated group
    rows: tuple[BandRow, ...]

    @property
    def ok(self) -> bool:
        return all(r.inside for r in self.rows)

    def failures(self) -> tuple[str, ...]:
        return tuple(r.criterion for r in self.rows if not r.inside)

    def describe(self) -> str:
        lines = [f"{self.group}: {self.trials} trials, {'inside' if self.ok else 'OUTSIDE'} the paper's 1-sd band"]
        for (name, label, k), r in zip(CRITERIA, self.rows, strict=True):
            assert name == r.criterion
            lines.append(
                f"  {label:28s} sim {r.sim_mean * k:8.2f} +- {r.sim_std * k:6.2f}   paper {r.paper_mean * k:8.2f} +- "
                f"{r.paper_std * k:6.2f}   z {r.z:+.2f} {'ok' if r.inside else 'OUT'}"
            )
        return "\n".join(lines)


def summarize(scores: Sequence[TrialScore]) -> dict[str, tuple[float, float]]:
    """Mean and (population) standard deviation of each criterion over trials."""
    if not scores:
        raise CohortError("no trials to summarise")
    out = {}
    for name in CRITERION_NAMES:
        v = np.array([getattr(s, name) for s in scores], float)
        out[name] = (float(v.mean()), float(v.std()))
    return out


def band_check(scores: Sequence[TrialScore], group: str = "group1") -> BandCheck:
    """Is the mean of each criterion over ``scores`` inside the paper's ``group`` mean +- one sd?"""
    if group not in PAPER_TABLE3:
        raise CohortError(f"unknown group {group!r}; the paper has {list(PAPER_TABLE3)}")
    summary = summarize(scores)
    rows = tuple(BandRow(name, *summary[name], *PAPER_TABLE3[group][name]) for name in CRITERION_NAMES)
    return BandCheck(group, len(scores), rows)


def fast_group_scores(
    population: TraineePopulation,
    geometry: TrialGeometry,
    *,
    group: str = "group1",
    trainees: int = 6,
    trials: int = 5,
    seed: int = 0,
    rate_hz: float = STUDY_RATE_HZ,
    sg_window_s: float = STUDY_SG_WINDOW_S,
) -> list[TrialScore]:
    """The evaluation trials' scores of a simulated group on the fast path (group 1 only: no haptics)."""
    if group != "group1":
        raise CohortError("the fast path has no haptic field: only group1 (no haptics) can run on it")
    plan = trial_plan(group, trials)
    out = []
    for params in population.sample(trainees, seed):
        for t in plan:
            if t.phase != "test":
                continue
            path = simulate_hand_path(params_for_trial(params, plan, t.trial_index), geometry, rate_hz)
            out.append(score_path(path, rate_hz, geometry.stone_m, sg_window_s))
    return out
