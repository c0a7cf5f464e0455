"""Fixtures shared by the unit tests."""

from __future__ import annotations

import numpy as np
import pytest

from ik import DEFAULT_LIMITS, Meca500, RcmSolver


@pytest.fixture(scope="session")
def robot() -> Meca500:
    return Meca500()


@pytest.fixture
def solver(robot) -> RcmSolver:
    return RcmSolver(robot, DEFAULT_LIMITS)


def random_q_in_limits(rng: np.random.Generator, limits=DEFAULT_LIMITS, margin_fraction: float = 0.0) -> np.ndarray:
    lo, hi = limits.lower_array, limits.upper_array
    m = margin_fraction * (hi - lo)
    return rng.uniform(lo + m, hi - m)


@pytest.fixture(scope="session")
def default_scene():
    """The committed scene (assets/scene.toml), loaded once; treat it as read-only."""
    from twin.scene import load_scene

    return load_scene()


@pytest.fixture(scope="session")
def safety_gate(default_scene):
    """A twin.gate.SafetyGate on the default scene with the default config (built once)."""
    from twin.gate import SafetyGate

    return SafetyGate(default_scene)


@pytest.fixture(scope="module")
def world(default_scene):
    """A twin.world.TwinWorld (pybullet, headless) on the default scene, one per test module (it starts at
    scene.home_q; tests move it, so a module's tests share its state)."""
    from twin.world import TwinWorld

    with TwinWorld(default_scene) as w:
        yield w
