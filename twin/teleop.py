"""Teleoperation logic: the procedure's phases and the tip-to-joints step (paper section 4.4).

Pure logic on numpy arrays (no I/O, no pybullet): the rehearsal loop and the
live loop both call :meth:`Teleop.step` with the operator's tip target and
the latest button edges, then pass the requested joints to the safety gate.

Phases:

1. ``FREE``: the tool is outside the body and kept vertical; the tip follows
   the operator (``RcmSolver.solve_free``).
2. The operator places the tip in the sheath and presses the entry button:
   if the tip is within ``engage_radius_m`` of the port, the tip position is
   recorded as the entry point (the remote centre of motion).
3. ``RCM``: the shaft is kept through the entry point while the tip follows
   the operator (``RcmSolver.solve``). Pressing the button again with the tip
   back at or above the entry releases the RCM.

A target the IK cannot reach does not produce a request: the step reports
``ik_converged=False`` and the loop holds the arm where it is.

Two limits keep the arm where the IK behaves (not in the paper; measured on the mock
Falcon's circle, the arm stretched and stuck there, or asked for joint steps of 20 rad/s):

- **Reach**: the elbow stays ``elbow_margin_rad`` (default :data:`ELBOW_MARGIN_RAD`) from the
  stretched arm (``ik.kinematics.WRIST_REACH_MAX_M``). In the FREE phase the target's step is
  projected so that the wrist centre does not leave that reach: a hand beyond it slides the tool
  along the edge (event ``REACH_LIMIT``), and it follows again as soon as the hand comes back.
  In the RCM phase a step that would take the wrist past it is held (``REACH_LIMIT``).
- **Joint speed**: a step whose joints would move faster than ``joint_speed_fraction`` (default
  :data:`JOINT_SPEED_FRACTION`) of ``ik.params.JOINT_SPEED_LIMITS_RAD_S`` is solved again for a
  shorter tip step (near the stretch, where the tip's radial motion costs the elbow most); if that
  is still too fast (the constraint's own correction, e.g. a measured pose a little off the
  vertical after a re-base) the step is taken in part, in joint space, at that fraction
  (``SPEED_LIMIT``), as the step policy takes the safe part of a step the gate refuses.

The operator's target is shaped before the IK, as a sheath shapes a real
tool (:meth:`Teleop.shape_target`): the tip moves at most ``max_tip_speed_m_s``
per tick, and in the RCM phase the tip's motion across the shaft is limited
to ``max_pivot_rate_rad_s`` times the insertion depth. At the entry (zero
depth) the tool can only be pushed in along its axis; the deeper it is, the
faster it may pivot. Without this, a tiny sideways motion at the entry would
ask the arm to swing the whole tool at once (the RCM problem is degenerate
when the tip is at the entry point). With a :class:`Bore` (both loops pass the
scene's port), a target that would tilt the shaft into the collar's wall is
brought back toward the port axis first (its offset across the axis shortened,
at the same depth along it), so the tool slides along the bore instead of the
gate refusing the step
(``COLLISION_PORT``; the bore is conservative against the gate's exact check).

**Follow mode, clutch and scale** (:class:`FollowMode`, driven through
:meth:`Teleop.operate`, which both loops call). The operating states are named
after the CRTK operating states, so that a dVRK user recognises them:

==============  =============  ==================================================
FollowState     CRTK state     what the arm does
==============  =============  ==================================================
``DISABLED``    DISABLED       nothing: no teleoperation motion (the loop may home)
``ALIGNING``    ENABLED        waits for a still grip (CATCH_UP: moves the tip to it)
``FOLLOWING``   ENABLED        the tip follows the grip, relative, scaled
``CLUTCHED``    PAUSED         holds; the trainee repositions the grip
``FAULT``       FAULT          nothing until :meth:`FollowMode.reset`
==============  =============  ==================================================

Transitions (:class:`Transition`): ``ENABLE`` (DISABLED -> ALIGNING), ``GRIP_STILL``
(ALIGNING -> FOLLOWING once the grip has moved less than ``still_m`` for ``still_s``
and, in ``AlignMode.CATCH_UP``, the tip is within ``align_radius_m`` of the grip's
expected pose), ``CLUTCH_PRESS`` (ALIGNING or FOLLOWING -> CLUTCHED),
``CLUTCH_RELEASE`` (CLUTCHED -> FOLLOWING, re-anchored), ``FAULT`` (any -> FAULT),
``DISABLE`` (any but FAULT -> DISABLED) and ``RESET`` (FAULT -> DISABLED).

Relative mapping: on entering FOLLOWING the grip position ``g0`` and the tip ``t0``
(the tip of the commanded joints) are recorded; from then on the tip target is
``t0 + scale * (grip - g0)``. The first target after a hand-over or a clutch release
is therefore the tip itself: no jump. The scale (``SCALE_MIN`` 0.1 to ``SCALE_MAX``
2, default 1) can be changed only while CLUTCHED or DISABLED
(:class:`ScaleChangeRefused` otherwise). While CLUTCHED the haptic field is off and
the grip feels only a gentle pull toward where the clutch was pressed
(:func:`clutch_hold_force`).

``AlignMode.CATCH_UP`` (the default): in ALIGNING the tip is brought, under the same
shaping and speed cap as any target, to the grip's *expected pose* (the grip itself
before the first engagement, where the Falcon driver's workspace mapping puts it;
afterwards the last mapping, kept across a disable), so a session whose grip starts
away from the tip (a scripted mock, a trainee who let go) still hands over where
the grip is. ``AlignMode.HOLD``: the arm holds in ALIGNING and FOLLOWING starts once
the grip is still, wherever it is (no catch-up at all).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np
import numpy.typing as npt

from ik import RcmSolver
from ik.kinematics import SHOULDER_M, wrist_centre, wrist_reach_limit_m, wrist_reach_m
from ik.params import JOINT_SPEED_LIMITS_RAD_S

#: The teleoperation keeps joint 3 this far from the stretched arm (rad; 10 degrees, beyond the mock
#: Falcon's circle). Near it the elbow is slow to move the tip radially: at the margin 0.05 m/s (the
#: default cap) would need 4.4 rad/s, so :data:`JOINT_SPEED_FRACTION` slows the tip to 18 mm/s there.
ELBOW_MARGIN_RAD: float = math.radians(10.0)
#: A teleoperation step moves each joint at most this fraction of its speed limit.
JOINT_SPEED_FRACTION: float = 0.5
#: The reach the RCM phase may exceed before a step is held (m): the FK's rounding and the roll's share.
REACH_TOLERANCE_M: float = 1e-4
#: The wall the grip feels where the mapping asks for a tip beyond the reach (FREE phase): a spring of
#: this stiffness on the excess (N/m; soft, because it is rendered through the twin, a few milliseconds
#: late) and at most this force (N).
REACH_WALL_STIFFNESS_N_M: float = 100.0
REACH_WALL_MAX_N: float = 2.0
_NO_WALL: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Bore:
    """The port's sheath bore as the RCM phase's target shaping sees it (SI units, base frame): the
    collar stands ``collar_length_m`` out of the skin around ``center_m`` (``axis`` into the body);
    only its bore of ``radius_m`` is free (the gate's ``COLLISION_PORT``). A shaft of
    ``tool_radius_m`` through a pivot is :meth:`clear` if, on both faces of the collar, its centre
    line's distance from the axis plus its half-width across the axis (``r / cos(tilt)``) stays
    ``margin_m`` inside the bore: exact for a pivot on the axis, conservative off it."""

    center_m: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius_m: float
    collar_length_m: float
    tool_radius_m: float
    margin_m: float = 1e-4

    @classmethod
    def of_port(cls, port, tool_diameter_m: float) -> Bore:
        """From the scene's ``Port`` (``center_m``, ``axis``, ``radius_m``, ``length_m``) and tool."""
        a = np.asarray(port.axis, dtype=float)
        a = a / float(np.linalg.norm(a))
        c = np.asarray(port.center_m, dtype=float)
        return cls(
            (float(c[0]), float(c[1]), float(c[2])),
            (float(a[0]), float(a[1]), float(a[2])),
            float(port.radius_m),
            float(port.length_m),
            0.5 * float(tool_diameter_m),
        )

    def clear(self, pivot_m: Sequence[float], direction: Sequence[float]) -> bool:
        """The shaft through ``pivot_m`` along the unit ``direction`` (toward the tip) clears the collar."""
        c, n = self.center_m, self.axis
        k = direction[0] * n[0] + direction[1] * n[1] + direction[2] * n[2]  # cos(tilt)
        if k <= 1e-9:
            return False  # level with the skin or pointing out of the body: not through the bore
        v = [pivot_m[i] - c[i] for i in range(3)]
        alpha = v[0] * n[0] + v[1] * n[1] + v[2] * n[2]
        half_width = self.tool_radius_m / k
        for face in (-self.collar_length_m, 0.0):  # the collar's two faces, along the axis into the body
            t = (face - alpha) / k
            p = [v[i] + t * direction[i] for i in range(3)]
            pa = p[0] * n[0] + p[1] * n[1] + p[2] * n[2]
            off = math.sqrt(max(0.0, p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - pa * pa))
            if off + half_width > self.radius_m - self.margin_m:
                return False
        return True

    def within(self, pivot_m: np.ndarray, target_m: np.ndarray) -> np.ndarray:
        """``target_m`` with its offset across the port axis (seen from ``pivot_m``) shortened, at the
        same depth along the axis and the same azimuth, as far as needed for the shaft to :meth:`clear`
        the collar (bisection): the tool stays at the steepest tilt the bore allows at the depth the
        trainee asks for, as a sheath holds it. Unchanged if it clears, if not even the axis does, or
        if the target is not in the body (at or above the pivot along the axis: pulling the tool out
        is never turned into pushing it in)."""
        d = target_m - pivot_m
        n = np.array(self.axis)
        axial = float(np.dot(d, n))
        if axial <= 0.0 or _norm3(d) <= 0.0:
            return target_m
        pivot = pivot_m.tolist()
        if self.clear(pivot, (d / _norm3(d)).tolist()) or not self.clear(pivot, self.axis):
            return target_m
        across = d - axial * n
        lo, hi = 0.0, 1.0  # the share of the offset across the axis kept: clear at lo, not at hi
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            v = axial * n + mid * across
            if self.clear(pivot, (v / _norm3(v)).tolist()):
                lo = mid
            else:
                hi = mid
        return pivot_m + axial * n + lo * across


def _xyz(v: Sequence[float] | np.ndarray) -> Sequence[float]:
    """Three floats to index (an array's as a list: indexing an array costs more than the arithmetic)."""
    return v.tolist() if type(v) is np.ndarray else v  # type: ignore[return-value]


def reach_wall_force(
    expected_tip_m: Sequence[float] | np.ndarray,
    tip_m: Sequence[float] | np.ndarray,
    wrist_m: Sequence[float] | np.ndarray,
    reach_limit_m: float,
    stiffness_n_m: float,
    max_n: float,
) -> tuple[float, float, float]:
    """The force on the grip (N, workspace frame) where the follow mode's ``expected_tip_m`` lies beyond
    the arm's reach in the FREE phase: the wrist for that tip (``wrist_m`` moved with the tip, as the
    vertical tool does) farther than ``reach_limit_m`` from the shoulder is pushed back toward it by
    ``stiffness_n_m`` times the excess, at most ``max_n``. Zero within the reach."""
    # scalar arithmetic: the loop calls this every tick of the free phase
    e, t, w = _xyz(expected_tip_m), _xyz(tip_m), _xyz(wrist_m)
    sx, sy, sz = SHOULDER_M
    x, y, z = w[0] + e[0] - t[0] - sx, w[1] + e[1] - t[1] - sy, w[2] + e[2] - t[2] - sz
    r = math.sqrt(x * x + y * y + z * z)
    excess = r - float(reach_limit_m)
    if not (excess > 0.0 and math.isfinite(r)):
        return _NO_WALL
    k = -min(float(stiffness_n_m) * excess, float(max_n)) / r
    return (k * x, k * y, k * z)


class Phase(Enum):
    FREE = "free"
    RCM = "rcm"


#: the motion scale's allowed range (tip metres per grip metre) and default
SCALE_MIN = 0.1
SCALE_MAX = 2.0
DEFAULT_SCALE = 1.0


class FollowState(Enum):
    """The follow mode's operating state (module docstring: the CRTK correspondence)."""

    DISABLED = "disabled"
    ALIGNING = "aligning"
    FOLLOWING = "following"
    CLUTCHED = "clutched"
    FAULT = "fault"

    @property
    def crtk(self) -> str:
        """The CRTK operating state this state corresponds to."""
        return _CRTK[self]


_CRTK = {
    FollowState.DISABLED: "DISABLED",
    FollowState.ALIGNING: "ENABLED",
    FollowState.FOLLOWING: "ENABLED",
    FollowState.CLUTCHED: "PAUSED",
    FollowState.FAULT: "FAULT",
}


class Transition(Enum):
    """The named transitions of :class:`FollowMode` (module docstring)."""

    ENABLE = "enable"
    GRIP_STILL = "grip_still"
    CLUTCH_PRESS = "clutch_press"
    CLUTCH_RELEASE = "clutch_release"
    FAULT = "fault"
    DISABLE = "disable"
    RESET = "reset"


class AlignMode(Enum):
    CATCH_UP = "catch_up"  # the tip is brought to the grip's expected pose, then FOLLOWING
    HOLD = "hold"  # the arm holds; FOLLOWING once the grip is still, wherever it is


class FollowError(ValueError):
    """Base of the follow mode's errors (each message says what was wrong)."""


class FollowConfigError(FollowError):
    """A follow-mode setting that cannot be used (named in the message)."""


class ScaleOutOfRange(FollowError):
    """A motion scale outside [SCALE_MIN, SCALE_MAX] or not a finite number."""


class ScaleChangeRefused(FollowError):
    """A scale change asked for while the arm follows the grip (only CLUTCHED or DISABLED allow it)."""

    def __init__(self, state: FollowState, scale: float):
        self.state = state
        super().__init__(
            f"the scale cannot change to {scale:g} while {state.name}: clutch (hold the clutch button) "
            "or disable the follow mode first"
        )


class TransitionRefused(FollowError):
    """A transition that the current state does not allow (e.g. ENABLE from FAULT before a RESET)."""


def _finite3(v: np.ndarray) -> bool:
    """All three components finite (without numpy's reductions, microseconds a call)."""
    x, y, z = v.tolist()
    return math.isfinite(x) and math.isfinite(y) and math.isfinite(z)


def _norm3(v: np.ndarray) -> float:
    """The length of a 3-vector (``np.linalg.norm`` costs microseconds a call; the loop makes several a tick)."""
    x, y, z = v.tolist()
    return math.sqrt(x * x + y * y + z * z)


def check_scale(scale: float) -> float:
    """``scale`` as a float if it is a finite number in [SCALE_MIN, SCALE_MAX]; else :class:`ScaleOutOfRange`."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale):
        raise ScaleOutOfRange(f"the motion scale must be a finite number, got {scale!r}")
    if not SCALE_MIN <= scale <= SCALE_MAX:
        raise ScaleOutOfRange(f"the motion scale must be in [{SCALE_MIN:g}, {SCALE_MAX:g}], got {scale:g}")
    return float(scale)


@dataclass(frozen=True)
class FollowConfig:
    """Settings of the follow mode (SI units)."""

    scale: float = DEFAULT_SCALE
    align_mode: AlignMode = AlignMode.CATCH_UP
    still_s: float = 0.1  # the grip must stay within still_m for this long to engage
    still_m: float = 5e-4
    align_radius_m: float = 2e-5  # CATCH_UP: the tip this close to the grip's expected pose (the mapping keeps it)
    hold_stiffness_n_m: float = 20.0  # CLUTCHED: the gentle pull toward the clutch point
    hold_max_n: float = 0.5

    def __post_init__(self) -> None:
        try:
            check_scale(self.scale)
        except ScaleOutOfRange as exc:
            raise FollowConfigError(str(exc)) from None
        if not isinstance(self.align_mode, AlignMode):
            raise FollowConfigError(f"align_mode must be an AlignMode, got {self.align_mode!r}")
        for name in ("still_s", "still_m", "align_radius_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 1.0):
                raise FollowConfigError(f"{name} must be positive, finite and <= 1, got {v!r}")
        for name in ("hold_stiffness_n_m", "hold_max_n"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 1000.0):
                raise FollowConfigError(f"{name} must be finite and in [0, 1000], got {v!r}")


def clutch_hold_force(
    grip_m: npt.ArrayLike, clutch_point_m: npt.ArrayLike, stiffness_n_m: float, max_n: float
) -> np.ndarray:
    """The force on the grip while clutched (N, the frame of the positions): a spring of
    ``stiffness_n_m`` toward the clutch point, its magnitude at most ``max_n``. The haptic
    field is off while clutched; this is all the trainee feels."""
    f = float(stiffness_n_m) * (np.asarray(clutch_point_m, dtype=float) - np.asarray(grip_m, dtype=float))
    n = float(np.linalg.norm(f))
    if not math.isfinite(n):
        return np.zeros(3)
    if n > max_n:
        f = f * (max_n / n) if n > 0 else f
    return f


@dataclass(frozen=True)
class FollowUpdate:
    """One tick of the follow mode: the state after it, the tip target (None: hold the arm) and
    the transition taken this tick, if any."""

    state: FollowState
    target_m: np.ndarray | None
    transition: Transition | None = None
    previous: FollowState | None = None  # the state before the transition (None: no transition)


class FollowMode:
    """The follow-mode state machine and the relative, scaled grip-to-tip mapping (module docstring).

    Pure: no clock of its own (``now_s`` is passed in), no I/O."""

    def __init__(self, config: FollowConfig = FollowConfig()):
        self.config = config
        self.state = FollowState.DISABLED
        self.scale = float(config.scale)
        self.anchor_grip_m: np.ndarray | None = None  # g0 (None until the first engagement)
        self.anchor_tip_m: np.ndarray | None = None  # t0
        self.clutch_point_m: np.ndarray | None = None  # the grip where the clutch was pressed
        self.last_grip_m: np.ndarray | None = None
        self.fault_reason = ""
        self._still_since_s: float | None = None
        self._still_at_m: np.ndarray | None = None

    # ------------------------------------------------------------------ named transitions

    def _go(self, state: FollowState, transition: Transition) -> FollowUpdate:
        prev, self.state = self.state, state
        if state is not FollowState.ALIGNING:
            self._still_since_s = None
        return FollowUpdate(state, None, transition, prev)

    def enable(self) -> FollowUpdate | None:
        """DISABLED -> ALIGNING (None if already enabled); :class:`TransitionRefused` from FAULT."""
        if self.state is FollowState.FAULT:
            raise TransitionRefused(f"cannot enable the follow mode in FAULT ({self.fault_reason}): reset it first")
        if self.state is not FollowState.DISABLED:
            return None
        self._still_since_s = None
        return self._go(FollowState.ALIGNING, Transition.ENABLE)

    def disable(self) -> FollowUpdate | None:
        """Any state but FAULT -> DISABLED (None if already disabled or in FAULT, which only RESET leaves).
        The mapping is kept: it gives the grip's expected pose when the follow mode is enabled again."""
        if self.state in (FollowState.DISABLED, FollowState.FAULT):
            return None
        self.clutch_point_m = None
        return self._go(FollowState.DISABLED, Transition.DISABLE)

    def fault(self, reason: str) -> FollowUpdate | None:
        """Any state -> FAULT (None if already in FAULT)."""
        if self.state is FollowState.FAULT:
            return None
        self.fault_reason = reason
        self.clutch_point_m = None
        return self._go(FollowState.FAULT, Transition.FAULT)

    def reset(self) -> FollowUpdate | None:
        """FAULT -> DISABLED (None in any other state)."""
        if self.state is not FollowState.FAULT:
            return None
        self.fault_reason = ""
        return self._go(FollowState.DISABLED, Transition.RESET)

    def set_scale(self, scale: float) -> float:
        """Change the motion scale: only while CLUTCHED or DISABLED (:class:`ScaleChangeRefused`
        otherwise; :class:`ScaleOutOfRange` outside [0.1, 2]). The kept mapping is re-anchored at
        the last grip seen so that the grip's expected pose does not jump."""
        s = check_scale(scale)
        if self.state not in (FollowState.CLUTCHED, FollowState.DISABLED):
            raise ScaleChangeRefused(self.state, s)
        if self.anchor_grip_m is not None and self.last_grip_m is not None:
            self.anchor_tip_m = self.expected_tip(self.last_grip_m)
            self.anchor_grip_m = self.last_grip_m.copy()
        self.scale = s
        return s

    # ------------------------------------------------------------------ the mapping

    def expected_tip(self, grip_m: np.ndarray) -> np.ndarray:
        """Where the mapping puts the tip for ``grip_m``: the grip itself before the first
        engagement, else ``t0 + scale * (grip - g0)``."""
        if self.anchor_grip_m is None or self.anchor_tip_m is None:
            return np.array(grip_m, dtype=float)
        return self.anchor_tip_m + self.scale * (grip_m - self.anchor_grip_m)

    def _anchor(self, grip_m: np.ndarray, tip_m: np.ndarray) -> None:
        self.anchor_grip_m = grip_m.copy()
        self.anchor_tip_m = np.array(tip_m, dtype=float)

    def _still(self, grip_m: np.ndarray, now_s: float) -> bool:
        if self._still_at_m is None or self._still_since_s is None:
            self._still_at_m, self._still_since_s = grip_m.copy(), now_s
        elif _norm3(grip_m - self._still_at_m) > self.config.still_m:
            self._still_at_m, self._still_since_s = grip_m.copy(), now_s
        return now_s - self._still_since_s >= self.config.still_s

    def update(self, grip_m: npt.ArrayLike, tip_m: npt.ArrayLike, clutch_held: bool, now_s: float) -> FollowUpdate:
        """One tick: ``grip_m`` the grip (workspace frame), ``tip_m`` the tip of the commanded joints,
        ``clutch_held`` the clutch button's level. Returns the state and the tip target (None: hold)."""
        grip = np.asarray(grip_m, dtype=float).reshape(3)
        tip = np.asarray(tip_m, dtype=float).reshape(3)
        self.last_grip_m = grip.copy()
        st = self.state
        if st in (FollowState.DISABLED, FollowState.FAULT):
            return FollowUpdate(st, None)
        if st is FollowState.CLUTCHED:
            if clutch_held:
                return FollowUpdate(st, None)
            self._anchor(grip, tip)
            self.clutch_point_m = None
            u = self._go(FollowState.FOLLOWING, Transition.CLUTCH_RELEASE)
            return FollowUpdate(u.state, tip.copy(), u.transition, u.previous)
        if clutch_held:  # ALIGNING or FOLLOWING
            self.clutch_point_m = grip.copy()
            return self._go(FollowState.CLUTCHED, Transition.CLUTCH_PRESS)
        if st is FollowState.FOLLOWING:
            return FollowUpdate(st, self.expected_tip(grip))
        # ALIGNING
        still = self._still(grip, now_s)
        if self.config.align_mode is AlignMode.HOLD:
            if not still:
                return FollowUpdate(st, None)
        else:
            expected = self.expected_tip(grip)
            if not still or _norm3(expected - tip) > self.config.align_radius_m:
                return FollowUpdate(st, expected)
        self._anchor(grip, tip)
        u = self._go(FollowState.FOLLOWING, Transition.GRIP_STILL)
        return FollowUpdate(u.state, tip.copy(), u.transition, u.previous)

    def hold_force(self, grip_m: npt.ArrayLike) -> np.ndarray | None:
        """The clutch's hold force on the grip while CLUTCHED (:func:`clutch_hold_force`), else None
        (the loop renders the haptic field as usual)."""
        if self.state is not FollowState.CLUTCHED or self.clutch_point_m is None:
            return None
        c = self.config
        return clutch_hold_force(grip_m, self.clutch_point_m, c.hold_stiffness_n_m, c.hold_max_n)


def teleop_solver(robot, limits, rest_q) -> RcmSolver:
    """The IK both loops teleoperate with: :class:`ik.RcmSolver` with the scene's home pose as its
    rest posture, so that the tool's free roll does not wind the wrist up over closed paths (the
    solver's ``posture_q``; measured: a tip circling 20 mm at 5 s a lap turned joints 4 and 6 by
    0.7 rad in 275 s, then flipped to another arm configuration)."""
    return RcmSolver(robot, limits, posture_q=rest_q)


@dataclass(frozen=True)
class TeleopStep:
    """One step's outcome. ``q_request`` is None when nothing should be requested."""

    phase: Phase
    q_request: np.ndarray | None
    rcm_point: np.ndarray | None
    ik_converged: bool
    tip_error_m: float
    rcm_error_m: float
    event: str = ""  # "ENGAGED", "RELEASED", "ENGAGE_REFUSED:<why>", "IK_FAILED", "REACH_LIMIT:..", "SPEED_LIMIT:.."
    follow: FollowUpdate | None = None  # Teleop.operate: the follow mode's tick (state, target, transition)
    #: Teleop.operate: the wall the grip feels beyond the arm's reach (N, workspace frame; :func:`reach_wall_force`)
    wall_force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Teleop:
    """The phase state machine and the IK call of one teleoperation loop."""

    def __init__(
        self,
        solver: RcmSolver,
        port_center_m: npt.ArrayLike,
        engage_radius_m: float = 0.003,
        max_tip_error_m: float = 1e-4,
        *,
        period_s: float = 0.002,
        max_tip_speed_m_s: float = 0.05,
        max_pivot_rate_rad_s: float = 0.5,
        follow: FollowConfig = FollowConfig(),
        elbow_margin_rad: float = ELBOW_MARGIN_RAD,
        joint_speed_fraction: float = JOINT_SPEED_FRACTION,
        reach_wall_stiffness_n_m: float = REACH_WALL_STIFFNESS_N_M,
        reach_wall_max_n: float = REACH_WALL_MAX_N,
        bore: Bore | None = None,
    ) -> None:
        for name, v in (
            ("period_s", period_s),
            ("max_tip_speed_m_s", max_tip_speed_m_s),
            ("max_pivot_rate_rad_s", max_pivot_rate_rad_s),
            ("elbow_margin_rad", elbow_margin_rad),
            ("joint_speed_fraction", joint_speed_fraction),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if elbow_margin_rad >= 0.5 * math.pi:
            raise ValueError(f"elbow_margin_rad must be below pi/2, got {elbow_margin_rad}")
        if joint_speed_fraction > 1.0:
            raise ValueError(f"joint_speed_fraction must be at most 1 (the gate's limit), got {joint_speed_fraction}")
        for name, v in (("reach_wall_stiffness_n_m", reach_wall_stiffness_n_m), ("reach_wall_max_n", reach_wall_max_n)):
            if not (math.isfinite(v) and 0.0 <= v <= 1000.0):
                raise ValueError(f"{name} must be finite and in [0, 1000], got {v}")
        self.reach_wall_stiffness_n_m = float(reach_wall_stiffness_n_m)
        self.reach_wall_max_n = float(reach_wall_max_n)
        self.reach_limit_m = wrist_reach_limit_m(elbow_margin_rad)
        self.bore = bore  # the RCM phase keeps the shaft in the port's bore (None: the gate alone judges)
        self.joint_speed_fraction = float(joint_speed_fraction)
        self._step_max_rad_s = tuple(self.joint_speed_fraction * v for v in JOINT_SPEED_LIMITS_RAD_S)
        self._reach_limited = False  # set by shape_target when it projected the step (FREE phase)
        self.period_s = float(period_s)
        self.max_tip_speed_m_s = float(max_tip_speed_m_s)
        self.max_pivot_rate_rad_s = float(max_pivot_rate_rad_s)
        self.solver = solver
        self.port_center = np.asarray(port_center_m, dtype=float).reshape(3)
        self.engage_radius_m = float(engage_radius_m)
        self.max_tip_error_m = float(max_tip_error_m)
        self.phase = Phase.FREE
        self.entry: np.ndarray | None = None
        self.follow = FollowMode(follow)

    def _rcm_entry(self) -> np.ndarray:
        """The entry point of the RCM phase (recorded when it was engaged)."""
        if self.entry is None:
            raise RuntimeError("the RCM phase has no entry point")
        return self.entry

    def step(
        self,
        tip_target_m: npt.ArrayLike,
        q_current: npt.ArrayLike,
        button_pressed: bool = False,
        dt_s: float | None = None,
        *,
        tip_m: np.ndarray | None = None,
    ) -> TeleopStep:
        """Advance one loop tick toward an absolute tip target; ``button_pressed`` is the entry
        button's press edge, ``dt_s`` this tick's time budget (default ``period_s``); ``tip_m`` the tip
        of ``q_current`` if the caller has it (saves computing it again)."""
        target = np.asarray(tip_target_m, dtype=float)
        q_current = np.asarray(q_current, dtype=float)
        if target.shape != (3,) or not _finite3(target):
            return TeleopStep(self.phase, None, self.entry, False, math.inf, math.inf, "BAD_TARGET")
        event = ""
        if button_pressed:
            event = self._toggle(q_current)
        dt = self.period_s if dt_s is None else float(dt_s)
        tip = self.solver.robot.tip(q_current) if tip_m is None else tip_m
        target = self.shape_target(target, q_current, dt, tip_m=tip)
        limited = self._reach_limited
        r = self._solve(target, q_current)
        if not self._solved(r):
            return TeleopStep(self.phase, None, self.entry, False, r.tip_error, r.rcm_error, event or "IK_FAILED")
        qc = q_current.tolist()
        ratio = self._speed_ratio(r.q, qc, dt)
        if ratio > 1.0:  # too fast for the joints (near a singularity): a shorter tip step, once
            shorter = self._solve(tip + (target - tip) * (0.9 / ratio), q_current)
            if self._solved(shorter):  # (else the first answer, taken in part below)
                r, ratio = shorter, self._speed_ratio(shorter.q, qc, dt)
        q_request = r.q
        if ratio > 1.0:
            # Still too fast: not the tip's step but the constraint's correction (a measured pose a little
            # off the vertical or the rcm, after a re-base) or a jump. Taken in part, at the speed fraction,
            # as the step policy takes the safe part of a step the gate refuses (twin.step_policy).
            q_request = q_current + (r.q - q_current) * (1.0 / ratio)
            if not event:
                times = ratio * self.joint_speed_fraction
                event = f"SPEED_LIMIT:a step of {times:.2f} x a joint's speed limit; taken in part"
        reach = wrist_reach_m(q_request.tolist())
        if reach > self.reach_limit_m + REACH_TOLERANCE_M and reach > wrist_reach_m(qc):
            limit_mm = self.reach_limit_m * 1e3
            why = f"REACH_LIMIT:the arm would stretch to {reach * 1e3:.1f} mm (limit {limit_mm:.1f} mm); held"
            return TeleopStep(self.phase, None, self.entry, True, r.tip_error, r.rcm_error, event or why)
        if limited and not event:
            event = "REACH_LIMIT:the tool is at the edge of the arm's reach; it slides along it"
        return TeleopStep(self.phase, q_request, self.entry, True, r.tip_error, r.rcm_error, event)

    def _solve(self, target: np.ndarray, q_current: np.ndarray):
        if self.phase is Phase.FREE:
            return self.solver.solve_free(target, q_current)
        return self.solver.solve(target, self._rcm_entry(), q_current)

    def _solved(self, r) -> bool:
        return bool(r.converged or (r.tip_error <= self.max_tip_error_m and r.rcm_error <= self.max_tip_error_m))

    def _speed_ratio(self, q_new: np.ndarray, q_current: list[float], dt: float) -> float:
        """The largest joint step of ``q_current -> q_new`` over what ``joint_speed_fraction`` allows in ``dt``."""
        a, vmax = q_new.tolist(), self._step_max_rad_s
        worst = 0.0
        for i in range(6):
            x = abs(a[i] - q_current[i]) / vmax[i]
            if x > worst:
                worst = x
        return worst / dt

    def operate(
        self,
        grip_m: npt.ArrayLike,
        q_current: npt.ArrayLike,
        now_s: float,
        *,
        entry_pressed: bool = False,
        clutch_held: bool = False,
        dt_s: float | None = None,
    ) -> TeleopStep:
        """One tick of teleoperation through the follow mode (both loops call this).

        ``grip_m`` is the grip in the workspace frame, ``q_current`` the commanded joints,
        ``entry_pressed`` the entry button's press edge, ``clutch_held`` the clutch button's level,
        ``dt_s`` this tick's time budget for the speed caps (default ``period_s``).
        The follow mode gives the tip target (:meth:`FollowMode.update`); with no target (DISABLED,
        FAULT, CLUTCHED, or ALIGNING in ``AlignMode.HOLD``) nothing is requested and the loop holds
        the arm (``q_request`` None, ``ik_converged`` True, no IK_FAILED). The entry button keeps
        its rules (:meth:`step`) in every state: it depends on the tip only."""
        grip = np.asarray(grip_m, dtype=float)
        q_current = np.asarray(q_current, dtype=float)
        if grip.shape != (3,) or not _finite3(grip):
            return TeleopStep(self.phase, None, self.entry, False, math.inf, math.inf, "BAD_TARGET")
        tip = self.solver.robot.tip(q_current)
        u = self.follow.update(grip, tip, bool(clutch_held), float(now_s))
        if u.target_m is None:
            event = self._toggle(q_current) if entry_pressed else ""
            return TeleopStep(self.phase, None, self.entry, True, 0.0, 0.0, event, u)
        s = self.step(u.target_m, q_current, entry_pressed, dt_s, tip_m=tip)
        wall = _NO_WALL
        if s.phase is Phase.FREE:
            wrist = wrist_centre(q_current.tolist())
            wall = reach_wall_force(
                u.target_m, tip, wrist, self.reach_limit_m, self.reach_wall_stiffness_n_m, self.reach_wall_max_n
            )
        return TeleopStep(
            s.phase, s.q_request, s.rcm_point, s.ik_converged, s.tip_error_m, s.rcm_error_m, s.event, u, wall
        )

    def shape_target(
        self,
        target: np.ndarray,
        q_current: npt.ArrayLike,
        dt_s: float | None = None,
        *,
        tip_m: np.ndarray | None = None,
    ) -> np.ndarray:
        """The tip target actually solved for this tick (see the module docstring); ``dt_s`` is the
        tick's time budget (default ``period_s``), ``tip_m`` the tip of ``q_current`` if known."""
        dt = self.period_s if dt_s is None else float(dt_s)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt_s must be positive and finite, got {dt_s}")
        robot = self.solver.robot
        tip = robot.tip(q_current) if tip_m is None else tip_m
        if self.phase is Phase.RCM and self.bore is not None:
            target = self.bore.within(self._rcm_entry(), target)  # back into the bore: the tool slides along it
        delta = target - tip
        step_max = self.max_tip_speed_m_s * dt
        if self.phase is Phase.RCM:
            axis = robot.tool_axis(q_current)  # toward the tip, i.e. into the body
            along = float(np.dot(delta, axis))
            perp = delta - along * axis
            depth = max(0.0, float(np.dot(tip - self._rcm_entry(), axis)))
            perp_max = self.max_pivot_rate_rad_s * depth * dt
            n = _norm3(perp)
            if n > perp_max:
                perp = perp * (perp_max / n)
            delta = along * axis + perp
        n = _norm3(delta)
        if n > step_max:
            delta = delta * (step_max / n)
        self._reach_limited = False
        if self.phase is Phase.FREE:
            delta = self._within_reach(delta, q_current, step_max)
        return tip + delta

    def _within_reach(self, delta: np.ndarray, q_current: npt.ArrayLike, step_max: float) -> np.ndarray:
        """``delta`` without the part that takes the wrist centre past :attr:`reach_limit_m` (FREE
        phase: the tool keeps its orientation, so the wrist moves with the tip); beyond the reach
        already, the step also moves it back in, by at most ``step_max``."""
        # scalar arithmetic (every tick of the free phase); the wrist is in the FK memo already
        w = wrist_centre(_xyz(q_current))  # type: ignore[arg-type]
        nx, ny, nz = w[0] - SHOULDER_M[0], w[1] - SHOULDER_M[1], w[2] - SHOULDER_M[2]
        reach = math.sqrt(nx * nx + ny * ny + nz * nz)
        if reach <= 0.0:
            return delta
        nx, ny, nz = nx / reach, ny / reach, nz / reach
        dx, dy, dz = delta.tolist()
        outward = dx * nx + dy * ny + dz * nz
        allowed = max(self.reach_limit_m - reach, -step_max)
        if outward <= allowed:
            return delta
        self._reach_limited = True
        cut = outward - allowed
        return np.array((dx - cut * nx, dy - cut * ny, dz - cut * nz))

    def _toggle(self, q_current: npt.ArrayLike) -> str:
        tip = self.solver.robot.tip(q_current)
        if self.phase is Phase.FREE:
            dist = float(np.linalg.norm(tip - self.port_center))
            if dist > self.engage_radius_m:
                return (
                    f"ENGAGE_REFUSED:tip is {dist * 1e3:.1f} mm from the port "
                    f"(limit {self.engage_radius_m * 1e3:.1f} mm)"
                )
            self.entry = tip.copy()
            self.phase = Phase.RCM
            return "ENGAGED"
        # Release only with the tip back at or above the entry (nothing inserted).
        axis = self.solver.robot.tool_axis(q_current)
        depth = float(np.dot(tip - self._rcm_entry(), axis))
        if depth > 0.5 * self.engage_radius_m:
            return f"RELEASE_REFUSED:tip is {depth * 1e3:.1f} mm inside the entry"
        self.phase = Phase.FREE
        self.entry = None
        return "RELEASED"
