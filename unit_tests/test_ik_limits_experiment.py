"""Fig. 5 reproduced: joint 1 limited to [-1.00, 0.40] rad, the other joints compensate."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from ik import DEFAULT_LIMITS
from ik.tracking import fig5_experiment
from twin.cli import main


@pytest.fixture(scope="module")
def runs():
    return fig5_experiment(n_points=201)


def test_under_default_limits_joint_1_passes_0_40_rad_and_no_joint_nears_a_limit(runs):
    default, _ = runs
    assert default.q[:, 0].max() > 0.45
    margin = np.minimum(default.q - DEFAULT_LIMITS.lower_array, DEFAULT_LIMITS.upper_array - default.q)
    assert margin.min() > 0.3
    assert default.converged.all()


def test_with_the_modified_limit_joint_1_stays_inside_and_the_tool_still_tracks(runs):
    _, modified = runs
    assert modified.q[:, 0].min() > -1.00 and modified.q[:, 0].max() < 0.40
    assert modified.tip_error.max() < 1e-4  # 0.1 mm
    assert modified.rcm_error.max() < 1e-4


def test_the_other_joints_compensate(runs):
    default, modified = runs
    diff = np.abs(default.q[:, 1:] - modified.q[:, 1:]).max(axis=0)
    assert (diff > 0.05).sum() >= 3, diff


def test_ik_limits_command_writes_the_csv_and_the_figure(tmp_path):
    assert main(["ik-limits", "--out", str(tmp_path), "--points", "101"]) == 0
    with (tmp_path / "ik_limits.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 101
    q1 = np.array([float(r["modified_q1_rad"]) for r in rows])
    assert q1.max() < 0.40
    assert all(r["modified_converged"] == "1" for r in rows)
    png = (tmp_path / "ik_limits.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 20_000
