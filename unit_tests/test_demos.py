"""Demonstrations: the versioned file format, its loader's errors, tip paths, re-sampling,
and the committed default demonstrations (re-generated and compared)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from haptics.defaults import DEFAULT_DEMOS_DIR
from haptics.demos import (
    DemoFormatError,
    Demonstration,
    arc_length,
    format_demonstration,
    load_demonstration,
    load_demonstrations,
    parse_demonstration,
    resample_path,
    save_demonstration,
    tip_path,
)


def _demo(n=20, seed=0, name="trial"):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.005, 0.02, n))
    q = np.cumsum(rng.normal(size=(n, 6)) * 0.01, axis=0)
    return Demonstration(name, t, q, 0.15)


def test_file_round_trip_keeps_times_angles_tool_and_checksum(tmp_path):
    d = _demo()
    path = save_demonstration(tmp_path / "d.csv", d)
    back = load_demonstration(path)
    assert back.name == d.name and back.tool_length_m == d.tool_length_m
    np.testing.assert_allclose(back.t_s, d.t_s, atol=5e-10)
    np.testing.assert_allclose(back.q_rad, d.q_rad, atol=5e-13)
    again = tmp_path / "again.csv"
    save_demonstration(again, back)
    assert load_demonstration(again).checksum == back.checksum


def test_checksum_changes_with_any_sample_and_with_the_tool_length():
    d = _demo()
    q = d.q_rad.copy()
    q[5, 2] += 1e-9
    assert Demonstration(d.name, d.t_s, q, d.tool_length_m).checksum != d.checksum
    assert Demonstration(d.name, d.t_s, d.q_rad, 0.16).checksum != d.checksum
    assert Demonstration("other", d.t_s, d.q_rad, d.tool_length_m).checksum == d.checksum  # content only


def test_columns_may_come_in_any_order(tmp_path):
    d = _demo(5)
    lines = format_demonstration(d).splitlines()
    header = lines[3].split(",")
    perm = [6, 0, 3, 1, 2, 5, 4]
    body = [",".join(line.split(",")[i] for i in perm) for line in lines[4:]]
    text = "\n".join(lines[:3] + [",".join(header[i] for i in perm)] + body)
    (tmp_path / "p.csv").write_text(text)
    np.testing.assert_allclose(load_demonstration(tmp_path / "p.csv").q_rad, d.q_rad, atol=5e-13)


def _edit(text: str, kind: str) -> str:
    lines = text.splitlines()
    if kind == "version":
        lines[0] = "# pcnl-twin demonstration v2"
    elif kind == "magic":
        lines[0] = "time,a,b"
    elif kind == "column":
        lines[3] = lines[3].replace(",q4_rad", ",q4")
    elif kind == "nan":
        f = lines[7].split(",")
        f[3] = "nan"
        lines[7] = ",".join(f)
    elif kind == "time":
        f6, f7 = lines[6].split(","), lines[7].split(",")
        f7[0] = f6[0]
        lines[7] = ",".join(f7)
    elif kind == "short":
        lines = lines[:5]
    elif kind == "ragged":
        lines[8] = lines[8] + ",0.0"
    elif kind == "word":
        lines[8] = "x" + lines[8]
    elif kind == "tool":
        lines[2] = "# name2: nothing"
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "kind, message",
    [
        ("version", "version '2'"),
        ("magic", "not a pcnl-twin demonstration"),
        ("column", r"missing columns \['q4_rad'\]"),
        ("nan", "line 8 has a NaN"),
        ("time", "time must increase strictly"),
        ("short", "at least two samples"),
        ("ragged", "line 9 has 8 fields"),
        ("word", "line 9 has a value that is not a number"),
        ("tool", "missing the '# tool_length_m"),
    ],
)
def test_loader_rejects_bad_files_naming_the_file_and_the_problem(tmp_path, kind, message):
    path = tmp_path / f"bad_{kind}.csv"
    path.write_text(_edit(format_demonstration(_demo()), kind))
    with pytest.raises(DemoFormatError, match=message) as info:
        load_demonstration(path)
    assert str(path) in str(info.value)


def test_loader_names_a_missing_file_and_an_empty_directory(tmp_path):
    with pytest.raises(DemoFormatError, match="no such demonstration file"):
        load_demonstration(tmp_path / "nope.csv")
    with pytest.raises(DemoFormatError, match="no demonstration"):
        load_demonstrations(tmp_path)


def test_tip_path_is_the_forward_kinematics_of_every_sample():
    from ik import Meca500

    d = _demo(8)
    robot = Meca500(tool_length=0.15)
    np.testing.assert_allclose(tip_path(d), [robot.tip(q) for q in d.q_rad], atol=1e-15)


polylines = st.integers(0, 2**31 - 1).map(
    lambda s: np.cumsum(
        np.random.default_rng(s).normal(size=(np.random.default_rng(s).integers(2, 30), 3)) * 0.01, axis=0
    )
)


@settings(max_examples=60, deadline=None)
@given(path=polylines, spacing=st.sampled_from([2e-4, 5e-4, 1e-3, 3e-3]))
def test_resampled_points_are_evenly_spaced_along_the_path_and_keep_its_ends(path, spacing):
    total = arc_length(path)[-1]
    res = resample_path(path, spacing)
    n = res.shape[0] - 1
    assert n == max(1, round(total / spacing))
    np.testing.assert_allclose(res[0], path[0])
    np.testing.assert_allclose(res[-1], path[-1], atol=1e-12)
    # Re-sampled arc length is that of the original path at the targets: each point at
    # i L / n along it. Compare by walking the original polyline.
    s = arc_length(path)
    for i in (0, n // 3, n // 2, n):
        target = i * total / n
        expected = np.array([np.interp(target, s, path[:, c]) for c in range(3)])
        np.testing.assert_allclose(res[i], expected, atol=1e-12)
    chords = np.linalg.norm(np.diff(res, axis=0), axis=1)
    assert np.all(chords <= total / n + 1e-12)


def test_slow_segments_get_no_more_points_than_their_length():
    """A path sampled 100x more densely on its first half: the re-sampled points split evenly."""
    dense = np.stack([np.linspace(0, 0.05, 1001), np.zeros(1001), np.zeros(1001)], axis=1)
    sparse = np.stack([np.linspace(0.05, 0.10, 11), np.zeros(11), np.zeros(11)], axis=1)[1:]
    res = resample_path(np.vstack([dense, sparse]), 1e-3)
    assert np.sum(res[:, 0] < 0.05 - 1e-9) == 50
    np.testing.assert_allclose(np.diff(res[:, 0]), 1e-3, atol=1e-12)


def test_standing_still_samples_add_no_weight():
    p = np.array([[0, 0, 0], [0, 0, 0], [0.01, 0, 0], [0.01, 0, 0], [0.01, 0, 0], [0.02, 0, 0]], float)
    res = resample_path(p, 1e-3)
    np.testing.assert_allclose(np.diff(res[:, 0]), 1e-3, atol=1e-12)


@pytest.mark.parametrize(
    "path, spacing, message",
    [
        (np.zeros((1, 3)), 1e-3, "at least two"),
        (np.zeros((4, 3)), 1e-3, "zero length"),
        (np.array([[0, 0, 0], [np.nan, 0, 0]]), 1e-3, "finite"),
        (np.zeros((4, 2)), 1e-3, "shape"),
        (np.array([[0, 0, 0], [1, 0, 0]], float), 0.0, "spacing_m"),
    ],
)
def test_resampling_rejects_bad_input(path, spacing, message):
    with pytest.raises(ValueError, match=message):
        resample_path(path, spacing)


def _make_demos_module():
    spec = importlib.util.spec_from_file_location("make_demos", DEFAULT_DEMOS_DIR / "make_demos.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_committed_default_demonstrations_are_what_the_generator_produces(default_scene):
    generated = _make_demos_module().generate(default_scene)
    committed = load_demonstrations(DEFAULT_DEMOS_DIR)
    assert [d.name for d in committed] == [d.name for d in generated] == sorted(default_scene.stone_centers)
    for old, new in zip(committed, generated, strict=True):
        assert old.q_rad.shape == new.q_rad.shape
        np.testing.assert_allclose(old.t_s, new.t_s, atol=1e-9)
        np.testing.assert_allclose(old.q_rad, new.q_rad, atol=1e-9)
        assert old.tool_length_m == default_scene.tool_length_m


def test_default_demonstrations_go_from_above_the_port_through_it_to_their_stone(default_scene, safety_gate):
    port = default_scene.port.center_m
    axis = default_scene.port.axis
    for d in load_demonstrations(DEFAULT_DEMOS_DIR):
        tips = tip_path(d)
        assert (tips[0] - port) @ axis < -0.05  # starts 60 mm above the port
        np.testing.assert_allclose(tips[-1], default_scene.stone_centers[d.name], atol=1e-6)
        depth = (tips - port) @ axis
        crossing = tips[np.argmax(depth >= 0)]
        assert np.linalg.norm(crossing - port) < 1e-4  # enters through the port centre
        assert np.max(np.abs(np.diff(d.q_rad, axis=0))) < 0.01  # smooth: < 0.01 rad per 20 ms sample
        inside = depth > 0
        for q in d.q_rad[inside][::10]:  # the gate, including the 20 deg surface-angle limit
            v = safety_gate.check_pose(q, port)
            assert v.ok, v.codes
        final = safety_gate.check_pose(d.q_rad[-1], port)
        assert final.surface_angle_deg is not None and final.surface_angle_deg >= 20.0


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 40), tool=st.floats(0.05, 0.3))
def test_any_valid_demonstration_survives_format_and_parse(seed, n, tool):
    rng = np.random.default_rng(seed)
    d = Demonstration("d", np.cumsum(rng.uniform(1e-3, 0.1, n)), rng.uniform(-3, 3, (n, 6)), tool)
    back = parse_demonstration(format_demonstration(d))
    np.testing.assert_allclose(back.t_s, d.t_s, atol=5e-10)
    np.testing.assert_allclose(back.q_rad, d.q_rad, atol=5e-13)
    assert back.tool_length_m == d.tool_length_m


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_mangled_files_give_a_demonstration_or_a_format_error_never_another_exception(data):
    text = format_demonstration(_demo(6))
    pos = data.draw(st.integers(0, len(text) - 1))
    cut = data.draw(st.integers(0, 20))
    insert = data.draw(st.text(alphabet="0123456789.,-e#naif \n:", max_size=8))
    mangled = text[:pos] + insert + text[pos + cut :]
    try:
        d = parse_demonstration(mangled, source="mangled.csv")
    except DemoFormatError as exc:
        assert "mangled.csv" in str(exc)
    else:
        assert d.n_samples >= 2 and np.all(np.isfinite(d.q_rad)) and np.all(np.diff(d.t_s) > 0)
