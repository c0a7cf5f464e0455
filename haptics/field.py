"""The potential field learned from expert demonstrations (paper section 3.1, eqs. 19-25).

Notation of ``shared/reference/paper-notes.md``; positions in metres, forces in newtons.
For N demonstration points ``p_n`` (eq. 19, the columns of xi_d) with stiffness ``S_n``
(N/m), influence radius ``sigma_n`` (m), offset ``phi0_n`` (J) and dissipative gain
``D_n`` (N s/m), at a workspace point ``x``::

    r_n     = x - p_n,  d_n = r_n . r_n
    phi_n   = phi0_n + S_n d_n / 2                      (eq. 20)
    w_n     = exp(-d_n / (2 sigma_n^2))                 (eq. 21)
    Phi     = sum w_n phi_n / sum w_n                   (eq. 22)
    psi_n   = D_n v                                     (eq. 23)
    Psi     = sum w_n psi_n / sum w_n = Dbar(x) v       (eq. 24)
    F       = -grad Phi - Psi                           (eq. 25)

Numerics. Far from every point the raw weights of eq. 21 underflow to 0 and a naive
eq. 22 becomes 0/0. Only the *normalised* weights ``w_n / sum w_m`` enter eqs. 22-24,
so they are computed from the log-weights ``a_n = -d_n / (2 sigma_n^2)`` shifted by
their maximum (the log-sum-exp trick): ``w~_n = exp(a_n - max a)``. This is exact
algebra (the shift cancels in the ratio), the largest shifted weight is 1, so the sum
is in [1, N] and never 0; far away the normalised weights tend to the nearest
point's (for equal sigmas), as they should.

Analytic gradient (differentiate eq. 22 with ``grad a_n = -r_n / sigma_n^2``)::

    grad Phi = sum_n wbar_n [ S_n r_n + (phi_n - Phi) grad a_n ]
             = sum_n wbar_n [ S_n - (phi_n - Phi) / sigma_n^2 ] r_n

with the normalised weights ``wbar_n``.

Bounded output. The device can only render ``max_force_n`` (8 N for the Novint Falcon),
and far from the path eq. 25 grows like a spring. :func:`saturate` maps the raw force
``F`` to ``F / (1 + (|F|/Fmax)^4)^(1/4)``: analytic (``|F|^4`` is a polynomial of F),
monotone in ``|F|``, 1-Lipschitz, within 1.5 % of ``F`` for ``|F| <= Fmax/2`` and
below ``Fmax`` for every finite F (at most ``Fmax`` once rounded). :meth:`PotentialField.force` returns the
saturated force; :meth:`PotentialField.raw_force` is eq. 25 itself.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from .demos import Demonstration
    from .profile import FieldGeometry, SceneLike, StiffnessProfile

FloatArray = npt.NDArray[np.float64]

#: Maximum force of the Novint Falcon, N (falcon-protocol.md); the default bound.
FALCON_MAX_FORCE_N: float = 8.0

#: Default re-sampling spacing of the demonstrations, m (section 3.1).
DEFAULT_SPACING_M: float = 0.5e-3
#: Default influence radius sigma_n (eq. 21), m: three spacings, so the kernel sum along a
#: path is smooth (its ripple is ~exp(-2 pi^2 (sigma/spacing)^2), negligible).
DEFAULT_SIGMA_M: float = 1.5e-3

#: Work arrays are chunked to at most this many (query x point) pairs.
_CHUNK_PAIRS = 1 << 20


class FieldInputError(ValueError):
    """A field parameter or a query is invalid (the message says which and why)."""


def _per_point(value: npt.ArrayLike, n: int, name: str, positive: bool, nonnegative: bool) -> FloatArray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    elif arr.shape != (n,):
        raise FieldInputError(f"{name} must be a scalar or have one value per point ({n}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FieldInputError(f"{name} must be finite (found NaN or inf)")
    if positive and np.any(arr <= 0.0):
        raise FieldInputError(f"{name} must be > 0 (smallest value {arr.min()!r})")
    if nonnegative and np.any(arr < 0.0):
        raise FieldInputError(f"{name} must be >= 0 (smallest value {arr.min()!r})")
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


def as_query_points(x: npt.ArrayLike, name: str = "x") -> tuple[FloatArray, bool]:
    """``x`` as a finite (M, 3) float array and whether it was a single (3,) point."""
    arr = np.asarray(x, dtype=float)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise FieldInputError(f"{name} must have shape (3,) or (M, 3), got {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        raise FieldInputError(f"{name} must be finite (found NaN or inf)")
    return arr, single


def saturate(force: npt.ArrayLike, max_force_n: float = FALCON_MAX_FORCE_N) -> FloatArray:
    """Smoothly bound forces: ``F / (1 + (|F|/Fmax)^4)^(1/4)`` for (3,) or (M, 3) input.

    The magnitude is below ``max_force_n`` (at most equal once rounded) and tends to it as ``|F|``
    grows; the direction is kept. Non-finite input raises :class:`FieldInputError`.
    """
    if not (math.isfinite(max_force_n) and max_force_n > 0.0):
        raise FieldInputError(f"max_force_n must be finite and > 0, got {max_force_n!r}")
    f = np.asarray(force, dtype=float)
    if f.shape[-1:] != (3,) or f.ndim not in (1, 2):
        raise FieldInputError(f"force must have shape (3,) or (M, 3), got {f.shape}")
    if not np.all(np.isfinite(f)):
        raise FieldInputError("force must be finite (found NaN or inf)")
    mag = np.sqrt(np.sum(f * f, axis=-1, keepdims=True))
    t = mag / max_force_n
    # For t > 1e18, t^4 would overflow; there the result is Fmax * unit direction.
    big = t > 1e18
    t_safe = np.where(big, 1.0, t)
    factor = np.where(big, max_force_n / np.where(big, mag, 1.0), (1.0 + (t_safe * t_safe) ** 2) ** -0.25)
    out: FloatArray = f * factor
    return out


def saturate_scalar(fx: float, fy: float, fz: float, max_force_n: float) -> tuple[float, float, float]:
    """:func:`saturate` for one force given as three floats (the real-time path)."""
    m2 = fx * fx + fy * fy + fz * fz
    t2 = m2 / (max_force_n * max_force_n)
    if t2 > 1e36:
        k = max_force_n / math.sqrt(m2)
    else:
        k = (1.0 + t2 * t2) ** -0.25
    return fx * k, fy * k, fz * k


def kernel_terms(
    x: FloatArray,
    points: FloatArray,
    stiffness: FloatArray,
    inv_sigma2: FloatArray,
    phi0: FloatArray,
    damping: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Eqs. 20-24 at query points ``x`` (M, 3) over the points ``points`` (K, 3) with their
    per-point parameters (K,): the shared core of exact evaluation and baking.

    Returns ``(Phi (M,), grad Phi (M, 3), Dbar (M,))`` with ``Psi = Dbar * v`` (eq. 24).
    The log-weights are shifted by their row maximum (see the module docstring), so the
    normalising sum is >= 1 and never underflows.
    """
    rx = x[:, 0:1] - points[None, :, 0]
    ry = x[:, 1:2] - points[None, :, 1]
    rz = x[:, 2:3] - points[None, :, 2]
    d2 = rx * rx
    d2 += ry * ry
    d2 += rz * rz
    w = d2 * (-0.5 * inv_sigma2)
    w -= w.max(axis=1, keepdims=True)
    np.exp(w, out=w)
    inv_sum = 1.0 / w.sum(axis=1)
    phi = d2
    phi *= 0.5 * stiffness
    phi += phi0
    big_phi = np.einsum("mk,mk->m", w, phi) * inv_sum
    # coef_n = wbar_n (S_n - (phi_n - Phi) / sigma_n^2)
    phi -= big_phi[:, None]
    phi *= inv_sigma2
    np.subtract(stiffness, phi, out=phi)
    phi *= w
    coef = phi
    grad = np.empty((x.shape[0], 3))
    grad[:, 0] = np.einsum("mk,mk->m", coef, rx)
    grad[:, 1] = np.einsum("mk,mk->m", coef, ry)
    grad[:, 2] = np.einsum("mk,mk->m", coef, rz)
    grad *= inv_sum[:, None]
    dbar = (w @ damping) * inv_sum
    return big_phi, grad, dbar


class PotentialField:
    """The demonstration potential field of eqs. 20-25, evaluated exactly over all N points.

    ``points``: (N, 3) demonstration points xi_d (eq. 19), metres. ``stiffness`` S_n (N/m,
    >= 0), ``sigma`` sigma_n (m, > 0), ``phi0`` phi0_n (J), ``damping`` D_n (N s/m, >= 0):
    each a scalar or one value per point. ``max_force_n`` bounds :meth:`force`.
    Invalid input raises :class:`FieldInputError` (a ``ValueError``).
    """

    def __init__(
        self,
        points: npt.ArrayLike,
        stiffness: npt.ArrayLike,
        sigma: npt.ArrayLike,
        phi0: npt.ArrayLike = 0.0,
        damping: npt.ArrayLike = 0.0,
        *,
        max_force_n: float = FALCON_MAX_FORCE_N,
    ) -> None:
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise FieldInputError(f"points must have shape (N, 3), got {pts.shape}")
        if pts.shape[0] == 0:
            raise FieldInputError("points is empty: a field needs at least one demonstration point")
        if not np.all(np.isfinite(pts)):
            raise FieldInputError("points must be finite (found NaN or inf)")
        n = pts.shape[0]
        self.points = pts.copy()
        self.points.setflags(write=False)
        self.stiffness = _per_point(stiffness, n, "stiffness", positive=False, nonnegative=True)
        self.sigma = _per_point(sigma, n, "sigma", positive=True, nonnegative=True)
        self.phi0 = _per_point(phi0, n, "phi0", positive=False, nonnegative=False)
        self.damping = _per_point(damping, n, "damping", positive=False, nonnegative=True)
        if not (isinstance(max_force_n, (int, float)) and math.isfinite(max_force_n) and max_force_n > 0):
            raise FieldInputError(f"max_force_n must be a finite number > 0, got {max_force_n!r}")
        self.max_force_n = float(max_force_n)
        #: 1 / sigma_n^2 per point (read-only), the factor of the log-weights of eq. 21.
        self.inv_sigma2 = 1.0 / (self.sigma * self.sigma)
        self.inv_sigma2.setflags(write=False)
        #: Where the field came from (demonstration names and checksums, build parameters);
        #: filled by :meth:`from_demonstrations`, recorded in baked field files.
        self.provenance: dict[str, Any] = {}

    @classmethod
    def from_demonstrations(
        cls,
        demos: Iterable[Demonstration | npt.ArrayLike],
        scene: FieldGeometry | SceneLike,
        *,
        spacing_m: float = DEFAULT_SPACING_M,
        sigma_m: float = DEFAULT_SIGMA_M,
        profile: StiffnessProfile | None = None,
        max_force_n: float = FALCON_MAX_FORCE_N,
    ) -> PotentialField:
        """The field of the paper's section 3 from recorded demonstrations.

        ``demos``: :class:`haptics.demos.Demonstration` objects (tip paths by forward
        kinematics) or (M, 3) tip paths. Each path is re-sampled every ``spacing_m`` along
        its arc length and all points are stacked (eq. 19); ``S_n`` and ``phi0_n`` follow
        the stiffness profile (:mod:`haptics.profile`) from ``scene``, a
        :class:`haptics.profile.FieldGeometry` or a ``twin.scene.Scene`` (adapted by
        :func:`haptics.profile.geometry_from_scene`); ``sigma_n = sigma_m``; ``D_n`` is the
        profile's damping.
        """
        import hashlib
        from dataclasses import asdict

        from .demos import Demonstration, resample_path, tip_path
        from .profile import FieldGeometry, StiffnessProfile, geometry_from_scene, point_parameters

        profile = profile if profile is not None else StiffnessProfile()
        if not isinstance(profile, StiffnessProfile):
            raise FieldInputError("profile must be a haptics.profile.StiffnessProfile")
        geometry = scene if isinstance(scene, FieldGeometry) else geometry_from_scene(scene)
        demos = list(demos)
        if not demos:
            raise FieldInputError("no demonstrations: a field needs at least one")
        pts, stiff, phi0, names, sums = [], [], [], [], []
        for k, demo in enumerate(demos):
            if isinstance(demo, Demonstration):
                path, name, checksum = tip_path(demo), demo.name, demo.checksum
            else:
                path = np.asarray(demo, dtype=float)
                name = f"path{k}"
                checksum = hashlib.sha256(np.ascontiguousarray(path, dtype="<f8").tobytes()).hexdigest()
            try:
                res = resample_path(path, spacing_m)
                s_n, p0_n = point_parameters(res, geometry, profile, name=name)
            except ValueError as exc:
                raise FieldInputError(f"demonstration {name!r}: {exc}") from None
            pts.append(res)
            stiff.append(s_n)
            phi0.append(p0_n)
            names.append(name)
            sums.append(checksum)
        field = cls(
            np.vstack(pts),
            np.concatenate(stiff),
            sigma_m,
            np.concatenate(phi0),
            profile.damping_n_s_per_m,
            max_force_n=max_force_n,
        )
        field.provenance = {
            "demo_names": tuple(names),
            "demo_checksums": tuple(sums),
            "params": {
                "spacing_m": float(spacing_m),
                "sigma_m": float(sigma_m),
                "profile": asdict(profile),
                "max_force_n": float(max_force_n),
                "geometry_key": geometry.key,
            },
        }
        return field

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def __repr__(self) -> str:
        return (
            f"PotentialField(n_points={self.n_points}, sigma=[{self.sigma.min():.3g}, "
            f"{self.sigma.max():.3g}] m, max_force_n={self.max_force_n})"
        )

    # -- exact evaluation ---------------------------------------------------------------
    def _evaluate(self, x: npt.ArrayLike) -> tuple[FloatArray, bool, FloatArray, FloatArray, FloatArray]:
        xs, single = as_query_points(x)
        m = xs.shape[0]
        n = self.n_points
        phi = np.empty(m)
        grad = np.empty((m, 3))
        dbar = np.empty(m)
        step = max(1, _CHUNK_PAIRS // n)
        for lo in range(0, m, step):
            hi = min(m, lo + step)
            phi[lo:hi], grad[lo:hi], dbar[lo:hi] = kernel_terms(
                xs[lo:hi], self.points, self.stiffness, self.inv_sigma2, self.phi0, self.damping
            )
        return xs, single, phi, grad, dbar

    def potential(self, x: npt.ArrayLike) -> float | FloatArray:
        """Phi(x), eq. 22 (J): a float for a (3,) point, an (M,) array for (M, 3)."""
        _, single, phi, _, _ = self._evaluate(x)
        return float(phi[0]) if single else phi

    def gradient(self, x: npt.ArrayLike) -> FloatArray:
        """grad Phi(x) (N), analytic (module docstring): (3,) or (M, 3)."""
        _, single, _, grad, _ = self._evaluate(x)
        return grad[0] if single else grad

    def damping_coefficient(self, x: npt.ArrayLike) -> float | FloatArray:
        """Dbar(x) = sum w_n D_n / sum w_n (N s/m), so that Psi = Dbar v (eq. 24)."""
        _, single, _, _, dbar = self._evaluate(x)
        return float(dbar[0]) if single else dbar

    def raw_force(self, x: npt.ArrayLike, v: npt.ArrayLike | None = None) -> FloatArray:
        """Eq. 25 unbounded: F = -grad Phi(x) - Psi(x, v); ``v`` (m/s) like ``x`` or None (= 0)."""
        xs, single, _, grad, dbar = self._evaluate(x)
        f = -grad
        if v is not None:
            vs, v_single = as_query_points(v, "v")
            if vs.shape != xs.shape:
                raise FieldInputError(f"v must have the same shape as x, got {np.shape(v)} vs {np.shape(x)}")
            f = f - dbar[:, None] * vs
        return f[0] if single else f

    def force(self, x: npt.ArrayLike, v: npt.ArrayLike | None = None) -> FloatArray:
        """Eq. 25 bounded by :func:`saturate` to ``max_force_n``: (3,) or (M, 3), newtons."""
        return saturate(self.raw_force(x, v), self.max_force_n)
