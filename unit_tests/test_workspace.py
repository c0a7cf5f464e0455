"""The Fig. 6 workspace evaluation and `pcnl-twin workspace`, on coarse grids."""

from __future__ import annotations

import json

import numpy as np
import pytest

from twin.cli import main as cli_main
from twin.meshtools import inside
from twin.workspace import FIG6_CODES, evaluate, grid_axes, grid_inside


def _load_npz(path) -> dict[str, np.ndarray]:
    """Every array of an .npz file (read at once; the file is closed)."""
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}


@pytest.fixture(scope="module")
def run_8mm(tmp_path_factory):
    out = tmp_path_factory.mktemp("ws")
    rc = cli_main(["workspace", "--step-m", "0.008", "--out", str(out), "--no-progress"])
    return rc, out


def test_workspace_command_writes_the_set_the_fractions_and_two_figures(run_8mm):
    rc, out = run_8mm
    assert rc == 0
    for name in ("workspace.npz", "summary.json", "workspace_3d.png", "workspace_top_contour.png"):
        assert (out / name).stat().st_size > 0
    for png in ("workspace_3d.png", "workspace_top_contour.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_summary_fractions_agree_with_the_written_set(run_8mm):
    _, out = run_8mm
    s = json.loads((out / "summary.json").read_text())
    d = _load_npz(out / "workspace.npz")
    n = len(d["points_m"])
    assert s["kidney_points"] == n > 100
    assert s["kidney_reachable_fraction"] == pytest.approx(d["reachable"].sum() / n)
    cs = d["in_collecting_system"]
    assert s["collecting_system_points"] == cs.sum() > 0
    assert s["collecting_system_reachable_fraction"] == pytest.approx(d["reachable"][cs].sum() / cs.sum())
    assert np.all(d["converged"][d["reachable"]]) and np.all(d["reachable"][d["gate_ok"]])
    # Most of the kidney is reachable from the one entry point (paper section 4.2), not all of it
    # with every gate check (the shaft may not pass through the collecting system's far wall).
    assert 0.5 < s["kidney_reachable_fraction"] <= 1.0
    assert s["kidney_gate_accepted_fraction"] < s["kidney_reachable_fraction"]
    codes = [str(c) for c in d["codes"]]
    assert sum(c == "" for c in codes) == d["gate_ok"].sum()
    assert s["points_with_code"] == {k: sum(k in c.split("|") for c in codes) for k in s["points_with_code"]}


def test_every_reachable_point_is_reached_and_passes_the_fig6_checks(run_8mm, default_scene, safety_gate):
    _, out = run_8mm
    d = _load_npz(out / "workspace.npz")
    port = d["port_m"]
    robot = default_scene.robot()
    for k in np.nonzero(d["reachable"])[0]:
        q = d["q"][k]
        assert np.linalg.norm(robot.tip(q) - d["points_m"][k]) < 1e-4
        v = safety_gate.check_pose(q, rcm_point=port)
        assert not any(c.split(":")[0] in FIG6_CODES for c in v.codes), (k, v.codes)
        assert v.surface_angle_deg is None or v.surface_angle_deg >= 20.0
    for k in np.nonzero(d["converged"] & ~d["reachable"])[0]:
        codes = str(d["codes"][k]).split("|")
        assert any(c.split(":")[0] in FIG6_CODES for c in codes)


def test_grid_classification_matches_the_winding_number(default_scene):
    k = default_scene.kidney.mesh
    xs, ys, zs = grid_axes(k.bounds, 0.008)
    mask = grid_inside(k, xs, ys, zs)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    ref = inside(k, np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)).reshape(mask.shape)
    assert np.array_equal(mask, ref)


def test_evaluation_reports_progress_after_every_point_up_to_the_last(default_scene, safety_gate):
    calls = []
    res = evaluate(default_scene, 0.016, gate=safety_gate, on_progress=lambda done, total: calls.append((done, total)))
    n = len(res.points_m)
    assert n > 0
    assert calls == [(k, n) for k in range(1, n + 1)]


@pytest.mark.parametrize("step", ["0", "-0.002", "nan", "1.0"])
def test_bad_grid_step_is_refused_with_a_message(tmp_path, capsys, step):
    rc = cli_main(["workspace", "--step-m", step, "--out", str(tmp_path), "--no-progress"])
    assert rc == 2
    assert "--step-m" in capsys.readouterr().err
