"""``pcnl-twin ik-limits``: reproduce Fig. 5 (default vs modified joint-1 limits).

Writes ``ik_limits.csv`` (both joint trajectories and their errors) and
``ik_limits.png`` (the six joint angles: default dashed, modified dotted, the
added joint-1 limit as a grey line).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from ik import Meca500
from ik.tracking import FIG5_ENTRY_M, fig5_experiment


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("out/ik-limits"), help="output directory (default out/ik-limits)")
    p.add_argument(
        "--entry", type=float, nargs=3, default=FIG5_ENTRY_M, metavar=("X", "Y", "Z"), help="entry point, metres"
    )
    p.add_argument("--points", type=int, default=401, help="samples along the reference path")
    p.add_argument("--tool-length", type=float, default=0.150, help="tool length, metres")


def write_csv(path: Path, default_run, modified_run) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        head = ["i", "tip_x_m", "tip_y_m", "tip_z_m"]
        for tag in ("default", "modified"):
            head += [f"{tag}_q{j + 1}_rad" for j in range(6)] + [
                f"{tag}_tip_error_m",
                f"{tag}_rcm_error_m",
                f"{tag}_converged",
            ]
        w.writerow(head)
        for i in range(len(default_run.path)):
            row = [i, *default_run.path[i]]
            for run in (default_run, modified_run):
                row += [*run.q[i], run.tip_error[i], run.rcm_error[i], int(run.converged[i])]
            w.writerow(row)


def plot(path: Path, default_run, modified_run) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex=True)
    x = np.arange(len(default_run.path))
    for j, ax in enumerate(axes.ravel()):
        ax.plot(x, default_run.q[:, j], "b--", label="default limits")
        ax.plot(x, modified_run.q[:, j], "r:", linewidth=2, label="modified limits")
        if j == 0:
            for lim in (modified_run.limits.lower[0], modified_run.limits.upper[0]):
                ax.axhline(lim, color="0.6", linewidth=1.5)
        ax.set_ylabel(f"q{j + 1} (rad)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("path sample")
    fig.suptitle("Joint angles tracking one tip path through a fixed entry point (cf. paper Fig. 5)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    d, m = fig5_experiment(Meca500(args.tool_length), tuple(args.entry), args.points)
    write_csv(out / "ik_limits.csv", d, m)
    plot(out / "ik_limits.png", d, m)
    for run_ in (d, m):
        print(
            f"{run_.limits.name:9s} q1 in [{run_.q[:, 0].min():+.3f}, {run_.q[:, 0].max():+.3f}] rad, "
            f"max tip error {run_.tip_error.max() * 1e3:.4f} mm, max rcm error {run_.rcm_error.max() * 1e3:.4f} mm, "
            f"converged {run_.converged.mean() * 100:.1f} %"
        )
    print(f"wrote {out / 'ik_limits.csv'} and {out / 'ik_limits.png'}")
    return 0
