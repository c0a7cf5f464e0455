"""One PNG per trial of a recording (matplotlib, headless): tip speed, force magnitude, the gate's
minimum clearance and the kidney-surface angle over time, with the gate's rejections marked."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from twin.recording.trials import RecordedTrial

_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def trial_png_name(trial: RecordedTrial, index: int) -> str:
    return f"trial-{index:02d}-{_SAFE.sub('_', trial.name)[:80]}.png"


def tip_speed_m_s(t_s: np.ndarray, tip_m: np.ndarray) -> np.ndarray:
    """|d tip / dt| by central differences (NaN where a neighbour has no tip)."""
    if len(t_s) < 2:
        return np.full(len(t_s), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.gradient(tip_m, t_s, axis=0)
    return np.linalg.norm(v, axis=1)


def plot_trial(trial: RecordedTrial, path: Path, *, angle_limit_deg: float | None = 20.0, title: str = "") -> Path:
    """Write the trial's figure to ``path`` (PNG); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trial.t_s
    series = (
        ("tip speed (mm/s)", tip_speed_m_s(t, trial.tip_m) * 1e3),
        ("|force| (N)", np.linalg.norm(trial.force_n, axis=1)),
        ("min clearance (mm)", trial.clearance_m * 1e3),
        ("kidney-surface angle (deg)", trial.angle_deg),
    )
    fig, axes = plt.subplots(len(series), 1, figsize=(10, 9), sharex=True)
    rej = trial.rejected
    for ax, (label, y) in zip(axes, series, strict=True):
        ax.plot(t, y, linewidth=1.0)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        if rej.any():
            finite = np.isfinite(y)
            base = np.nanmin(y[finite]) if finite.any() else 0.0
            ax.plot(t[rej], np.where(np.isfinite(y[rej]), y[rej], base), "r|", markersize=8, label="gate rejection")
    if angle_limit_deg is not None:
        axes[3].axhline(
            angle_limit_deg, color="r", linestyle="--", linewidth=0.8, label=f"limit {angle_limit_deg:g} deg"
        )
    handles = [h for ax in axes for h in ax.get_legend_handles_labels()[0]]
    if handles:
        axes[3].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time since the trial began (s)")
    score = trial.score
    head = title or f"{trial.name} (stone {trial.stone or '?'})"
    if score is not None:
        head += f"\n{score.table_mm()}"
    fig.suptitle(head, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
