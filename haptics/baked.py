"""A baked field (paper section 3.1): the grid, its trilinear 1 kHz lookup, and its error.

The paper uses the force field "as a lookup table when providing haptic assistance"
(section 3.1, after eq. 25). A :class:`BakedField` holds ``-grad Phi`` (and the damping
coefficient ``Dbar`` of eq. 24 when the gains differ per point) at every node of a regular
:class:`GridSpec` (:func:`haptics.bake.bake_field` computes them), interpolates trilinearly
and adds the dissipative term ``-Dbar(x) v`` for the current velocity, then bounds the sum
with :func:`haptics.field.saturate` (the same bound as :meth:`PotentialField.force`).

Outside the grid. A query outside the baked box is clamped to the nearest point of the
box: the lookup returns the (bounded) force of the box surface there, so it is finite,
bounded by ``max_force_n`` and continuous across the box boundary. Bake a box that
covers the workspace with margin.

Baked-vs-exact error (1 mm grid, sigma 1.5 mm). The truncation error at the nodes is
below 1e-6 of ``max_force_n`` (tested, ``unit_tests/test_bake.py``; the benchmark measured
at most 2.7e-7 N). Between nodes the trilinear interpolation error dominates. Where the
field is smooth, 1-10 mm from a single path, it is a few mN (tested: < 10 mN). It is large
only where the exact field itself turns within about a sigma: on the ridges midway
between neighbouring demonstrations (the force flips from one path to the other over
~sigma^2 / separation), at the ends of the paths and at a stiffness step far off the path
(tested: < 6 % of the maximum at the kidney wall). ``bench/bench_field.py`` measured, over
random points of the box: default field median 0.2 mN, p90 13 mN, p99 0.67 N, 4 % of the
points above 0.1 N; the 5 x 300 mm sizing case (5 interleaved spirals, ridges everywhere
between them) median 0.4 mN, p90 0.39 N, p99 2.0 N; the worst points (up to the full
flip, ~2 x 8 N) lie on ridges 35-40 mm from any demonstration point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from .field import FieldInputError, FloatArray, PotentialField, as_query_points, saturate, saturate_scalar

if TYPE_CHECKING:
    from .bake import BakeStats

#: Default spacing of a baked grid, m.
DEFAULT_SPACING_M = 1e-3


@dataclass(frozen=True)
class GridSpec:
    """A regular grid: ``shape`` nodes from ``origin_m`` with ``spacing_m`` between them."""

    origin_m: tuple[float, float, float]
    spacing_m: float
    shape: tuple[int, int, int]

    @staticmethod
    def covering(lower_m: npt.ArrayLike, upper_m: npt.ArrayLike, spacing_m: float = DEFAULT_SPACING_M) -> GridSpec:
        """The grid from ``lower_m`` with ``spacing_m`` whose last nodes reach ``upper_m``
        (rounded to the nearest whole number of steps)."""
        lo = np.asarray(lower_m, dtype=float)
        hi = np.asarray(upper_m, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise FieldInputError("grid bounds must be two finite (3,) points")
        if not (math.isfinite(spacing_m) and spacing_m > 0):
            raise FieldInputError(f"grid spacing must be finite and > 0, got {spacing_m!r}")
        if np.any(hi <= lo):
            raise FieldInputError(f"grid upper bound {hi.tolist()} must exceed lower bound {lo.tolist()} on every axis")
        steps = np.maximum(1, np.round((hi - lo) / spacing_m).astype(int))
        return GridSpec(
            (float(lo[0]), float(lo[1]), float(lo[2])),
            float(spacing_m),
            (int(steps[0]) + 1, int(steps[1]) + 1, int(steps[2]) + 1),
        )

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.shape))

    @property
    def upper_m(self) -> tuple[float, float, float]:
        (ox, oy, oz), (nx, ny, nz), h = self.origin_m, self.shape, self.spacing_m
        return ox + (nx - 1) * h, oy + (ny - 1) * h, oz + (nz - 1) * h

    def axes(self) -> list[FloatArray]:
        return [
            o + self.spacing_m * np.arange(n, dtype=np.float64) for o, n in zip(self.origin_m, self.shape, strict=True)
        ]

    def nodes(self, flat_lo: int, flat_hi: int) -> FloatArray:
        """Coordinates (M, 3) of the nodes with C-order flat indices [flat_lo, flat_hi)."""
        i, j, k = np.unravel_index(np.arange(flat_lo, flat_hi), self.shape)
        o = np.asarray(self.origin_m)
        out: FloatArray = o + self.spacing_m * np.stack([i, j, k], axis=1)
        return out


class BakedField:
    """A baked force field: trilinear lookup of ``-grad Phi`` plus ``-Dbar v``, bounded.

    Use :meth:`force_xyz` in the real-time loop (scalar Python, no numpy per call) and
    :meth:`force` for arrays. Construct with :func:`haptics.bake.bake_field` or
    :func:`haptics.field_file.load_field`; ``truncation_ratio`` records the kernel truncation
    the values were baked with (:mod:`haptics.bake`).
    """

    def __init__(
        self,
        grid: GridSpec,
        values: npt.ArrayLike,
        damping_uniform: float,
        max_force_n: float,
        *,
        truncation_ratio: float,
        field: PotentialField | None = None,
        demo_names: tuple[str, ...] = (),
        demo_checksums: tuple[str, ...] = (),
        params: dict[str, Any] | None = None,
        stats: BakeStats | None = None,
    ) -> None:
        values = np.ascontiguousarray(values, dtype=np.float32)
        nx, ny, nz = grid.shape
        if min(grid.shape) < 2:
            raise FieldInputError(f"a baked grid needs at least 2 nodes per axis, got shape {grid.shape}")
        channels = 3 if math.isfinite(damping_uniform) else 4
        if values.shape != (nx, ny, nz, channels):
            raise FieldInputError(
                f"baked values must have shape {(nx, ny, nz, channels)} for this grid, got {values.shape}"
            )
        if not np.all(np.isfinite(values)):
            raise FieldInputError("baked values must be finite")
        if not (math.isfinite(max_force_n) and max_force_n > 0):
            raise FieldInputError(f"max_force_n must be finite and > 0, got {max_force_n!r}")
        self.grid = grid
        self.values = values
        self.values.setflags(write=False)
        self.damping_uniform = float(damping_uniform)
        self.max_force_n = float(max_force_n)
        self.field = field
        self.truncation_ratio = float(truncation_ratio)
        self.demo_names = tuple(demo_names)
        self.demo_checksums = tuple(demo_checksums)
        self.params = dict(params or {})
        self.stats = stats
        #: Set by :func:`haptics.defaults.default_field` to the cache file it used.
        self.cache_path: Path | None = None
        # Scalar constants for the real-time path.
        self._c = channels
        self._mv = self.values.reshape(-1).data  # a memoryview of the float32 values
        self._o = tuple(float(v) for v in grid.origin_m)
        self._inv_h = 1.0 / grid.spacing_m
        self._top = (float(nx - 1), float(ny - 1), float(nz - 1))
        self._last = (nx - 2, ny - 2, nz - 2)
        self._si = ny * nz * channels
        self._sj = nz * channels

    @property
    def channels(self) -> int:
        return self._c

    def force_xyz(
        self, x: float, y: float, z: float, vx: float = 0.0, vy: float = 0.0, vz: float = 0.0
    ) -> tuple[float, float, float]:
        """The bounded force (N) at tip position (x, y, z) m with velocity (vx, vy, vz) m/s.

        Pure scalar Python (about 30 float reads and a few dozen flops). Non-finite input
        raises :class:`FieldInputError`. Outside the grid, see the module docstring.
        """
        isf = math.isfinite
        if not (isf(x) and isf(y) and isf(z) and isf(vx) and isf(vy) and isf(vz)):
            raise FieldInputError("position and velocity must be finite (found NaN or inf)")
        o = self._o
        ih = self._inv_h
        tx, ty, tz = self._top
        gx = (x - o[0]) * ih
        gy = (y - o[1]) * ih
        gz = (z - o[2]) * ih
        gx = 0.0 if gx < 0.0 else (tx if gx > tx else gx)
        gy = 0.0 if gy < 0.0 else (ty if gy > ty else gy)
        gz = 0.0 if gz < 0.0 else (tz if gz > tz else gz)
        lx, ly, lz = self._last
        i = int(gx)
        j = int(gy)
        k = int(gz)
        if i > lx:
            i = lx
        if j > ly:
            j = ly
        if k > lz:
            k = lz
        ax = gx - i
        ay = gy - j
        az = gz - k
        bx = 1.0 - ax
        by = 1.0 - ay
        bz = 1.0 - az
        c = self._c
        si = self._si
        sj = self._sj
        b000 = (i * si) + (j * sj) + k * c
        b001 = b000 + c
        b010 = b000 + sj
        b011 = b010 + c
        b100 = b000 + si
        b101 = b100 + c
        b110 = b100 + sj
        b111 = b110 + c
        w000 = bx * by * bz
        w001 = bx * by * az
        w010 = bx * ay * bz
        w011 = bx * ay * az
        w100 = ax * by * bz
        w101 = ax * by * az
        w110 = ax * ay * bz
        w111 = ax * ay * az
        mv = self._mv
        fx = (
            w000 * mv[b000]
            + w001 * mv[b001]
            + w010 * mv[b010]
            + w011 * mv[b011]
            + w100 * mv[b100]
            + w101 * mv[b101]
            + w110 * mv[b110]
            + w111 * mv[b111]
        )
        fy = (
            w000 * mv[b000 + 1]
            + w001 * mv[b001 + 1]
            + w010 * mv[b010 + 1]
            + w011 * mv[b011 + 1]
            + w100 * mv[b100 + 1]
            + w101 * mv[b101 + 1]
            + w110 * mv[b110 + 1]
            + w111 * mv[b111 + 1]
        )
        fz = (
            w000 * mv[b000 + 2]
            + w001 * mv[b001 + 2]
            + w010 * mv[b010 + 2]
            + w011 * mv[b011 + 2]
            + w100 * mv[b100 + 2]
            + w101 * mv[b101 + 2]
            + w110 * mv[b110 + 2]
            + w111 * mv[b111 + 2]
        )
        if c == 3:
            dd = self.damping_uniform
        else:
            dd = (
                w000 * mv[b000 + 3]
                + w001 * mv[b001 + 3]
                + w010 * mv[b010 + 3]
                + w011 * mv[b011 + 3]
                + w100 * mv[b100 + 3]
                + w101 * mv[b101 + 3]
                + w110 * mv[b110 + 3]
                + w111 * mv[b111 + 3]
            )
        return saturate_scalar(fx - dd * vx, fy - dd * vy, fz - dd * vz, self.max_force_n)

    def _interp(self, xs: FloatArray) -> FloatArray:
        """Trilinear interpolation of all channels at clamped points (M, 3) -> (M, C)."""
        g = (xs - np.asarray(self._o)) * self._inv_h
        g = np.clip(g, 0.0, np.asarray(self._top))
        base = np.minimum(np.floor(g).astype(int), np.asarray(self._last))
        a = g - base
        out = np.zeros((xs.shape[0], self._c))
        for di in (0, 1):
            wx = a[:, 0] if di else 1.0 - a[:, 0]
            for dj in (0, 1):
                wy = a[:, 1] if dj else 1.0 - a[:, 1]
                for dk in (0, 1):
                    wz = a[:, 2] if dk else 1.0 - a[:, 2]
                    vals = self.values[base[:, 0] + di, base[:, 1] + dj, base[:, 2] + dk]
                    out += (wx * wy * wz)[:, None] * vals
        return out

    def raw_force(self, x: npt.ArrayLike, v: npt.ArrayLike | None = None) -> FloatArray:
        """The interpolated eq. 25 before the bound: (3,) or (M, 3)."""
        xs, single = as_query_points(x)
        vals = self._interp(xs)
        f = vals[:, :3].copy()
        if v is not None:
            vs, _ = as_query_points(v, "v")
            if vs.shape != xs.shape:
                raise FieldInputError(f"v must have the same shape as x, got {np.shape(v)} vs {np.shape(x)}")
            dd = self.damping_uniform if self._c == 3 else vals[:, 3:4]
            f = f - dd * vs
        return f[0] if single else f

    def force(self, x: npt.ArrayLike, v: npt.ArrayLike | None = None) -> FloatArray:
        """Vectorised :meth:`force_xyz`: the bounded force for (3,) or (M, 3) positions."""
        return saturate(self.raw_force(x, v), self.max_force_n)
