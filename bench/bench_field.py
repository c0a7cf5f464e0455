"""Haptic field benchmark: bake cost, lookup time per query, baked-vs-exact error.

Case A (the sizing case): 5 synthetic demonstrations of 300 mm each (a descending
spiral from the top of the box into a port, then a curve to one of 5 stones), re-sampled
every 0.5 mm (3005 points), baked over a 120 x 120 x 150 mm box at 1 mm (121 x 121 x 151 =
2.2 M nodes) with the default profile, sigma 1.5 mm, truncation ratio 1e-9, one thread.

Case B: the default field (the three committed demonstrations of ``assets/demos`` on the
default scene, which share their approach above the port), over its default box.

Per query, in the same run and on the same random points of the box: the baked scalar
lookup ``BakedField.force_xyz`` (the 1 kHz path) beside the exact evaluation
``PotentialField.force`` (numpy over all N points). Each call is timed on its own with
``time.perf_counter_ns`` and the GC paused. Goals: bake <= 20 s, lookup median
<= 10 us.

    python -m bench field        # or: python bench/bench_field.py
"""

from __future__ import annotations

import math
import random
import resource
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import gc_paused, print_table, stats_us, write_result
from haptics.bake import bake_field, truncated_terms
from haptics.baked import GridSpec
from haptics.field import PotentialField
from haptics.profile import FieldGeometry

BOX_LO = np.array([-0.060, -0.060, -0.090])
BOX_HI = np.array([0.060, 0.060, 0.060])
PORT = np.array([0.0, 0.0, 0.0])
KIDNEY_C = np.array([0.0, 0.0, -0.055])
KIDNEY_R = 0.030
PATH_LENGTH_M = 0.300


def _inside_kidney(points):
    return np.linalg.norm(np.atleast_2d(points) - KIDNEY_C, axis=1) < KIDNEY_R


def _path(k: int, turns: float, n: int = 4000) -> np.ndarray:
    """Demonstration k: a spiral from the box top down to the port, then a curve to a stone."""
    phase = 2 * math.pi * k / 5
    t = np.linspace(0.0, 1.0, n)
    r = 0.045 * (1 - t) ** 2
    a = phase + 2 * math.pi * turns * t
    z = 0.058 * (1 - t) ** 1.5
    outside = np.stack([r * np.cos(a), r * np.sin(a), z], axis=1)
    stone = KIDNEY_C + np.array([0.018 * math.cos(phase), 0.018 * math.sin(phase), -0.012])
    ctrl = PORT + np.array([0.0, 0.0, -0.025])
    b = np.linspace(0.0, 1.0, n)[1:, None]
    inside = (1 - b) ** 2 * PORT + 2 * (1 - b) * b * ctrl + b**2 * stone
    return np.vstack([outside, inside])


def _length(p):
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def synthetic_paths() -> list[np.ndarray]:
    """Five paths of 300 mm (the spiral's number of turns solved by bisection)."""
    out = []
    for k in range(5):
        lo, hi = 0.0, 10.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _length(_path(k, mid)) < PATH_LENGTH_M else (lo, mid)
        out.append(_path(k, 0.5 * (lo + hi)))
    return out


def _time_calls(fn, args_list) -> dict:
    ts = []
    pc = time.perf_counter_ns
    with gc_paused():
        for args in args_list:
            t0 = pc()
            fn(*args)
            ts.append(pc() - t0)
    return stats_us(np.asarray(ts) * 1e-9)


def measure(field: PotentialField, grid: GridSpec, label: str, n_lookup: int, n_exact: int, seed: int) -> dict:
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    c0 = time.process_time()
    baked = bake_field(field, grid)
    bake_cpu_s = time.process_time() - c0
    bake_s = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    lo, hi = np.asarray(grid.origin_m), np.asarray(grid.upper_m)
    rng = random.Random(seed)
    pts = [
        tuple(rng.uniform(lo[c], hi[c]) for c in range(3)) + tuple(rng.uniform(-0.05, 0.05) for _ in range(3))
        for _ in range(n_lookup)
    ]
    # Interleave the peers in rounds so drift of the machine hits both alike.
    fast, exact = [], []
    for r in range(5):
        fast.append(_time_calls(baked.force_xyz, pts[r::5]))
        chunk = pts[r::5][: n_exact // 5]
        exact.append(_time_calls(lambda x, y, z, vx, vy, vz: field.force((x, y, z), (vx, vy, vz)), chunk))
    fast_all = _time_calls(baked.force_xyz, pts)
    exact_all = _time_calls(lambda x, y, z, vx, vy, vz: field.force((x, y, z), (vx, vy, vz)), pts[:n_exact])
    xs = np.array([p[:3] for p in pts[:6000]])
    vs = np.array([p[3:] for p in pts[:6000]])
    err = np.linalg.norm(baked.force(xs, vs) - field.force(xs, vs), axis=1)
    from scipy.spatial import cKDTree

    worst = np.argsort(err)[::-1][:60]
    worst_dist_mm = cKDTree(field.points).query(xs[worst])[0] * 1e3
    # Near the path: 1..10 mm off a random demonstration point.
    nrng = np.random.default_rng(seed)
    base = field.points[nrng.integers(0, field.n_points, 3000)]
    off = nrng.normal(size=(3000, 3))
    off *= (nrng.uniform(0.001, 0.010, 3000) / np.linalg.norm(off, axis=1))[:, None]
    near = np.clip(base + off, lo, hi)
    err_near = np.linalg.norm(baked.force(near) - field.force(near), axis=1)
    _, g_trunc, _, counts = truncated_terms(field, xs[:500])
    trunc_err = float(np.max(np.linalg.norm(g_trunc - field.gradient(xs[:500]), axis=1)))
    st = baked.stats
    return {
        "label": label,
        "n_points": field.n_points,
        "grid_shape": list(grid.shape),
        "n_nodes": grid.n_nodes,
        "bake_s": bake_s,
        "bake_cpu_s": bake_cpu_s,
        "pairs_per_node": st.pairs / st.n_nodes,
        "max_candidates_per_block": st.k_max,
        "values_mb": st.values_bytes / 1e6,
        "peak_rss_mb_before": rss0 / 1024,
        "peak_rss_mb_after": rss1 / 1024,
        "lookup_us": fast_all,
        "lookup_rounds_median_us": [r["median_us"] for r in fast],
        "exact_us": exact_all,
        "exact_rounds_median_us": [r["median_us"] for r in exact],
        "exact_over_lookup_median": exact_all["median_us"] / fast_all["median_us"],
        "error_box_n": {
            "median": float(np.median(err)),
            "p90": float(np.percentile(err, 90)),
            "p99": float(np.percentile(err, 99)),
            "max": float(err.max()),
            "fraction_over_0.1_n": float(np.mean(err > 0.1)),
            "worst_60_nearest_point_mm_median": float(np.median(worst_dist_mm)),
        },
        "error_near_path_n": {
            "median": float(np.median(err_near)),
            "p99": float(np.percentile(err_near, 99)),
            "max": float(err_near.max()),
        },
        "truncation_error_max_n": trunc_err,
        "truncation_candidates_median": float(np.median(counts)),
        "max_force_n": field.max_force_n,
    }


def main(argv=None) -> dict:
    from haptics.defaults import DEFAULT_DEMOS_DIR, grid_around
    from haptics.demos import load_demonstrations

    geometry = FieldGeometry(tuple(PORT), (0.0, 0.0, -1.0), _inside_kidney, key="bench")
    paths = synthetic_paths()
    field_a = PotentialField.from_demonstrations(paths, geometry)
    grid_a = GridSpec.covering(BOX_LO, BOX_HI, 1e-3)
    results = {"case_a": measure(field_a, grid_a, "5 x 300 mm, 120x120x150 mm @ 1 mm", 20000, 2000, 1)}
    results["case_a"]["path_lengths_mm"] = [_length(p) * 1e3 for p in paths]
    try:
        from twin.scene import load_scene

        scene = load_scene()
        field_b = PotentialField.from_demonstrations(load_demonstrations(DEFAULT_DEMOS_DIR), scene)
        results["case_b"] = measure(field_b, grid_around(field_b.points), "default field (3 demos)", 20000, 2000, 2)
    except Exception as exc:  # the default scene is optional for this benchmark
        results["case_b_error"] = f"{type(exc).__name__}: {exc}"

    rows = []
    for key in ("case_a", "case_b"):
        if key not in results:
            continue
        r = results[key]
        rows.append(
            [
                r["label"],
                r["n_points"],
                "x".join(map(str, r["grid_shape"])),
                r["bake_s"],
                r["bake_cpu_s"],
                r["pairs_per_node"],
                r["values_mb"],
                r["peak_rss_mb_after"],
                r["lookup_us"]["median_us"],
                r["lookup_us"]["p99_us"],
                r["exact_us"]["median_us"],
                r["exact_us"]["p99_us"],
                r["exact_over_lookup_median"],
            ]
        )
    print_table(
        "field: bake and per-query lookup (baked scalar force_xyz vs exact PotentialField.force)",
        [
            "case",
            "N",
            "grid",
            "bake s",
            "bake cpu s",
            "pairs/node",
            "values MB",
            "peak RSS MB",
            "lookup med us",
            "lookup p99 us",
            "exact med us",
            "exact p99 us",
            "exact/lookup",
        ],
        rows,
    )
    rows = []
    for key in ("case_a", "case_b"):
        if key not in results:
            continue
        r = results[key]
        rows.append(
            [
                r["label"],
                r["error_box_n"]["median"],
                r["error_box_n"]["p90"],
                r["error_box_n"]["p99"],
                r["error_box_n"]["max"],
                r["error_box_n"]["fraction_over_0.1_n"],
                r["error_box_n"]["worst_60_nearest_point_mm_median"],
                r["error_near_path_n"]["median"],
                r["error_near_path_n"]["p99"],
                r["error_near_path_n"]["max"],
                r["truncation_error_max_n"],
            ]
        )
    print_table(
        "field: baked vs exact |F| error (N; device max 8 N)",
        [
            "case",
            "box median",
            "box p90",
            "box p99",
            "box max",
            "box >0.1N",
            "worst: dist mm",
            "near median",
            "near p99",
            "near max",
            "trunc max",
        ],
        rows,
    )
    path = write_result("field", results)
    print(f"\nwrote {path}")
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
