"""Baking the field of eqs. 20-25 on a grid (a :class:`haptics.baked.BakedField`).

:func:`bake_field` evaluates ``-grad Phi`` (and the damping coefficient ``Dbar`` of
eq. 24 when the gains differ per point) at every node of a regular grid; the lookup and
its error are in :mod:`haptics.baked`, the file in :mod:`haptics.field_file`.

Kernel truncation. Every node only uses the points whose log-weight (eq. 21, shifted as
in ``haptics.field``) is within ``T`` of the largest, with ``T = T0 + ln(1 + d0 / smin)``,
``T0 = -ln(truncation_ratio)`` and d0 the node's nearest-point distance (the log term keeps
the error from growing far from the paths, see ``_cutoff_t``). A point at distance d has
log-weight at most ``-d^2 / (2 smax^2)`` and the nearest at least ``-d0^2 / (2 smin^2)``,
so every point farther than ``R = smax sqrt(d0^2 / smin^2 + 2T)`` is below the cut-off.
The grid is cut into blocks of ``block``^3 nodes; a KD-tree (scipy.spatial.cKDTree) gives
each block a candidate ball that contains every node's R-ball, the candidates no node
needs are dropped, and eqs. 20-24 are evaluated densely over the rest. The cost is
O(nodes x candidates), not O(nodes x N).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from .baked import BakedField, GridSpec
from .field import FieldInputError, FloatArray, PotentialField, as_query_points, kernel_terms

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

DEFAULT_TRUNCATION_RATIO = 1e-9
#: Bumped whenever the baking algorithm changes what it writes, so old caches are rebuilt.
BAKE_ALGORITHM_VERSION = 2


def truncation_log_cutoff(truncation_ratio: float) -> float:
    """``T0 = -ln(truncation_ratio)``, the log-weight cut-off of the kernel truncation (module
    docstring); :class:`FieldInputError` unless the ratio is in (0, 1)."""
    if not (math.isfinite(truncation_ratio) and 0.0 < truncation_ratio < 1.0):
        raise FieldInputError(f"truncation_ratio must be in (0, 1), got {truncation_ratio!r}")
    return -math.log(truncation_ratio)


def _cutoff_t(t0: float, d0: FloatArray | float, smin: float) -> FloatArray:
    """The log-weight cut-off T at nearest distance d0: ``T0 + ln(1 + d0 / smin)``.

    A dropped point n with log-weight ``Delta`` below the largest adds at most about
    ``S_n |r_n| (1 + Delta) exp(-Delta)`` to grad Phi, and ``|r_n| ~ d0``; the extra
    ``ln(1 + d0 / smin)`` keeps ``d0 exp(-T)`` at or below ``smin exp(-T0)``, so the
    truncation error does not grow with the distance from the demonstrations."""
    cutoff: FloatArray = t0 + np.log1p(d0 / smin)
    return cutoff


def _block_terms(
    field: PotentialField, tree: cKDTree, x: FloatArray, centre: FloatArray, rho: float, t0: float
) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """Truncated eqs. 20-24 at the nodes ``x`` (M, 3) of one block (module docstring).

    ``centre`` is the block centre and ``rho`` bounds the distance of any node to it. The
    nearest point to the centre is at d0c, so every node's nearest point is within
    ``d0c + rho`` and every point a node needs (within R(x) of it) lies within
    ``smax sqrt((d0c + rho)^2 / smin^2 + 2 T(d0c + rho)) + rho`` of the centre: that
    ball is the candidate set. Its columns that no node of the block needs (farther than
    that node's own R(x), computed from its exact d0) are dropped before the dense
    evaluation. Returns (Phi, grad, Dbar, n_candidates_evaluated)."""
    smin = float(field.sigma.min())
    smax = float(field.sigma.max())
    d0c, _ = tree.query(centre)
    dmax = d0c + rho
    radius = smax * math.sqrt((dmax / smin) ** 2 + 2.0 * float(_cutoff_t(t0, dmax, smin))) + rho
    idx = np.asarray(tree.query_ball_point(centre, radius * (1.0 + 1e-12) + 1e-15), dtype=np.intp)
    f = field
    pts = f.points[idx]
    if idx.size > 8 and x.shape[0] > 1:
        d2 = np.subtract.outer(x[:, 0], pts[:, 0])
        d2 *= d2
        for c in (1, 2):
            dc = np.subtract.outer(x[:, c], pts[:, c])
            dc *= dc
            d2 += dc
        d0 = np.sqrt(d2.min(axis=1))
        r2_cut = smax * smax * ((d0 / smin) ** 2 + 2.0 * _cutoff_t(t0, d0, smin))
        need = np.any(d2 <= (r2_cut * (1.0 + 1e-12))[:, None], axis=0)
        idx = idx[need]
        pts = pts[need]
    phi, grad, dbar = kernel_terms(x, pts, f.stiffness[idx], f.inv_sigma2[idx], f.phi0[idx], f.damping[idx])
    return phi, grad, dbar, int(idx.size)


def truncated_terms(
    field: PotentialField, x: npt.ArrayLike, truncation_ratio: float = DEFAULT_TRUNCATION_RATIO
) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.int_]]:
    """The truncated evaluation of :func:`bake_field` at each point of ``x`` (M, 3) on its
    own (a block of one node: the tightest candidate set). Returns ``(Phi, grad, Dbar, n)``
    with ``n`` the candidate counts; for tests and diagnostics."""
    from scipy.spatial import cKDTree

    xs, _ = as_query_points(x)
    t0 = truncation_log_cutoff(truncation_ratio)
    tree = cKDTree(field.points)
    out_phi = np.empty(xs.shape[0])
    out_grad = np.empty((xs.shape[0], 3))
    out_dbar = np.empty(xs.shape[0])
    counts = np.empty(xs.shape[0], dtype=int)
    for m in range(xs.shape[0]):
        p, g, d, n = _block_terms(field, tree, xs[m : m + 1], xs[m], 0.0, t0)
        out_phi[m], out_grad[m], out_dbar[m], counts[m] = p[0], g[0], d[0], n
    return out_phi, out_grad, out_dbar, counts


@dataclass(frozen=True)
class BakeStats:
    """What a bake cost: wall time, nodes, points, the largest candidate set of a block,
    the baked array's bytes and the (node, point) pairs evaluated."""

    seconds: float
    n_nodes: int
    n_points: int
    k_max: int
    values_bytes: int
    pairs: int


def bake_field(
    field: PotentialField,
    grid: GridSpec,
    *,
    truncation_ratio: float = DEFAULT_TRUNCATION_RATIO,
    block: int = 6,
    progress: Callable[[int, int], None] | None = None,
    demo_names: tuple[str, ...] = (),
    demo_checksums: tuple[str, ...] = (),
    params: dict[str, Any] | None = None,
) -> BakedField:
    """Evaluate ``-grad Phi`` (and ``Dbar`` if the gains differ) at every node of ``grid``.

    The grid is cut into blocks of ``block``^3 nodes; each block evaluates eqs. 20-24
    over its KD-tree candidate set (module docstring), so the cost is
    O(nodes x candidates), not O(nodes x N). ``progress(done, total)``, if given, is called
    with the number of nodes baked so far and the total, from (0, total) to (total, total)
    as blocks finish (e.g. to drive a progress bar).
    """
    from scipy.spatial import cKDTree

    if not isinstance(field, PotentialField):
        raise FieldInputError("bake_field needs a PotentialField")
    if min(grid.shape) < 2:
        raise FieldInputError(f"a baked grid needs at least 2 nodes per axis, got shape {grid.shape}")
    if not (isinstance(block, int) and block >= 1):
        raise FieldInputError(f"block must be an integer >= 1, got {block!r}")
    t_cut = truncation_log_cutoff(truncation_ratio)
    t0 = time.perf_counter()
    uniform = bool(np.all(field.damping == field.damping[0]))
    channels = 3 if uniform else 4
    nx, ny, nz = grid.shape
    values = np.empty((nx, ny, nz, channels), dtype=np.float32)
    tree = cKDTree(field.points)
    axes = grid.axes()
    h = grid.spacing_m
    k_max = 0
    pairs = 0
    total = grid.n_nodes
    done = 0
    if progress is not None:
        progress(0, total)
    for i0 in range(0, nx, block):
        i1 = min(nx, i0 + block)
        for j0 in range(0, ny, block):
            j1 = min(ny, j0 + block)
            for k0 in range(0, nz, block):
                k1 = min(nz, k0 + block)
                gx, gy, gz = np.meshgrid(axes[0][i0:i1], axes[1][j0:j1], axes[2][k0:k1], indexing="ij")
                x = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
                centre = np.array(
                    [
                        (axes[0][i0] + axes[0][i1 - 1]) / 2,
                        (axes[1][j0] + axes[1][j1 - 1]) / 2,
                        (axes[2][k0] + axes[2][k1 - 1]) / 2,
                    ]
                )
                rho = 0.5 * h * math.sqrt((i1 - i0 - 1) ** 2 + (j1 - j0 - 1) ** 2 + (k1 - k0 - 1) ** 2)
                _, grad, dbar, n_cand = _block_terms(field, tree, x, centre, rho, t_cut)
                k_max = max(k_max, n_cand)
                pairs += n_cand * x.shape[0]
                shape = (i1 - i0, j1 - j0, k1 - k0)
                values[i0:i1, j0:j1, k0:k1, :3] = (-grad).reshape(shape + (3,))
                if not uniform:
                    values[i0:i1, j0:j1, k0:k1, 3] = dbar.reshape(shape)
            done += (i1 - i0) * (j1 - j0) * nz
            if progress is not None:
                progress(done, total)
    stats = BakeStats(time.perf_counter() - t0, total, field.n_points, k_max, values.nbytes, pairs)
    prov = field.provenance
    demo_names = demo_names or tuple(prov.get("demo_names", ()))
    demo_checksums = demo_checksums or tuple(prov.get("demo_checksums", ()))
    params = params if params is not None else dict(prov.get("params", {}))
    return BakedField(
        grid,
        values,
        float(field.damping[0]) if uniform else float("nan"),
        field.max_force_n,
        field=field,
        truncation_ratio=truncation_ratio,
        demo_names=demo_names,
        demo_checksums=demo_checksums,
        params=params,
        stats=stats,
    )
