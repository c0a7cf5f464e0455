"""The safety gate's results and configuration: reason codes, :class:`Verdict`, :class:`LimitResult`,
:class:`GateConfig` and the gate's exceptions."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

CODES = (
    "JOINT_LIMIT",
    "JOINT_SPEED",
    "COLLISION_TABLE",
    "COLLISION_SELF",
    "COLLISION_NOGO",  # reported as COLLISION_NOGO:<name>
    "COLLISION_PHANTOM",
    "COLLISION_PORT",
    "TOOL_OUTSIDE_PORT",
    "RCM_DRIFT",
    "SURFACE_ANGLE",
    "TIP_OUTSIDE_ALLOWED",
    "BAD_INPUT",
    "INTERNAL_ERROR",
)


@dataclass(frozen=True)
class Reason:
    """Why a command was rejected: a stable ``code`` for programs and a sentence for people."""

    code: str
    text: str


@dataclass(frozen=True)
class Verdict:
    """The gate's decision on one step. ``ok`` is True only if every check passed.

    ``min_clearance_m``: shaft-to-no-go clearance (see the package docstring; capped at the
    gate's ``clearance_horizon_m``, NaN if the check did not get that far);
    ``surface_angle_deg``: the smallest tool-to-kidney-surface angle where the shaft enters
    the kidney (None if it does not cross the kidney surface); ``check_time_s``: the
    check's own duration; ``samples_checked``: sub-samples of the step examined."""

    ok: bool
    reasons: tuple[Reason, ...]
    min_clearance_m: float
    surface_angle_deg: float | None
    check_time_s: float
    samples_checked: int

    @property
    def codes(self) -> tuple[str, ...]:
        return tuple(r.code for r in self.reasons)


@dataclass(frozen=True)
class LimitResult:
    """``SafetyGate.limit``: the farthest safe point along a step and the full step's verdict.

    ``q_safe`` is where the live loop may go (``q_from`` itself, fraction 0, when no part of
    the step is safe; None only when ``q_from`` is not a valid configuration). ``fraction``
    is the part of the step it covers; ``verdict`` judges the full step, ``safe_verdict``
    the step ``q_from -> q_safe`` (always ok when fraction > 0)."""

    q_safe: np.ndarray | None
    fraction: float
    verdict: Verdict
    safe_verdict: Verdict | None


class ConfigurationCheck(NamedTuple):
    """The checks of one configuration (one sub-sample of a step): every problem found,
    the shaft's clearance to the no-go structures (capped at the horizon), and the smallest
    angle at which the shaft enters the kidney surface (None if it does not cross it)."""

    reasons: list[Reason]
    clearance_m: float
    kidney_angle_deg: float | None


@dataclass(frozen=True)
class GateConfig:
    """Tunable limits of the gate (SI units)."""

    period_s: float = 1e-3
    surface_angle_min_deg: float = 20.0
    rcm_tolerance_m: float = 1e-3
    link_margin_m: float = 2e-3
    self_margin_m: float = 2e-3
    nogo_margin_m: float = 1e-3
    clearance_horizon_m: float = 10e-3
    #: Thinnest structure the shaft is checked against; None = estimate from the meshes.
    min_structure_thickness_m: float | None = None
    #: A step needing more sub-samples than this is rejected (JOINT_SPEED): send shorter steps.
    max_substeps: int = 4096

    def __post_init__(self) -> None:
        for name in ("period_s", "rcm_tolerance_m", "clearance_horizon_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise GateConfigError(f"GateConfig.{name} must be a positive finite number, got {v!r}")
        for name in ("link_margin_m", "self_margin_m", "nogo_margin_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise GateConfigError(f"GateConfig.{name} must be a finite number >= 0, got {v!r}")
        a = self.surface_angle_min_deg
        if not (isinstance(a, (int, float)) and 0.0 <= a <= 90.0):
            raise GateConfigError(f"GateConfig.surface_angle_min_deg must be within [0, 90] degrees, got {a!r}")
        t = self.min_structure_thickness_m
        if t is not None and not (math.isfinite(t) and t > 0):
            raise GateConfigError(f"GateConfig.min_structure_thickness_m must be positive or None, got {t!r}")
        if not (isinstance(self.max_substeps, int) and self.max_substeps >= 1):
            raise GateConfigError(f"GateConfig.max_substeps must be a positive int, got {self.max_substeps!r}")


class GateConfigError(ValueError):
    """The gate cannot be built with this configuration or scene."""


class BadInput(ValueError):
    """The command handed to the gate is malformed (the gate turns it into a BAD_INPUT verdict)."""
