"""The clutch end to end: a mock-Falcon hand that clutches twice while it reaches a stone.

Four processes on loopback (:func:`hil_tests.conftest.shadow_run`, as in ``test_shadow_mode.py``). The scripted
hand (:meth:`twin.rig.FalconScript.clutching`) means the tip to go from the home pose down to the port,
engage the rcm there (CENTER), and go in to the lower stone. It clutches twice (the FORWARD button held
1.6 s): once outside, in the vertical phase, and once inside, through the rcm; each time it moves the
grip 15 mm while the button is held, as a trainee repositions the hand. With the follow mode's relative
mapping the arm holds during each clutch, moves no more than the hand itself when the clutch is released
(the mapping re-anchors: no jump, no catch-up toward where the grip now is; on a loaded machine the mock's
hand model may still be settling onto its repositioning then, measured 1.07 mm in 0.25 s once), and still
reaches the stone, while the grip ends 21 mm away from it.

Timing: the waypoints count from the Falcon's homing gesture (1.5 s + 0.6 s of mock time); the hand
rests at the tip's home position for 12 s, long enough for the operator's resume and the twin's homing
move (3.1 s at 0.5 rad/s from q = 0) on a loaded machine. The stale limits are relaxed as in
``test_shadow_mode.py`` (this module is about the clutch, not fault timing).

The fixture runs the trial to its end, takes the mock robot's own motion record, and stops the rig: the
tests judge what the rig received and that record, with the machine to themselves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest

from drivers.falcon.codec import Buttons
from hil_tests.conftest import shadow_run
from twin.rig import FalconScript, ShadowRig
from twin.scene import load_scene

pytestmark = pytest.mark.hil

T = 30.0  # seconds: the timeout of the waits
SCENE = load_scene()
ROBOT = SCENE.robot()
HOME_TIP = tuple(float(v) for v in ROBOT.tip(SCENE.home_q))
PORT = tuple(float(v) for v in SCENE.port.center_m)
STONE = tuple(float(v) for v in SCENE.stone_centers["stone_lower"])
MID = tuple(float(a + 0.5 * (b - a)) for a, b in zip(PORT, STONE, strict=True))
OFFSET_OUTSIDE = (0.0, 0.015, 0.0)  # the grip's repositioning during the first clutch (vertical phase)
OFFSET_INSIDE = (0.0, 0.0, 0.015)  # ... and during the second (rcm engaged)
TIP_PATH = (  # where the tip is meant to be, seconds after the homing gesture
    (0.0, HOME_TIP),
    (12.0, HOME_TIP),
    (14.0, HOME_TIP),  # clutch 1 from 12.0 to 13.6
    (16.0, PORT),
    (18.0, PORT),  # CENTER at 17.0: the rcm engages
    (21.0, MID),
    (23.5, MID),  # clutch 2 from 21.5 to 23.1
    (26.5, STONE),
)
CLUTCHES = ((12.0, 1.6, OFFSET_OUTSIDE), (21.5, 1.6, OFFSET_INSIDE))
GOAL_RADIUS_M = 0.002  # twin.assessment's: the stone is reached


@dataclass(frozen=True)
class Trial:
    """The finished trial: the streams the rig received (``rig`` is stopped; they stay readable) and the
    mock robot's own motion record from the Falcon's start, with the tip at each of its poses."""

    rig: ShadowRig
    t_start: float  # when the mock Falcon was started (this process's monotonic clock)
    times: np.ndarray  # (n,) s
    qs: np.ndarray  # (n, 6) rad
    tips: np.ndarray  # (n, 3) m


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Trial:
    script = FalconScript.clutching(TIP_PATH, CLUTCHES, presses=("CENTER@17.0:0.3",), extra=("--duration-s", "90"))
    with shadow_run(tmp_path_factory.mktemp("clutch"), script, timeout_s=T) as live:
        rig = live.rig
        rig.wait(lambda: "BLOCKED:ROBOT_DISARMED" in rig.events("twin_event"), "the twin waiting for the operator", T)
        rig.arm()
        live.wait(lambda: np.linalg.norm(live.tip() - STONE) < GOAL_RADIUS_M, "the tip at the stone", 60.0)
        t_end = time.monotonic()
        rig.wait(lambda: time.monotonic() - t_end > 0.3, "a moment at the stone", T)
        record = rig.motion_record(live.t_falcon)
        live.close()  # the trial is over: the tests below only read what it left
        times = np.array([t for t, _ in record])
        qs = np.array([q for _, q in record])
        return Trial(rig, live.t_falcon, times, qs, np.array([ROBOT.tip(q) for q in qs]))


def clutch_windows(rig, t_start: float) -> list[tuple[float, float]]:
    """(press, release) of the clutch button as the Falcon stream showed it (this process's clock)."""
    windows, down = [], None
    for t, r in rig.get("falcon", t_start):
        held = bool(r.message.buttons & Buttons.FORWARD)
        if held and down is None:
            down = t
        elif not held and down is not None:
            windows.append((down, t))
            down = None
    return windows


def test_the_twin_hands_over_then_the_hand_clutches_twice_once_in_each_phase(run):
    rig, t_start = run.rig, run.t_start
    kinds = rig.events("twin_event", t_start)
    assert "FOLLOW_FOLLOWING" in kinds and kinds.count("FOLLOW_CLUTCHED") == 2, kinds
    assert kinds.index("FOLLOW_FOLLOWING") < kinds.index("FOLLOW_CLUTCHED") < kinds.index("ENGAGED")
    assert kinds.index("ENGAGED") < len(kinds) - 1 - kinds[::-1].index("FOLLOW_CLUTCHED")  # the second: in the rcm
    assert len(clutch_windows(rig, t_start)) == 2


def test_the_arm_holds_while_clutched_and_moves_no_more_than_the_hand_when_it_is_released(run):
    rig, t_start, times, tips = run.rig, run.t_start, run.times, run.tips
    falcon = rig.get("falcon", t_start)
    for press, release in clutch_windows(rig, t_start):
        grips = np.array([r.message.position_workspace_m for t, r in falcon if press <= t <= release])
        assert np.linalg.norm(grips[-1] - grips[0]) > 0.014, "the grip did not reposition during the clutch"
        during = tips[(times >= press + 0.1) & (times <= release)]
        after = tips[(times >= release) & (times <= release + 0.25)]
        assert len(during) > 20 and len(after) > 5
        moved_during = np.linalg.norm(during - during[0], axis=1).max()
        moved_after = np.linalg.norm(after - after[0], axis=1).max()
        # the hand itself after the release (the mock's hand model may still be settling onto the end of
        # its repositioning on a loaded machine): with the relative mapping at scale 1 the tip may follow
        # that much, and no more
        grips_after = np.array([r.message.position_workspace_m for t, r in falcon if release <= t <= release + 0.25])
        grip_after = np.linalg.norm(grips_after - grips_after[0], axis=1).max() if len(grips_after) else 0.0
        before = tips[(times >= press - 0.2) & (times <= press)]
        settling = np.linalg.norm(before[-1] - before[0]) if len(before) > 1 else float("nan")
        text = (
            f"clutch at {press - t_start:.2f} s: the tip moved {moved_during * 1e3:.2f} mm while clutched, "
            f"{moved_after * 1e3:.2f} mm in the 0.25 s after the release, the grip {grip_after * 1e3:.2f} mm "
            f"({settling * 1e3:.2f} mm in the 0.2 s before the press)"
        )
        print(text)
        # the grip moved 15 mm; an absolute mapping would drive the tip toward it at 50 mm/s (12 mm in 0.25 s)
        assert moved_during < 1e-3, text  # held (the arm settles onto the held command)
        assert moved_after < grip_after + 5e-4, text  # no jump, no catch-up at the release


def test_the_arm_path_has_no_jump_and_the_trial_reaches_the_stone_away_from_the_grip(run):
    rig, t_start, times, tips = run.rig, run.t_start, run.times, run.tips
    teleop = [t for t, r in rig.get("twin_event", t_start) if r.message.kind == "STAGE_TELEOP"]
    assert teleop
    sel = times >= teleop[0]
    t, p = times[sel], tips[sel]
    # over every 50 ms window the tip moves no farther than the speed cap allows (50 mm/s), with 1 mm to spare
    j = np.searchsorted(t, t + 0.05)
    ok = j < len(t)
    steps = np.linalg.norm(p[j[ok]] - p[ok], axis=1)
    assert steps.max() < 0.05 * 0.05 + 1e-3, f"a jump of {steps.max() * 1e3:.1f} mm in 50 ms"
    assert np.linalg.norm(tips[-1] - STONE) < GOAL_RADIUS_M
    grip = np.array(rig.last("falcon").position_workspace_m)
    assert np.linalg.norm(grip - STONE) > 0.015  # the grip ended elsewhere: the tip went where the hand meant
    drift = [
        np.linalg.norm(np.cross(ROBOT.tip(q) - ROBOT.flange(q)[:3, 3], np.asarray(PORT) - ROBOT.flange(q)[:3, 3]))
        / ROBOT.tool_length
        for q in run.qs[times > times[-1] - 0.2]
    ]
    assert max(drift) < SCENE.port.radius_m  # at the stone the shaft still passes through the port
