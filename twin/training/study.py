"""The simulated cohort study (``pcnl-twin study``): the paper's protocol on the calibrated trainee population.

Section 4.3 of the paper: three exclusive groups, five trials per participant, the last two are the
evaluation; group 1 never has haptics, group 2 has haptics in every trial, group 3 has haptics in the
training trials and none in the evaluation trials (:func:`twin.training.cohort.trial_plan`).

Each simulated trainee is drawn from the calibrated population (:data:`twin.training.cohort`,
``assets/cohort_calibration.json``); each of its trials is a full pure-sim rehearsal
(:func:`twin.rehearsal.run_rehearsal`: trainee -> IK -> gate -> twin arm -> haptic field) at
:data:`~twin.training.cohort.STUDY_RATE_HZ`, recorded as its own MCAP file, scored with the study's
scoring window (:func:`twin.training.cohort.score_path`) and stored in the trainee database
(:class:`twin.training.db.TrainingDB`). Trainees run in parallel (one task per trainee, a
``ProcessPoolExecutor`` of ``jobs`` workers; ``jobs=1`` runs in this process).

Writes into ``out``: ``table3.txt`` and ``table3.json`` (mean +- sd per group over the evaluation trials,
the paper's value beside each cell), ``fig9.png`` (box plots of the five criteria of Fig. 9 per group),
``fig10.png`` (targeting accuracy, Fig. 10), ``criteria_per_trial.png`` (each criterion's mean +- sd per
trial and group: the learning curves), ``study.sqlite`` (the database; its group is the paper's group
number, :func:`db_group`) and ``recordings/<trainee>/trial-<k>.mcap``. Each recording has the
rehearsal's own channels (its ``trial/end`` scores with the assessment's default window) and
``study/score``: the criteria the study stores, with its window.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from twin.assessment import TrialScore
from twin.training.cohort import (
    CRITERIA,
    GROUPS,
    PAPER_TABLE3,
    STUDY_RATE_HZ,
    STUDY_SG_WINDOW_S,
    STUDY_STONE,
    CohortError,
    TraineePopulation,
    load_calibration,
    params_for_trial,
    score_path,
    summarize,
    trial_plan,
)

#: The recording's channel with the study's score of the trial.
TOPIC_STUDY_SCORE = "study/score"
MAX_TRAINEES = 200
MAX_JOBS = 64


class StudyError(ValueError):
    """A study that cannot run as asked (bad argument, output folder in use); the message says why."""


@dataclass(frozen=True)
class StudyConfig:
    out: Path
    groups: int = 3
    trainees: int = 6
    trials: int = 5
    seed: int = 0
    jobs: int = 1
    rate_hz: float = STUDY_RATE_HZ
    stone: str = STUDY_STONE
    scene_path: Path | None = None
    sg_window_s: float = STUDY_SG_WINDOW_S

    def __post_init__(self) -> None:
        if not (isinstance(self.groups, int) and 1 <= self.groups <= len(GROUPS)):
            raise StudyError(f"--groups must be 1, 2 or 3 (the paper's groups, in order), got {self.groups!r}")
        if not (isinstance(self.trainees, int) and 1 <= self.trainees <= MAX_TRAINEES):
            raise StudyError(f"--trainees must be 1..{MAX_TRAINEES} per group, got {self.trainees!r}")
        if not (isinstance(self.trials, int) and 1 <= self.trials <= 50):
            raise StudyError(f"--trials must be 1..50 per trainee, got {self.trials!r}")
        if not (isinstance(self.jobs, int) and 1 <= self.jobs <= MAX_JOBS):
            raise StudyError(f"--jobs must be 1..{MAX_JOBS} worker processes, got {self.jobs!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**31):
            raise StudyError(f"--seed must be an integer 0..2^31-1, got {self.seed!r}")
        if not (math.isfinite(self.rate_hz) and 20.0 <= self.rate_hz <= 1000.0):
            raise StudyError(f"the rate must be 20..1000 Hz, got {self.rate_hz!r}")

    @property
    def group_names(self) -> tuple[str, ...]:
        return GROUPS[: self.groups]


@dataclass(frozen=True)
class StudyTrial:
    group: str
    trainee_id: str
    trial_index: int
    haptics: bool
    phase: str
    score: TrialScore  # the study's (window sg_window_s): the table's, the database's
    rehearsal_score: TrialScore  # the rehearsal's own (the assessment's default window), as in trial/end
    recording: str
    rejected: int
    wall_time_s: float
    tip_m: np.ndarray | None = None  # kept only when asked (tests)


@dataclass(frozen=True)
class StudyResult:
    config: StudyConfig
    trials: tuple[StudyTrial, ...]
    files: dict[str, Path]

    def evaluation(self, group: str) -> list[StudyTrial]:
        return [t for t in self.trials if t.group == group and t.phase == "test"]


def db_group(group: str) -> str:
    """The group as the database stores it: the paper's group number ("1", "2", "3"), the key under which
    :mod:`twin.training.report` shows the paper's Table 3 beside the cohort's."""
    return str(GROUPS.index(group) + 1)


def trainee_id(group: str, index: int) -> str:
    return f"{group}-t{index + 1:02d}"


def group_seed(seed: int, group: str) -> int:
    """The cohort seed of a group: groups are exclusive, so each draws its own trainees; group 1 of
    ``--seed 0`` is the calibration's cohort."""
    return seed * len(GROUPS) + GROUPS.index(group)


# --------------------------------------------------------------------------- one trainee (in a worker)


@dataclass(frozen=True)
class _Task:
    group: str
    index: int
    params: Any  # TraineeParams (practice 0)
    config: StudyConfig
    field_ids: dict[str, str]


class _Context:
    """What a worker builds once: the scene, the gate, the twin world and the stone's baked field."""

    def __init__(self, config: StudyConfig):
        from haptics.defaults import default_field
        from twin.gate import SafetyGate
        from twin.scene import load_scene
        from twin.world import TwinWorld

        self.scene = load_scene(config.scene_path)
        self.gate = SafetyGate(self.scene)
        self._stack = contextlib.ExitStack()
        self.world = self._stack.enter_context(TwinWorld(self.scene))
        self.field = default_field(self.scene, target=config.stone)

    def close(self) -> None:
        self._stack.close()


_WORKER: _Context | None = None


def _worker_init(config: StudyConfig) -> None:
    global _WORKER
    import atexit

    _WORKER = _Context(config)
    atexit.register(_WORKER.close)


def _score_json(score: TrialScore) -> dict[str, Any]:
    return {k: bool(v) if k == "reached_goal" else float(v) for k, v in score.as_dict().items()}


def _run_trainee(task: _Task, ctx: _Context | None = None, keep_paths: bool = False) -> list[StudyTrial]:
    from twin.recording.writer import SessionRecorder
    from twin.rehearsal import run_rehearsal

    ctx = ctx if ctx is not None else _WORKER
    if ctx is None:
        raise RuntimeError("the study worker was not initialised")
    cfg = task.config
    tid = trainee_id(task.group, task.index)
    plan = trial_plan(task.group, cfg.trials)
    folder = Path(cfg.out) / "recordings" / tid
    folder.mkdir(parents=True, exist_ok=True)
    stone_c = ctx.scene.stone_centers[cfg.stone]
    out = []
    for planned in plan:
        params = params_for_trial(task.params, plan, planned.trial_index)
        path = folder / f"trial-{planned.trial_index:02d}.mcap"
        name = f"{tid}-trial{planned.trial_index:02d}"
        meta = {
            "study_group": task.group,
            "trainee_id": tid,
            "trial_index": str(planned.trial_index),
            "phase": planned.phase,
            "trainee_params": json.dumps(dataclasses.asdict(params)),
            "rate_hz": repr(float(cfg.rate_hz)),
        }
        with SessionRecorder(
            path,
            "study",
            scene_path=ctx.scene.path,
            urdf_path=ctx.world.urdf_path,
            field_id=task.field_ids.get(cfg.stone) if planned.haptics else None,
            extra_metadata=meta,
            overwrite=True,
        ) as recorder:
            r = run_rehearsal(
                ctx.scene,
                ctx.gate,
                ctx.world,
                ctx.field if planned.haptics else None,
                cfg.stone,
                haptics=planned.haptics,
                rate_hz=cfg.rate_hz,
                trainee_params=params,
                recorder=recorder,
                trial=name,
            )
            score = score_path(r.tip_m, cfg.rate_hz, stone_c, cfg.sg_window_s)
            end_ns = int(round(float(r.t_s[-1]) * 1e9))
            recorder.record_json(
                TOPIC_STUDY_SCORE,
                {
                    "trial": name,
                    "group": task.group,
                    "trainee_id": tid,
                    "trial_index": planned.trial_index,
                    "phase": planned.phase,
                    "haptics": planned.haptics,
                    "sg_window_s": cfg.sg_window_s,
                    "score": _score_json(score),
                },
                end_ns,
            )
            stats = recorder.close()
        if stats.error is not None or stats.lost:
            raise StudyError(f"the recording {path} is incomplete: {stats.error or f'{stats.lost} records lost'}")
        out.append(
            StudyTrial(
                group=task.group,
                trainee_id=tid,
                trial_index=planned.trial_index,
                haptics=planned.haptics,
                phase=planned.phase,
                score=score,
                rehearsal_score=r.score,
                recording=str(path.resolve()),
                rejected=r.rejected,
                wall_time_s=r.wall_time_s,
                tip_m=r.tip_m if keep_paths else None,
            )
        )
    return out


def _run_trainee_in_worker(task: _Task) -> list[StudyTrial]:
    return _run_trainee(task)


# --------------------------------------------------------------------------- the study


def _prepare_out(out: Path) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK | os.X_OK):
        raise StudyError(f"{out}: the output folder is not writable")
    db = out / "study.sqlite"
    if db.exists():
        raise StudyError(f"{db} already exists: give an empty --out folder (a study never mixes into an old one)")
    return db


def run_study(
    config: StudyConfig,
    *,
    population: TraineePopulation | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    keep_paths: bool = False,
) -> StudyResult:
    """Run the study (module docstring); ``on_progress(done, total)`` counts trials."""
    from haptics.defaults import default_field
    from twin.scene import SceneError, load_scene

    if population is None:
        population, _ = load_calibration()
    db_path = _prepare_out(config.out)
    try:
        scene = load_scene(config.scene_path)
    except SceneError as exc:
        raise StudyError(str(exc)) from None
    if config.stone not in scene.stone_centers:
        raise StudyError(f"unknown stone {config.stone!r}; the scene has {sorted(scene.stone_centers)}")
    field = default_field(scene, target=config.stone)  # baked once here: the workers find it in the cache
    field_ids = {config.stone: Path(getattr(field, "cache_path", "") or "in-memory").name}
    tasks = [
        _Task(group, i, params, config, field_ids)
        for group in config.group_names
        for i, params in enumerate(population.sample(config.trainees, group_seed(config.seed, group)))
    ]
    total = len(tasks) * config.trials
    done = 0
    if on_progress is not None:
        on_progress(0, total)
    results: list[StudyTrial] = []
    from twin.training.db import TrainingDB, TrialRecord

    def store(db: TrainingDB, trials: Sequence[StudyTrial]) -> None:
        nonlocal done
        for t in trials:
            db.add_trial(
                TrialRecord(
                    trainee_id=t.trainee_id,
                    trial_index=t.trial_index,
                    scene=scene.name,
                    stone=config.stone,
                    haptics=t.haptics,
                    score=t.score,
                    recording=t.recording,
                    group=db_group(t.group),
                    phase=t.phase,
                    started_utc=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
                )
            )
        results.extend(trials)
        done += len(trials)
        if on_progress is not None:
            on_progress(done, total)

    with TrainingDB(db_path) as db:
        if config.jobs == 1:
            ctx = _Context(config)
            try:
                for task in tasks:
                    store(db, _run_trainee(task, ctx, keep_paths))
            finally:
                ctx.close()
        else:
            with ProcessPoolExecutor(
                max_workers=min(config.jobs, len(tasks)), initializer=_worker_init, initargs=(config,)
            ) as pool:
                futures = [pool.submit(_run_trainee_in_worker, task) for task in tasks]
                for fut in as_completed(futures):
                    store(db, fut.result())
    order = {g: i for i, g in enumerate(GROUPS)}
    results.sort(key=lambda t: (order[t.group], t.trainee_id, t.trial_index))
    result = StudyResult(config, tuple(results), {"database": db_path})
    result.files.update(write_outputs(result))
    return result


# --------------------------------------------------------------------------- table and figures


def table3(result: StudyResult) -> dict[str, dict[str, dict[str, float]]]:
    """group -> criterion -> sim mean/std over the evaluation trials, the paper's mean/std, inside the band."""
    table: dict[str, dict[str, dict[str, float]]] = {}
    for group in result.config.group_names:
        ev = result.evaluation(group)
        if not ev:
            continue
        summary = summarize([t.score for t in ev])
        table[group] = {}
        for name, _label, _k in CRITERIA:
            m, s = summary[name]
            pm, ps = PAPER_TABLE3[group][name]
            table[group][name] = {
                "sim_mean": m,
                "sim_std": s,
                "paper_mean": pm,
                "paper_std": ps,
                "inside_paper_1sd": float(abs(m - pm) <= ps),
            }
    return table


def format_table3(result: StudyResult) -> str:
    table = table3(result)
    cfg = result.config
    head = f"{'criterion':28s}" + "".join(
        f"{f'{g} sim (n={len(result.evaluation(g))})':>22s}{'paper':>20s}" for g in table
    )
    lines = [
        f"Table 3, simulated: mean +- sd over the evaluation trials (the last {min(2, cfg.trials)} of each trainee); "
        f"{cfg.trainees} trainees per group, seed {cfg.seed}, {cfg.rate_hz:g} Hz, "
        f"deviation window {cfg.sg_window_s:g} s",
        head,
    ]
    for name, label, k in CRITERIA:
        cells = ""
        for g in table:
            c = table[g][name]
            mark = " " if c["inside_paper_1sd"] else "*"
            cells += f"{c['sim_mean'] * k:12.2f} +- {c['sim_std'] * k:6.2f}{mark}"
            cells += f"{c['paper_mean'] * k:11.2f} +- {c['paper_std'] * k:5.2f}"
        lines.append(f"{label:28s}{cells}")
    dev05 = ""
    for g in table:
        v = np.array([t.rehearsal_score.mean_deviation_m for t in result.evaluation(g)]) * 1e3
        dev05 += f"{v.mean():12.2f} +- {v.std():6.2f} {'':20s}"
    lines.append(f"{'mean dev., 0.5 s window (mm)':28s}{dev05}")
    for g in table:
        ev = result.evaluation(g)
        lines.append(f"{g}: {sum(t.score.reached_goal for t in ev)}/{len(ev)} evaluation trials reached the stone")
    lines.append("* outside the paper's mean +- one sd. The haptic effect (groups 2, 3) follows from the model.")
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_GROUP_LABELS = {
    "group1": "No Haptics\nGroup 1",
    "group2": "Haptics\nGroup 2",
    "group3": "Trained with Haptics\nGroup 3",
}


def _fig9(path: Path, result: StudyResult) -> None:
    plt = _plt()
    groups = [g for g in result.config.group_names if result.evaluation(g)]
    # Fig. 9's order: path length, time, deviation, velocity, acceleration
    order = ("path_length_m", "t_tot_s", "mean_deviation_m", "mean_velocity_m_s", "mean_acceleration_m_s2")
    labels = {name: (label, k) for name, label, k in CRITERIA}
    fig, axes = plt.subplots(len(order), 1, figsize=(6.5, 13), sharex=True)
    for ax, name in zip(axes, order, strict=True):
        label, k = labels[name]
        data = [[getattr(t.score, name) * k for t in result.evaluation(g)] for g in groups]
        ax.boxplot(data)
        for i, g in enumerate(groups, start=1):
            pm, ps = PAPER_TABLE3[g][name]
            ax.errorbar(
                i + 0.3,
                pm * k,
                yerr=ps * k,
                fmt="o",
                color="tab:red",
                capsize=3,
                markersize=4,
                label="paper mean +- sd" if i == 1 else None,
            )
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xticks(range(1, len(groups) + 1), [_GROUP_LABELS[g] for g in groups], fontsize=8)
    fig.suptitle("Simulated cohort, evaluation trials (cf. the paper's Fig. 9)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _fig10(path: Path, result: StudyResult) -> None:
    plt = _plt()
    groups = [g for g in result.config.group_names if result.evaluation(g)]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    ax.boxplot([[t.score.targeting_accuracy_m * 1e3 for t in result.evaluation(g)] for g in groups])
    for i, g in enumerate(groups, start=1):
        pm, ps = PAPER_TABLE3[g]["targeting_accuracy_m"]
        ax.errorbar(
            i + 0.3,
            pm * 1e3,
            yerr=ps * 1e3,
            fmt="o",
            color="tab:red",
            capsize=3,
            markersize=4,
            label="paper mean +- sd" if i == 1 else None,
        )
    ax.set_xticks(range(1, len(groups) + 1), [_GROUP_LABELS[g] for g in groups], fontsize=8)
    ax.set_ylabel("targeting accuracy (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("Simulated cohort, evaluation trials (cf. the paper's Fig. 10)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _per_trial(path: Path, result: StudyResult) -> None:
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (name, label, k) in zip(axes.ravel(), CRITERIA, strict=True):
        for g in result.config.group_names:
            xs, ms, ss = [], [], []
            for idx in range(1, result.config.trials + 1):
                v = [getattr(t.score, name) * k for t in result.trials if t.group == g and t.trial_index == idx]
                if v:
                    xs.append(idx)
                    ms.append(float(np.mean(v)))
                    ss.append(float(np.std(v)))
            ax.errorbar(xs, ms, yerr=ss, marker="o", capsize=3, label=g)
        ax.set_xlabel("trial")
        ax.set_ylabel(label, fontsize=8)
        ax.set_xticks(range(1, result.config.trials + 1))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Simulated cohort: each criterion per trial (mean +- sd over the group's trainees)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_outputs(result: StudyResult) -> dict[str, Path]:
    out = Path(result.config.out)
    files = {
        "table": out / "table3.txt",
        "table_json": out / "table3.json",
        "fig9": out / "fig9.png",
        "fig10": out / "fig10.png",
        "per_trial": out / "criteria_per_trial.png",
    }
    files["table"].write_text(format_table3(result) + "\n")
    cfg = result.config
    doc = {
        "config": {
            "groups": list(cfg.group_names),
            "trainees": cfg.trainees,
            "trials": cfg.trials,
            "seed": cfg.seed,
            "rate_hz": cfg.rate_hz,
            "stone": cfg.stone,
            "sg_window_s": cfg.sg_window_s,
        },
        "table3": table3(result),
        "trials": [
            {
                "group": t.group,
                "trainee_id": t.trainee_id,
                "trial_index": t.trial_index,
                "haptics": t.haptics,
                "phase": t.phase,
                "score": _score_json(t.score),
                "rehearsal_score": _score_json(t.rehearsal_score),
                "recording": t.recording,
                "rejected": t.rejected,
            }
            for t in result.trials
        ],
    }
    files["table_json"].write_text(json.dumps(doc, indent=2) + "\n")
    _fig9(files["fig9"], result)
    _fig10(files["fig10"], result)
    _per_trial(files["per_trial"], result)
    return files


__all__ = ["CohortError", "StudyConfig", "StudyError", "StudyResult", "StudyTrial", "run_study", "format_table3"]
