"""The trainer's report: one self-contained HTML page (figures embedded as base64 PNG, no external file).

- :func:`trainee_report`: the trainee's learning curves of the six criteria over trials (with the
  cohort's median and interquartile range at each trial), the latest trial's tip path (from its MCAP
  recording) against the expert paths (the demonstrations of its stone), and the latest trial against
  the cohort's latest trials (percentile of each criterion).
- :func:`cohort_report`: the group view of the paper's Figs. 9-10 (box plots of each criterion per
  group over each trainee's last two trials), the criteria per trial (median per group), and a
  Table-3 table (mean +- std over the last two trials) with the paper's values beside it.

Both read a :class:`twin.training.db.TrainingDB`; bad input (an unknown trainee, an empty database,
a latest trial whose recording is gone) raises the database's errors, and nothing is written.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from twin.training.cohort import CRITERIA as _COHORT_CRITERIA
from twin.training.cohort import PAPER_TABLE3 as _PAPER_TABLE3_SI
from twin.training.db import MissingRecordingError, TrainingDB, TrialRecord

#: The criteria as the paper's Table 3 shows them: (label, TrialScore attribute, factor to the unit),
#: from the one list in :mod:`twin.training.cohort`.
CRITERIA: tuple[tuple[str, str, float], ...] = tuple((label, attr, k) for attr, label, k in _COHORT_CRITERIA)
_FACTOR = {attr: k for attr, _, k in _COHORT_CRITERIA}

#: Table 3 of the paper (mean, std over the last two trials) in the units of CRITERIA, by this
#: report's group labels ("1", "2", "3"): :data:`twin.training.cohort.PAPER_TABLE3` (SI) converted.
PAPER_TABLE3: dict[str, dict[str, tuple[float, float]]] = {
    group.removeprefix("group"): {a: (m * _FACTOR[a], sd * _FACTOR[a]) for a, (m, sd) in table.items()}
    for group, table in _PAPER_TABLE3_SI.items()
}

_STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; max-width: 1200px; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; } td, th { border: 1px solid #bbb; padding: 0.25em 0.6em; }
th { background: #f0f0f0; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; height: auto; display: block; margin: 0.5em 0; }
.note { color: #555; font-size: 0.9em; }
"""


def _value(rec: TrialRecord, attr: str, factor: float) -> float:
    return float(getattr(rec.score, attr)) * factor


def _png(fig: Any) -> str:
    """The figure as an ``<img>`` with a base64 PNG data URI (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="figure" src="data:image/png;base64,{data}">'


def _figure(rows: int, cols: int, size: tuple[float, float]) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False)
    return fig, axes


def _page(title: str, body: Sequence[str]) -> str:
    t = html.escape(title)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{t}</title><style>{_STYLE}</style></head><body>\n<h1>{t}</h1>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f'<td class="num">{c}</td>' if i else f"<td>{c}</td>" for i, c in enumerate(r)) + "</tr>"
        for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _by_trainee(trials: Sequence[TrialRecord]) -> dict[str, list[TrialRecord]]:
    out: dict[str, list[TrialRecord]] = {}
    for r in trials:
        out.setdefault(r.trainee_id, []).append(r)
    for rs in out.values():
        rs.sort(key=lambda r: r.trial_index)
    return out


def _group_label(r: TrialRecord) -> str:
    return r.group if r.group is not None else ("haptics" if r.haptics else "no haptics")


# ---------------------------------------------------------------------------------------- the trainee


def recorded_tip_path(rec: TrialRecord, stone_centers: dict[str, Any] | None = None) -> np.ndarray:
    """The tip samples (M, 3) of the trial in its MCAP recording: the recorded trial toward its stone
    whose criteria are nearest the stored ones (a session may hold several trials)."""
    from twin.recording.reader import open_recording
    from twin.recording.trials import recorded_trials

    if not Path(rec.recording).is_file():
        raise MissingRecordingError(
            f"trial {rec.trial_index} of trainee {rec.trainee_id!r}: its recording {rec.recording!r} is gone; "
            "restore the file (the report shows the latest trial's path from it)"
        )
    trials = [t for t in recorded_trials(open_recording(rec.recording), stone_centers) if t.score is not None]
    if not trials:
        raise MissingRecordingError(f"{rec.recording}: the recording holds no scored trial for the tip path")
    same = [t for t in trials if t.stone == rec.stone] or trials

    def gap(t: Any) -> float:
        return abs(t.score.t_tot_s - rec.score.t_tot_s) + abs(t.score.path_length_m - rec.score.path_length_m) * 1e3

    best = min(same, key=gap)
    tips = best.tip_m[np.all(np.isfinite(best.tip_m), axis=1)]
    return np.asarray(tips, float)


def expert_paths(stone: str, demos_dir: str | Path | None = None) -> list[tuple[str, np.ndarray]]:
    """(name, tip path) of each demonstration of ``stone`` (default: the shipped ``assets/demos``)."""
    from haptics.defaults import DEFAULT_DEMOS_DIR
    from haptics.demos import load_demonstrations, tip_path

    demos = load_demonstrations(Path(demos_dir) if demos_dir is not None else DEFAULT_DEMOS_DIR)
    return [(d.name, tip_path(d)) for d in demos if d.name == stone or d.name.startswith(f"{stone}-")]


def _learning_curves(mine: list[TrialRecord], everyone: dict[str, list[TrialRecord]]) -> str:
    fig, axes = _figure(2, 3, (13, 7))
    idx = np.array([r.trial_index for r in mine])
    for ax, (label, attr, k) in zip(axes.ravel(), CRITERIA, strict=True):
        by_index: dict[int, list[float]] = {}
        for rs in everyone.values():
            for r in rs:
                by_index.setdefault(r.trial_index, []).append(_value(r, attr, k))
        xs = sorted(by_index)
        if xs:
            q = np.array([np.percentile(by_index[x], (25, 50, 75)) for x in xs])
            ax.fill_between(xs, q[:, 0], q[:, 2], color="0.85", label="cohort IQR")
            ax.plot(xs, q[:, 1], color="0.5", lw=1, label="cohort median")
        vals = np.array([_value(r, attr, k) for r in mine])
        ax.plot(idx, vals, "-", color="tab:blue", lw=1.5)
        hap = np.array([r.haptics for r in mine])
        ax.plot(idx[~hap], vals[~hap], "o", color="tab:blue", label="no haptics")
        ax.plot(idx[hap], vals[hap], "s", color="tab:orange", label="haptics")
        ax.set_title(label)
        ax.set_xlabel("trial")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)


def _path_figure(tips: np.ndarray, experts: list[tuple[str, np.ndarray]], stone_m: np.ndarray | None) -> str:
    fig, axes = _figure(1, 2, (12, 5.5))
    for ax, (a, b) in zip(axes.ravel(), ((0, 2), (1, 2)), strict=True):
        for name, p in experts:
            ax.plot(p[:, a] * 1e3, p[:, b] * 1e3, "-", color="tab:green", lw=1, alpha=0.8, label=f"expert {name}")
        ax.plot(tips[:, a] * 1e3, tips[:, b] * 1e3, "-", color="tab:blue", lw=1.5, label="latest trial")
        if stone_m is not None:
            ax.plot([stone_m[a] * 1e3], [stone_m[b] * 1e3], "*", color="tab:red", ms=12, label="stone")
        ax.set_xlabel(f"{'xyz'[a]} (mm)")
        ax.set_ylabel(f"{'xyz'[b]} (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("tip path of the latest trial against the expert demonstrations")
    fig.tight_layout()
    return _png(fig)


def trainee_report(
    db: TrainingDB, trainee_id: str, *, demos_dir: str | Path | None = None, scene: Any | None = None
) -> str:
    """The HTML page of one trainee (module docstring). ``scene`` gives the stone's position (optional)."""
    mine = db.trials(trainee_id)  # UnknownTraineeError / EmptyDatabaseError
    everyone = _by_trainee(db.trials())
    latest = mine[-1]
    centers = dict(scene.stone_centers) if scene is not None else None
    tips = recorded_tip_path(latest, centers)
    body = [
        f'<p class="note">{len(mine)} trials, scene {html.escape(latest.scene)}; cohort: {len(everyone)} trainees, '
        f"{sum(len(v) for v in everyone.values())} trials. The trainee id is all the database holds of a person.</p>",
        "<h2>Learning curves</h2>",
        _learning_curves(mine, everyone),
        "<h2>Trials</h2>",
        _table(
            ["trial", "stone", "haptics", "group", "phase", *(c[0] for c in CRITERIA), "reached"],
            [
                [
                    str(r.trial_index),
                    html.escape(r.stone),
                    "on" if r.haptics else "off",
                    html.escape(r.group or ""),
                    r.phase,
                    *(f"{_value(r, a, k):.2f}" for _, a, k in CRITERIA),
                    "yes" if r.score.reached_goal else "no",
                ]
                for r in mine
            ],
        ),
        f"<h2>Latest trial ({latest.trial_index}, {html.escape(latest.stone)}): tip path</h2>",
    ]
    experts = expert_paths(latest.stone, demos_dir)
    stone_m = np.asarray(centers[latest.stone], float) if centers and latest.stone in centers else None
    body.append(_path_figure(tips, experts, stone_m))
    if not experts:
        body.append(f'<p class="note">No expert demonstration of {html.escape(latest.stone)} to compare with.</p>')
    latest_of = [rs[-1] for rs in everyone.values()]
    rows = []
    for label, attr, k in CRITERIA:
        v = _value(latest, attr, k)
        others = np.array([_value(r, attr, k) for r in latest_of])
        pct = 100.0 * float(np.mean(others <= v))
        rows.append([label, f"{v:.2f}", f"{np.median(others):.2f}", f"{np.percentile(others, 25):.2f}",
                     f"{np.percentile(others, 75):.2f}", f"{pct:.0f}"])  # fmt: skip
    body += [
        "<h2>Compared with the cohort</h2>",
        '<p class="note">The latest trial against every trainee\'s latest trial; percentile: the share of them '
        "with a value at or below this one (lower is better for every criterion).</p>",
        _table(["criterion", "this trainee", "cohort median", "cohort 25 %", "cohort 75 %", "percentile"], rows),
    ]
    return _page(f"pcnl-twin training report: trainee {trainee_id}", body)


# ---------------------------------------------------------------------------------------- the cohort


def last_two(trials: Sequence[TrialRecord]) -> dict[str, list[TrialRecord]]:
    """Group label -> the last two trials of each trainee in that group (Table 3, Figs. 9-10)."""
    out: dict[str, list[TrialRecord]] = {}
    for rs in _by_trainee(trials).values():
        for r in rs[-2:]:
            out.setdefault(_group_label(r), []).append(r)
    return dict(sorted(out.items()))


def table3_rows(groups: dict[str, list[TrialRecord]]) -> list[list[str]]:
    """One row per criterion: mean +- std per group (and the paper's, for groups 1-3)."""
    rows = []
    for label, attr, k in CRITERIA:
        row = [label]
        for g, rs in groups.items():
            v = np.array([_value(r, attr, k) for r in rs])
            cell = f"{v.mean():.2f} &plusmn; {v.std(ddof=1) if len(v) > 1 else 0.0:.2f}"
            if g in PAPER_TABLE3:
                m, s = PAPER_TABLE3[g][attr]
                cell += f' <span class="note">(paper {m:.2f} &plusmn; {s:.2f})</span>'
            row.append(cell)
        rows.append(row)
    return rows


def cohort_report(db: TrainingDB) -> str:
    """The cohort's HTML page (module docstring)."""
    db.require_trials()  # EmptyDatabaseError
    trials = db.trials()
    groups = last_two(trials)
    names = list(groups)
    fig, axes = _figure(2, 3, (13, 7.5))
    for ax, (label, attr, k) in zip(axes.ravel(), CRITERIA, strict=True):
        data = [[_value(r, attr, k) for r in groups[g]] for g in names]
        ax.boxplot(data, tick_labels=names)
        ax.set_title(label)
        ax.set_xlabel("group")
        ax.grid(alpha=0.3)
    fig.suptitle("each criterion per group over the last two trials (cf. Figs. 9-10)")
    fig.tight_layout()
    boxes = _png(fig)
    fig, axes = _figure(2, 3, (13, 7.5))
    for ax, (label, attr, k) in zip(axes.ravel(), CRITERIA, strict=True):
        for g in sorted({_group_label(r) for r in trials}):
            by_index: dict[int, list[float]] = {}
            for r in trials:
                if _group_label(r) == g:
                    by_index.setdefault(r.trial_index, []).append(_value(r, attr, k))
            xs = sorted(by_index)
            ax.plot(xs, [float(np.median(by_index[x])) for x in xs], "o-", label=f"group {g}")
        ax.set_title(label)
        ax.set_xlabel("trial")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("median of each criterion per trial and group")
    fig.tight_layout()
    curves = _png(fig)
    counts = ", ".join(
        f"group {html.escape(g)}: {len({r.trainee_id for r in rs})} trainees" for g, rs in groups.items()
    )
    n_trainees = len(db.trainees())
    body = [
        f'<p class="note">{len(trials)} trials of {n_trainees} trainees; {counts}. Trials without a group are '
        "grouped by haptics on or off.</p>",
        "<h2>Table 3: mean &plusmn; std over the last two trials</h2>",
        _table(["criterion", *(f"group {g}" for g in names)], table3_rows(groups)),
        "<h2>Box plots per group over the last two trials</h2>",
        boxes,
        "<h2>Criteria per trial</h2>",
        curves,
    ]
    return _page("pcnl-twin training report: cohort", body)


def write_report(path: str | Path, page: str) -> Path:
    """Write the page (after it was made in full, so a failure leaves no half page)."""
    out = Path(path)
    tmp = out.with_name(out.name + ".part")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(out)
    return out
