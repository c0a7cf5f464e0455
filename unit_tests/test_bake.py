"""Baking: KD-tree truncation error, baked vs exact, the scalar lookup, outside the grid,
the field file, the progress callback, the default-field cache and the CLI."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from haptics.bake import bake_field, truncated_terms
from haptics.baked import GridSpec
from haptics.field import FieldInputError, PotentialField
from haptics.field_file import FIELD_FORMAT_VERSION, FieldFileError, load_field, save_field

from .test_field_support import line_field, random_field

BOX_LO = (-0.02, -0.02, -0.07)
BOX_HI = (0.02, 0.02, 0.07)


@pytest.fixture(scope="module")
def field():
    return line_field()


@pytest.fixture(scope="module")
def baked(field):
    return bake_field(field, GridSpec.covering(BOX_LO, BOX_HI, 1e-3))


def _near_path_points(rng, n, z_lo, z_hi, d_lo=0.001, d_hi=0.010):
    d = rng.uniform(d_lo, d_hi, n)
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([d * np.cos(a), d * np.sin(a), rng.uniform(z_lo, z_hi, n)], axis=1)


def _truncation_error(f, x, ratio):
    _, g_trunc, d_trunc, counts = truncated_terms(f, x, ratio)
    err = np.max(np.linalg.norm(g_trunc - f.gradient(x), axis=1))
    return err, np.max(np.abs(d_trunc - f.damping_coefficient(x))), counts


@pytest.mark.parametrize("kind", ["line", "line far field", "random per-point sigma"])
def test_kernel_truncation_error_is_below_1e_minus_6_of_the_force_scale(field, kind):
    """The unbounded gradient (eq. 25 before the bound) of the truncated sum against the full
    sum, near the points and up to 150 mm away, where the raw spring force is ~S d0."""
    rng = np.random.default_rng(11)
    f = field if kind.startswith("line") else random_field(rng, 2000, spread_m=0.03)
    if kind == "line":
        x = rng.uniform(BOX_LO, BOX_HI, size=(300, 3))
    elif kind == "line far field":
        x = _near_path_points(rng, 300, -0.06, 0.06, 0.03, 0.15)
    else:
        x = rng.normal(size=(300, 3)) * 0.03
    err, derr, counts = _truncation_error(f, x, 1e-9)
    assert np.median(counts) < 0.5 * f.n_points  # points really are dropped
    assert err < 1e-6 * f.max_force_n
    assert derr < 1e-6 * f.max_force_n
    # The same measurement sees a coarse truncation (so the bound above is not vacuous).
    coarse, _, _ = _truncation_error(f, x, 0.3)
    assert coarse > 1e-6 * f.max_force_n


def test_baked_nodes_hold_the_exact_field(field, baked):
    rng = np.random.default_rng(2)
    g = baked.grid
    idx = np.stack([rng.integers(0, n, 400) for n in g.shape], axis=1)
    x = np.asarray(g.origin_m) + g.spacing_m * idx
    exact = -field.gradient(x)
    stored = baked.values[idx[:, 0], idx[:, 1], idx[:, 2], :3]
    np.testing.assert_allclose(stored, exact, rtol=1e-6, atol=1e-6 * field.max_force_n)


def test_baking_cost_is_not_all_pairs(field, baked):
    assert baked.stats.pairs < 0.35 * field.n_points * baked.grid.n_nodes
    assert baked.stats.k_max < field.n_points


@pytest.mark.parametrize(
    "region, z_lo, z_hi, bound_n",
    [
        ("funnel", 0.005, 0.035, 0.01),
        ("tissue", -0.020, -0.005, 0.01),
        ("kidney", -0.055, -0.030, 0.01),
    ],
)
def test_baked_lookup_is_within_10_mN_of_the_exact_force_near_the_path(field, baked, region, z_lo, z_hi, bound_n):
    """Documented error of the 1 mm lookup where the field is smooth (1-10 mm from the path)."""
    x = _near_path_points(np.random.default_rng(5), 2000, z_lo, z_hi)
    err = np.linalg.norm(baked.force(x) - field.force(x), axis=1)
    assert err.max() < bound_n


def test_baked_lookup_error_over_the_box_is_small_except_at_the_kidney_wall_step(field, baked):
    """Where the stiffness steps from tissue to kidney (z = -25 mm here) the field bends within
    a sigma, far off the path most (the along-path force there grows like dS/ds * d^2 / 2);
    a 1 mm lookup cannot follow it. Elsewhere the error stays under 1 % of the maximum."""
    x = np.random.default_rng(6).uniform(BOX_LO, BOX_HI, size=(4000, 3))
    err = np.linalg.norm(baked.force(x) - field.force(x), axis=1)
    assert np.median(err) < 1e-3 * field.max_force_n
    wall = np.abs(x[:, 2] + 0.025) < 0.005
    assert err[~wall].max() < 0.01 * field.max_force_n
    assert err[wall].max() < 0.06 * field.max_force_n


@settings(max_examples=150, deadline=None)
@given(p=st.tuples(*[st.floats(-0.2, 0.2)] * 3), v=st.tuples(*[st.floats(-1.0, 1.0)] * 3))
def test_scalar_lookup_equals_the_array_lookup_inside_and_outside_the_grid(baked, p, v):
    fast = np.array(baked.force_xyz(*p, *v))
    arr = baked.force(np.array(p), np.array(v))
    np.testing.assert_allclose(fast, arr, rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(fast) <= baked.max_force_n * (1 + 1e-15)


def test_outside_the_grid_the_force_is_that_of_the_nearest_box_point(baked):
    lo, hi = np.asarray(baked.grid.origin_m), np.asarray(baked.grid.upper_m)
    rng = np.random.default_rng(9)
    far = rng.normal(size=(50, 3)) * 5.0
    np.testing.assert_allclose(baked.force(far), baked.force(np.clip(far, lo, hi)), rtol=1e-12)
    assert np.all(np.isfinite(baked.force(far)))
    with pytest.raises(FieldInputError, match="finite"):
        baked.force_xyz(float("nan"), 0.0, 0.0)


def test_velocity_term_uses_the_interpolated_damping_when_gains_differ(tmp_path):
    pts = np.stack([np.zeros(81), np.zeros(81), np.linspace(-0.02, 0.02, 81)], axis=1)
    damping = np.linspace(1.0, 9.0, 81)
    f = PotentialField(pts, 300.0, 1.5e-3, 0.0, damping)
    b = bake_field(f, GridSpec.covering((-0.01, -0.01, -0.025), (0.01, 0.01, 0.025), 1e-3))
    assert b.channels == 4
    x = np.array([0.002, 0.0, 0.007])  # a node
    v = np.array([0.0, 0.1, 0.0])
    np.testing.assert_allclose(b.raw_force(x, v) - b.raw_force(x), -f.damping_coefficient(x) * v, rtol=1e-5)
    back = load_field(save_field(tmp_path / "d.npz", b))
    np.testing.assert_array_equal(back.values, b.values)
    assert back.force_xyz(0.002, 0.0, 0.007, 0.0, 0.1, 0.0) == b.force_xyz(0.002, 0.0, 0.007, 0.0, 0.1, 0.0)


def test_field_file_round_trip_keeps_grid_values_parameters_and_checksums(tmp_path, baked):
    path = save_field(tmp_path / "f.npz", baked)
    back = load_field(path)
    assert back.grid == baked.grid
    np.testing.assert_array_equal(back.values, baked.values)
    assert back.demo_checksums == baked.demo_checksums and len(back.demo_checksums) == 1
    assert back.params == baked.params and back.params["sigma_m"] == 1.5e-3
    np.testing.assert_array_equal(back.field.points, baked.field.points)
    np.testing.assert_array_equal(back.field.stiffness, baked.field.stiffness)
    for x in ([0.003, 0.001, 0.01], [0.5, 0.5, 0.5]):
        assert back.force_xyz(*x) == baked.force_xyz(*x)


def _rewrite(src, dst, **changes):
    with np.load(src, allow_pickle=False) as data:
        content = {k: data[k] for k in data.files}
    for k, v in changes.items():
        if v is None:
            content.pop(k)
        else:
            content[k] = v
    np.savez(dst, **content)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(version=np.array(FIELD_FORMAT_VERSION + 1)), "version 2"),
        (dict(format=np.array("something-else")), "format is 'something-else'"),
        (dict(values=None), r"missing entries \['values'\]"),
        (dict(shape=np.array([3, 3, 3])), "inconsistent field file"),
        (dict(sigma=np.array([-1.0])), "inconsistent field file"),
    ],
)
def test_field_loader_rejects_other_versions_formats_and_inconsistent_files(tmp_path, baked, change, message):
    good = save_field(tmp_path / "good.npz", baked)
    bad = tmp_path / "bad.npz"
    _rewrite(good, bad, **change)
    with pytest.raises(FieldFileError, match=message) as info:
        load_field(bad)
    assert str(bad) in str(info.value)


def test_field_loader_names_missing_and_unreadable_files(tmp_path):
    with pytest.raises(FieldFileError, match="no such field file"):
        load_field(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FieldFileError, match="not a readable"):
        load_field(tmp_path / "junk.npz")


def test_progress_is_reported_from_zero_up_to_the_total_in_order():
    f = PotentialField(np.zeros((1, 3)), 100.0, 1e-3)
    grid = GridSpec.covering((-0.01,) * 3, (0.01,) * 3, 1e-3)
    seen = []
    bake_field(f, grid, progress=lambda done, total: seen.append((done, total)))
    assert seen[0] == (0, grid.n_nodes) and seen[-1] == (grid.n_nodes, grid.n_nodes)
    assert all(a[0] <= b[0] for a, b in itertools.pairwise(seen))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: GridSpec.covering((0, 0, 0), (0.01, 0.01, 0.0), 1e-3), "must exceed"),
        (lambda: GridSpec.covering((0, 0, 0), (0.01, 0.01, 0.01), 0.0), "spacing"),
        (lambda: GridSpec.covering((0, 0, np.nan), (0.01, 0.01, 0.01), 1e-3), "finite"),
        (
            lambda: bake_field(
                PotentialField(np.zeros((1, 3)), 1.0, 1e-3),
                GridSpec.covering((0, 0, 0), (0.01,) * 3, 1e-3),
                truncation_ratio=0.0,
            ),
            "truncation_ratio",
        ),
        (
            lambda: bake_field(
                PotentialField(np.zeros((1, 3)), 1.0, 1e-3), GridSpec.covering((0, 0, 0), (0.01,) * 3, 1e-3), block=0
            ),
            "block",
        ),
    ],
)
def test_bad_bake_input_is_rejected(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_default_field_is_baked_once_then_served_from_the_cache(tmp_path, monkeypatch, default_scene):
    import haptics.defaults as defaults
    from haptics.profile import StiffnessProfile

    first = defaults.default_field(default_scene, cache_dir=tmp_path, grid_spacing_m=4e-3)
    assert first.cache_path is not None and first.cache_path.exists()
    assert len(first.demo_checksums) == 3

    def no_bake(*a, **k):
        raise AssertionError("the cached field should have been used")

    monkeypatch.setattr(defaults, "bake_field", no_bake)
    second = defaults.default_field(default_scene, cache_dir=tmp_path, grid_spacing_m=4e-3)
    assert second.cache_path == first.cache_path
    np.testing.assert_array_equal(second.values, first.values)
    monkeypatch.undo()
    other = defaults.default_field(
        default_scene, cache_dir=tmp_path, grid_spacing_m=4e-3, profile=StiffnessProfile(pull_n=0.3)
    )
    assert other.cache_path != first.cache_path
    first.cache_path.write_bytes(b"corrupt")  # a broken cache file is rebuilt, not trusted
    rebuilt = defaults.default_field(default_scene, cache_dir=tmp_path, grid_spacing_m=4e-3)
    np.testing.assert_array_equal(rebuilt.values, first.values)


def test_cli_builds_and_shows_a_field(tmp_path, capsys):
    from haptics.defaults import DEFAULT_DEMOS_DIR
    from twin.cli import main

    out = tmp_path / "field.npz"
    assert (
        main(["field", "build", "--demos", str(DEFAULT_DEMOS_DIR), "--out", str(out), "--grid-m", "0.004", "--quiet"])
        == 0
    )
    baked = load_field(out)
    assert baked.demo_names == ("stone_lower", "stone_middle", "stone_upper")
    png = tmp_path / "field.png"
    assert main(["field", "show", str(out), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["field", "build", "--demos", str(tmp_path / "missing.csv"), "--out", str(out)]) == 2
    assert "no such demonstration file" in capsys.readouterr().err


class _Blob(bytes):
    def __repr__(self) -> str:  # keep hypothesis reports short
        return f"<{len(self)} bytes of a field file>"


@pytest.fixture(scope="module")
def small_field_bytes(tmp_path_factory):
    f = PotentialField(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.002]]), 300.0, 1e-3)
    b = bake_field(f, GridSpec.covering((-0.003,) * 3, (0.003,) * 3, 1e-3))
    return _Blob(save_field(tmp_path_factory.mktemp("fz") / "f.npz", b).read_bytes())


@settings(max_examples=120, deadline=None)
@given(data=st.data())
def test_corrupted_field_files_load_or_raise_a_field_file_error_only(tmp_path_factory, small_field_bytes, data):
    raw = bytearray(small_field_bytes)
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    path = tmp_path_factory.mktemp("bad") / "c.npz"
    path.write_bytes(bytes(raw))
    try:
        b = load_field(path)
    except FieldFileError as exc:
        assert str(path) in str(exc)
    else:
        assert np.all(np.isfinite(b.values))
        assert np.linalg.norm(b.force_xyz(0.001, 0.0, 0.0)) <= b.max_force_n * (1 + 1e-15)
