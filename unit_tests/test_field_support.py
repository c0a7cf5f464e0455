"""Shared builders for the haptic-field tests (no tests here).

A synthetic scene: the port at the origin with its axis along -z (into the body), the
kidney a sphere of radius 20 mm centred 45 mm below the port; a straight demonstration
along the axis from 60 mm above the port to 60 mm below it.
"""

from __future__ import annotations

import numpy as np

from haptics.field import PotentialField
from haptics.profile import FieldGeometry, StiffnessProfile

KIDNEY_CENTRE = np.array([0.0, 0.0, -0.045])
KIDNEY_RADIUS_M = 0.020
PROFILE = StiffnessProfile()


def sphere_kidney(points) -> np.ndarray:
    return np.linalg.norm(np.atleast_2d(points) - KIDNEY_CENTRE, axis=1) < KIDNEY_RADIUS_M


GEOMETRY = FieldGeometry((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), sphere_kidney, key="synthetic")


def straight_path(top_m: float = 0.060, bottom_m: float = -0.060, n: int = 241) -> np.ndarray:
    z = np.linspace(top_m, bottom_m, n)
    return np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)


def line_field(**kw) -> PotentialField:
    return PotentialField.from_demonstrations([straight_path()], GEOMETRY, **kw)


def baked_vertical_field(stiffness_n_per_m: float = 600.0, x_m: float = 0.18):
    """A small baked field (with a content hash) pulling toward a vertical expert path at (x_m, 0)
    through the default Falcon workspace: for the tests of the haptics rendered beside the Falcon."""
    from haptics import GridSpec, bake_field

    s = np.linspace(0.0, 0.08, 161)
    pts = np.stack([np.full_like(s, x_m), np.zeros_like(s), 0.20 - s], axis=1)
    field = PotentialField(pts, stiffness_n_per_m, 1.5e-3, -0.15 * s, 2.0)
    field.provenance = {
        "demo_checksums": ("vertical", f"{x_m:.4f}"),
        "params": {"sigma_m": 1.5e-3, "profile": {"port_n_per_m": stiffness_n_per_m}},
    }
    return bake_field(field, GridSpec.covering((0.15, -0.03, 0.10), (0.21, 0.03, 0.22), 0.002))


def random_field(
    rng: np.random.Generator, n: int, spread_m: float = 0.01, per_point: bool = True, **kw
) -> PotentialField:
    pts = rng.normal(size=(n, 3)) * spread_m
    if per_point:
        return PotentialField(
            pts,
            rng.uniform(50, 800, n),
            rng.uniform(1e-3, 4e-3, n),
            rng.normal(size=n) * 1e-3,
            rng.uniform(0, 5, n),
            **kw,
        )
    return PotentialField(pts, 400.0, 2e-3, 0.0, 1.0, **kw)


def naive_terms(field: PotentialField, x: np.ndarray):
    """Eqs. 20-24 written out literally (raw exponentials, no shift): (Phi, Dbar)."""
    d2 = np.sum((x - field.points) ** 2, axis=1)
    w = np.exp(-d2 / (2 * field.sigma**2))
    phi = field.phi0 + 0.5 * field.stiffness * d2
    return np.sum(w * phi) / np.sum(w), np.sum(w * field.damping) / np.sum(w)
