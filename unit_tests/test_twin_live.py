"""The twin's live loop (twin.live.TwinLoop) on a LocalBus with synthetic Falcon and robot records.

Ticks are driven by the test (``Rig.tick()``: flush the bus, tick, flush again so that the
test's callbacks have seen what the tick published), so nothing depends on thread timing; the
records carry real CLOCK_MONOTONIC stamps (or stamps set in the past for staleness).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.auth import AuthKey
from drivers.bus import LocalBus
from drivers.falcon.codec import Buttons
from drivers.falcon.mapping import DEFAULT_MAPPING
from drivers.wire import (
    ApprovalAction,
    ApprovedCommand,
    Decoder,
    Encoder,
    Event,
    FalconForce,
    FalconState,
    GateVerdict,
    GuidanceMode,
    HapticGuidance,
    Keys,
    OperatorCommand,
    OperatorOp,
    RobotFlags,
    RobotState,
    TwinStatus,
)
from haptics.field_file import baked_content_hash
from twin.approvals import ApprovalHistory
from twin.live import LiveConfig, LiveConfigError, Stage, TwinLoop, divergence_of
from twin.meshtools import inside
from twin.teleop import AlignMode, Phase

from .test_field_support import baked_vertical_field

READY = int(RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED | RobotFlags.ARMED)
KEY = AuthKey.generate()


class StubField:
    """A field whose force is a known function of the tip (proves where it was evaluated)."""

    def force_xyz(self, x, y, z, vx, vy, vz):
        return (x, y, z + vz)


class Rig:
    """A TwinLoop on a LocalBus, with the test as the Falcon, the robot and the listener."""

    opened: list[Rig] = []

    def __init__(self, scene, gate, world, field=None, **config):
        field = StubField() if field is None else field
        self.bus = LocalBus()
        Rig.opened.append(self)
        self.keys = Keys("livetest")
        config.setdefault("go_home", False)
        config.setdefault("haptics_at", "twin")  # the stub field is evaluated by the twin (where it was is the test)
        self.loop = TwinLoop(
            self.bus, scene, LiveConfig(**config), key=KEY, keys=self.keys, gate=gate, world=world, field=field
        )
        self.falcon_enc, self.robot_enc = Encoder("falcon-driver", KEY), Encoder("meca500-driver", KEY)
        self.operator_enc = Encoder("operator", KEY)
        self.approved: list[ApprovedCommand] = []
        self.approved_seqs: list[int] = []  # the record sequence number of each approval, as the driver sees it
        self.stops: list[ApprovedCommand] = []
        self.status: list[TwinStatus] = []
        self.events: list[Event] = []
        self.verdicts: list[GateVerdict] = []
        self.forces: list[FalconForce] = []
        for key, cls, out in (
            (self.keys.twin_event, Event, self.events),
            (self.keys.gate_verdict, GateVerdict, self.verdicts),
            (self.keys.falcon_force, FalconForce, self.forces),
            (self.keys.twin_status, TwinStatus, self.status),
        ):
            dec = Decoder(cls, KEY)
            self.bus.subscribe(key, lambda b, dec=dec, out=out: out.append(dec.decode(b).message))
        adec = Decoder(ApprovedCommand, KEY)

        def on_approval(b):
            rec = adec.decode(b)
            msg = rec.message
            (self.stops if msg.action == ApprovalAction.STOP else self.approved).append(msg)
            if msg.action != ApprovalAction.STOP:
                self.approved_seqs.append(rec.seq)

        self.bus.subscribe(self.keys.approved_command, on_approval)

    def falcon(self, target_ws, homing: int = 7, pressed: int = 0, age_s: float = 0.0, t_ns: int | None = None) -> None:
        msg = FalconState(
            tuple(DEFAULT_MAPPING.to_device(target_ws)),
            tuple(float(v) for v in target_ws),
            (0.0, 0.0, 0.0),
            pressed,
            pressed,
            0,
            homing,
        )
        t = time.monotonic_ns() - int(age_s * 1e9) if t_ns is None else t_ns
        self.bus.publish(self.keys.falcon_state, self.falcon_enc.encode(msg, t))

    def arm(
        self, q, flags: int = READY, age_s: float = 0.0, qd=(0.0,) * 6, t_ns: int | None = None, approved_seq: int = 0
    ) -> None:
        msg = RobotState(0.0, tuple(float(v) for v in q), tuple(qd), flags, 0, approved_seq)
        t = time.monotonic_ns() - int(age_s * 1e9) if t_ns is None else t_ns
        self.bus.publish(self.keys.robot_state, self.robot_enc.encode(msg, t))

    def operator(self, op: OperatorOp, encoder: Encoder | None = None) -> None:
        self.bus.publish(
            self.keys.robot_operator, (encoder or self.operator_enc).encode(OperatorCommand(int(op), "pytest"))
        )

    def tick(self, now_ns: int | None = None):
        """One loop tick on everything published so far; returns the TickResult."""
        self.bus.flush()
        result = self.loop.tick(now_ns)
        self.bus.flush()
        return result

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]


@pytest.fixture(autouse=True)
def close_rig_buses():
    """Close every rig's bus after its test (which also reports a listener callback that raised)."""
    yield
    while Rig.opened:
        Rig.opened.pop().bus.close()


@pytest.fixture
def rig(default_scene, safety_gate, world):
    return Rig(default_scene, safety_gate, world)


def tip_above_home(scene, dz: float = 0.002) -> np.ndarray:
    return scene.robot().tip(scene.home_q) + np.array([0.0, 0.0, dz])


def test_nothing_is_approved_until_both_streams_are_fresh_and_the_falcon_is_homed(rig, default_scene):
    home, target = default_scene.home_q, tip_above_home(default_scene)
    assert rig.tick().blocked == "NO_ROBOT_STATE"
    rig.arm(home)
    assert rig.tick().blocked == "NO_FALCON_STATE"
    rig.falcon(target, homing=0b011)
    assert rig.tick().blocked == "FALCON_NOT_HOMED"
    rig.arm(home, flags=READY & ~int(RobotFlags.HOMED))
    rig.falcon(target)
    assert rig.tick().blocked == "ROBOT_NOT_READY"
    assert rig.approved == []
    rig.arm(home)
    r = rig.tick()
    assert r.blocked is None and r.approved is not None
    assert len(rig.approved) == 1 and rig.approved[0].valid_for_s <= 0.05
    # the approval moves the tip toward the target, by at most the shaped step
    tip = default_scene.robot().tip(np.array(rig.approved[0].q))
    assert tip[2] > default_scene.robot().tip(home)[2]
    assert {"BLOCKED:NO_FALCON_STATE", "BLOCKED:FALCON_NOT_HOMED", "BLOCKED:ROBOT_NOT_READY", "UNBLOCKED"} <= set(
        rig.kinds()
    )


@pytest.mark.parametrize("stopped", ["falcon", "robot"])
def test_a_stream_that_stops_stops_the_arm_actively_on_the_first_stale_tick(rig, default_scene, stopped):
    home, target = default_scene.home_q, tip_above_home(default_scene)
    limit_s = rig.loop.config.falcon_stale_s if stopped == "falcon" else rig.loop.config.robot_stale_s
    rig.arm(home)
    rig.falcon(target)
    t0 = time.monotonic_ns()
    assert rig.tick(t0).approved is not None
    n = len(rig.approved)
    later = t0 + int(0.6 * limit_s * 1e9)  # still fresh
    (rig.arm if stopped == "falcon" else rig.falcon)(rig.approved[-1].q if stopped == "falcon" else target, t_ns=later)
    assert rig.tick(later).blocked is None and rig.stops == []
    later = t0 + int(1.2 * limit_s * 1e9)  # past the stopped stream's limit
    (rig.arm if stopped == "falcon" else rig.falcon)(
        rig.approved[-1].q if stopped == "falcon" else target, t_ns=t0 + int(1.1 * limit_s * 1e9)
    )
    r = rig.tick(later)
    assert r.blocked == ("FALCON_STALE" if stopped == "falcon" else "ROBOT_STALE")
    assert len(rig.approved) == n + 1
    assert len(rig.stops) == 1  # the stop goes out on the tick the fault is seen, not after approvals age out
    assert f"BLOCKED:{r.blocked}" in rig.kinds()


@pytest.mark.parametrize("late", ["falcon", "robot"])
def test_records_already_stale_on_arrival_approve_nothing(rig, default_scene, late):
    rig.arm(default_scene.home_q, age_s=0.08 if late == "robot" else 0.0)
    rig.falcon(tip_above_home(default_scene), age_s=0.08 if late == "falcon" else 0.0)
    assert rig.tick().blocked == ("FALCON_STALE" if late == "falcon" else "ROBOT_STALE")
    assert rig.approved == []


def test_bad_records_are_counted_and_never_acted_on(rig, default_scene):
    good = FalconState((0.0, 0.0, 0.125), tuple(tip_above_home(default_scene)), (0.0, 0.0, 0.0), 0, 0, 0, 7)
    raw = bytearray(rig.falcon_enc.encode(good))
    raw[40] ^= 0xFF  # corrupt the payload: the tag no longer verifies
    rig.bus.publish(rig.keys.falcon_state, bytes(raw))
    rig.arm(default_scene.home_q)
    rig.bus.publish(rig.keys.robot_state, b"\x00" * 10)  # newer than the good one: it is looked at first
    r = rig.tick()
    assert r.blocked == "NO_FALCON_STATE" and rig.approved == []
    assert rig.loop.rejected_records == 2
    assert rig.loop.falcon_in.decoder.rejected == {"bad_tag": 1} and rig.loop.robot_in.decoder.rejected == {"short": 1}
    assert "BAD_RECORD" in rig.kinds()


@pytest.mark.parametrize("acked", [False, True], ids=["no-acknowledged-approval", "far-from-the-acknowledged-one"])
def test_divergence_of_the_measured_arm_stops_the_arm_and_latches_until_the_operator_resets(rig, default_scene, acked):
    home = np.asarray(default_scene.home_q)
    rig.arm(home, flags=READY | int(RobotFlags.MOTION_ENABLED))
    rig.falcon(tip_above_home(default_scene))
    assert rig.tick().approved is not None
    pushed = home + np.array([0.08, 0, 0, 0, 0, 0])
    seq = rig.approved_seqs[-1] if acked else 0  # the driver says it applied the approval, or says nothing
    rig.arm(pushed, flags=READY | int(RobotFlags.MOTION_ENABLED), approved_seq=seq)
    rig.falcon(tip_above_home(default_scene))
    assert rig.tick().blocked == "DIVERGED" and len(rig.stops) == 1
    # the sentence gives the divergence, and the fault harness reads it back (twin.faults: a latch explained by
    # the genuine arm is not a forged pose believed)
    (latch,) = [e for e in rig.events if e.kind == "BLOCKED:DIVERGED"]
    assert divergence_of(latch.text) == pytest.approx(0.08, abs=1e-3)
    assert divergence_of("no approvals: robot state is 43 ms old") is None
    n = len(rig.approved)
    for flags in (READY | int(RobotFlags.MOTION_ENABLED), READY):  # back, or the driver stopped tracking: still latched
        rig.arm(home, flags=flags)
        rig.falcon(tip_above_home(default_scene))
        assert rig.tick().blocked == "DIVERGED"
    rig.operator(OperatorOp.RESET_ERROR, Encoder("falcon-driver", KEY))  # a key holder that is not the operator
    rig.arm(pushed, flags=READY)
    rig.falcon(tip_above_home(default_scene))
    assert rig.tick().blocked == "DIVERGED" and len(rig.approved) == n
    rig.operator(OperatorOp.RESET_ERROR)
    rig.arm(pushed, flags=READY)
    rig.falcon(tip_above_home(default_scene))
    r = rig.tick()
    assert r.blocked is None and len(rig.approved) == n + 1
    assert np.max(np.abs(np.array(rig.approved[-1].q) - pushed)) < 0.01  # re-based onto the measured (safe) pose
    assert "OPERATOR_RESET" in rig.kinds()


def test_the_button_edge_engages_the_rcm_at_the_port(default_scene, safety_gate, world):
    rig = Rig(default_scene, safety_gate, world, button_mask=Buttons.CENTER)
    port = np.asarray(default_scene.port.center_m)
    sol = rig.loop.teleop.solver
    r = sol.solve_free(port, default_scene.home_q)
    q_port = np.array(r.q)
    rig.arm(q_port)
    rig.falcon(port, pressed=Buttons.PLUS)  # another button: no effect
    rig.tick()
    assert rig.loop.teleop.phase is Phase.FREE
    rig.falcon(port, pressed=Buttons.CENTER)  # down: the press is the change between two accepted records
    rig.arm(rig.approved[-1].q)
    rig.tick()
    assert rig.loop.teleop.phase is Phase.RCM
    assert np.linalg.norm(rig.loop.teleop.entry - port) < 1e-3
    assert "ENGAGED" in rig.kinds()


def test_a_press_away_from_the_port_is_refused(rig, default_scene):
    rig.arm(default_scene.home_q)  # tip 30 mm above the port
    rig.falcon(tip_above_home(default_scene))
    rig.tick()
    rig.arm(default_scene.home_q)
    rig.falcon(tip_above_home(default_scene), pressed=Buttons.CENTER)
    rig.tick()
    assert rig.loop.teleop.phase is Phase.FREE
    assert "ENGAGE_REFUSED" in rig.kinds()


def _tool_points(robot, q, n: int = 12) -> np.ndarray:
    return np.array([robot.point_on_tool(q, d) for d in np.linspace(0.0, robot.tool_length, n)])


def test_a_step_into_a_nogo_structure_is_never_approved(default_scene, safety_gate, world):
    """Through the port (RCM engaged), the grip pulls the tip straight at the colon: the arm
    follows up to the gate's boundary, and no approved pose puts the tool into the colon."""
    scene = default_scene
    robot = scene.robot()
    port = np.asarray(scene.port.center_m)
    colon = scene.nogo["colon"].mesh
    target = colon.vertices.mean(axis=0)
    u = (target - port) / np.linalg.norm(target - port)
    rig = Rig(scene, safety_gate, world)
    r = rig.loop.teleop.solver.solve(port + 0.072 * u, port, scene.home_q)
    assert r.converged
    q0 = np.array(r.q)
    assert safety_gate.check_pose(q0, rcm_point=port).ok
    rig.loop.teleop.phase, rig.loop.teleop.entry = Phase.RCM, port.copy()
    rig.arm(q0)
    for _ in range(150):  # 0.3 s at 500 Hz; the shaped tip moves 0.1 mm per tick at most
        rig.falcon(target)
        rig.tick()
        rig.arm(rig.approved[-1].q if rig.approved else q0)  # a perfect arm
    assert rig.approved, "nothing at all was approved"
    rejected = [v for v in rig.verdicts if not v.ok]
    assert rejected and any("COLLISION_NOGO:colon" in v.reasons for v in rejected)
    depths = [float(np.dot(robot.tip(np.array(a.q)) - port, u)) for a in rig.approved]
    assert max(depths) > 0.074  # it did advance toward the colon before being stopped
    for a in rig.approved:
        assert not inside(colon, _tool_points(robot, np.array(a.q))).any()
    assert "GATE_REJECTED" in rig.kinds()


def _lagging_arm_run(rig, scene, lag: int, acked: str, ticks: int = 120) -> list:
    """Homing at 2 rad/s from 0.3 rad away, the measured arm ``lag`` approvals behind the newest (the
    command path's latency on a moving arm). ``acked``: what the robot states say the driver applied:
    "lagged" (the approval the arm is at), "none" (seq 0) or "ancient" (one that left the history)."""
    q0 = np.asarray(scene.home_q) + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    now = time.monotonic_ns()
    blocked = []
    for i in range(ticks):
        k = len(rig.approved) - 1 - lag
        if k < 0:  # not yet at the first approval, but tracking it
            q, seq = q0, (rig.approved_seqs[0] if rig.approved_seqs else 0)
        else:
            q, seq = np.array(rig.approved[k].q), rig.approved_seqs[k]
        if acked == "none":
            seq = 0
        elif acked == "ancient" and k >= 0:
            seq = rig.approved_seqs[0]
        rig.arm(q, flags=READY | int(RobotFlags.MOTION_ENABLED), approved_seq=seq, t_ns=now + i * 2_000_000)
        rig.falcon(tip_above_home(scene), t_ns=now + i * 2_000_000)
        blocked.append(rig.tick(now + i * 2_000_000).blocked)
    return blocked


def test_an_arm_behind_approvals_the_driver_has_not_applied_yet_is_not_diverged(default_scene, safety_gate, world):
    """The arm is measured against the approval the driver acknowledges (RobotState.approved_seq): 20
    approvals of latency at 2 rad/s put it 0.08 rad behind the newest, but on the one it was sent."""
    rig = Rig(default_scene, safety_gate, world, go_home=True, home_speed_rad_s=2.0, robot_stale_s=1.0)
    blocked = _lagging_arm_run(rig, default_scene, lag=20, acked="lagged")
    q = np.array([a.q for a in rig.approved])
    assert np.max(np.abs(q[20:] - q[:-20])) > rig.loop.config.divergence_rad  # the lag went past the limit
    assert "DIVERGED" not in blocked and not rig.stops


@pytest.mark.parametrize("acked", ["none", "ancient"])
def test_an_arm_behind_the_newest_approval_diverges_when_the_driver_acknowledges_none_the_twin_holds(
    default_scene, safety_gate, world, acked
):
    """Without an acknowledged approval among the twin's recent ones (none, or one long gone), the arm
    is measured against the newest approval, as the strict check always did."""
    rig = Rig(default_scene, safety_gate, world, go_home=True, home_speed_rad_s=2.0, robot_stale_s=1.0)
    rig.loop.approval_history = ApprovalHistory(capacity=16)  # "ancient": the first approval leaves it
    blocked = _lagging_arm_run(rig, default_scene, lag=20, acked=acked)
    assert "DIVERGED" in blocked and rig.stops


def test_homing_moves_the_arm_to_home_under_gate_approval_then_teleop_starts(default_scene, safety_gate, world):
    rig = Rig(default_scene, safety_gate, world, go_home=True, home_speed_rad_s=2.0)
    home = np.asarray(default_scene.home_q)
    q = home + np.array([0.1, -0.05, 0.05, 0.0, 0.05, 0.2])
    target = tip_above_home(default_scene, 0.0)
    step_max = 2.0 / 500.0
    for _ in range(200):
        rig.falcon(target)
        rig.arm(q)
        r = rig.tick()
        if r.approved is not None:
            assert np.max(np.abs(np.array(r.approved) - q)) <= step_max + 1e-9
            q = np.array(r.approved)
        if rig.loop.stage is Stage.TELEOP:
            break
    assert rig.loop.stage is Stage.TELEOP
    assert np.max(np.abs(q - home)) < 0.01
    assert ["STAGE_HOMING", "STAGE_TELEOP"] == [k for k in rig.kinds() if k.startswith("STAGE_")]


def test_force_is_the_field_at_the_mirrored_tip_and_zero_without_haptics(default_scene, safety_gate, world):
    rig = Rig(default_scene, safety_gate, world)
    q = np.asarray(default_scene.home_q)
    tip = default_scene.robot().tip(q)
    for _ in range(2):  # the first tick enters teleoperation, the second guides
        rig.arm(q)
        rig.falcon(tip)
        rig.tick()
    assert rig.loop.stage is Stage.TELEOP
    assert np.allclose(world.q, q)  # shadow mode: the twin shows the measured arm
    assert rig.forces[-1].force_workspace_n == pytest.approx(tuple(tip), abs=1e-6)
    off = Rig(default_scene, safety_gate, world, haptics=False)
    for _ in range(2):
        off.arm(q)
        off.falcon(tip)
        off.tick()
    assert off.forces[-1].force_workspace_n == (0.0, 0.0, 0.0)


def test_no_guidance_force_while_approvals_are_blocked(default_scene, safety_gate, world):
    """The field pushes the hand only during teleoperation: not while the twin waits for the Falcon,
    the robot or the operator (the arm would not follow, the push would only shove the hand)."""
    rig = Rig(default_scene, safety_gate, world)
    q = np.asarray(default_scene.home_q)
    tip = default_scene.robot().tip(q)
    rig.arm(q)
    assert rig.tick().blocked == "NO_FALCON_STATE"
    assert rig.forces[-1].force_workspace_n == (0.0, 0.0, 0.0)
    rig.falcon(tip, homing=3)
    rig.arm(q)
    assert rig.tick().blocked == "FALCON_NOT_HOMED"
    assert rig.forces[-1].force_workspace_n == (0.0, 0.0, 0.0)
    rig.falcon(tip)
    rig.arm(q, flags=READY & ~int(RobotFlags.ARMED))
    assert rig.tick().blocked == "ROBOT_DISARMED"
    assert rig.forces[-1].force_workspace_n == (0.0, 0.0, 0.0)
    for _ in range(2):
        rig.falcon(tip)
        rig.arm(q)
        rig.tick()
    assert rig.forces[-1].force_workspace_n == pytest.approx(tuple(tip), abs=1e-6)


def falcon_rendered_rig(default_scene, safety_gate, world, **config):
    """A rig whose guidance is rendered by the Falcon driver, listening to the guidance records too."""
    rig = Rig(default_scene, safety_gate, world, field=baked_vertical_field(), haptics_at="falcon", **config)
    rig.guidance = []
    dec = Decoder(HapticGuidance, KEY)
    rig.bus.subscribe(rig.keys.falcon_guidance, lambda b: rig.guidance.append(dec.decode(b).message))
    return rig


def test_with_haptics_at_the_falcon_the_twin_names_its_field_and_sends_no_guidance_force(
    default_scene, safety_gate, world
):
    rig = falcon_rendered_rig(default_scene, safety_gate, world)
    q = np.asarray(default_scene.home_q)
    tip = default_scene.robot().tip(q)
    rig.arm(q)
    rig.falcon(tip)
    rig.tick()
    assert rig.guidance and rig.guidance[-1].field_hash == baked_content_hash(rig.loop.field)
    for _ in range(3):
        rig.arm(q)
        rig.falcon(tip)
        result = rig.tick()
    assert rig.loop.stage is Stage.TELEOP
    last = rig.guidance[-1]
    assert last.mode == int(GuidanceMode.FIELD)
    assert rig.forces[-1].force_workspace_n == (0.0, 0.0, 0.0)  # the constraint force only: none
    # what the observers are shown is what the driver renders: the field at the mapped grip
    point = np.asarray(last.anchor_tip_m) + last.scale * (np.asarray(tip) - np.asarray(last.anchor_grip_m))
    expected = rig.loop.field.force_xyz(*point, 0.0, 0.0, 0.0)
    assert result.force_n == pytest.approx(tuple(expected), abs=1e-9)


def test_every_tick_publishes_its_approval_before_the_ticks_telemetry(default_scene, safety_gate, world):
    """The command path first: the approval leaves before the tick's joint request, force and
    guidance (they follow at once, in the same tick), so none of them delays it."""
    rig = falcon_rendered_rig(default_scene, safety_gate, world)
    k = rig.keys
    order: list[str] = []
    for key in (k.approved_command, k.joint_request, k.falcon_force, k.falcon_guidance):
        rig.bus.subscribe(key, lambda b, key=key: order.append(key))
    q = np.asarray(default_scene.home_q)
    tip = default_scene.robot().tip(q)
    for _ in range(4):
        rig.arm(q)
        rig.falcon(tip)
        rig.tick()
    assert rig.loop.stage is Stage.TELEOP
    for dz in (0.0005, 0.001, 0.0015):
        order.clear()
        rig.arm(rig.approved[-1].q)
        rig.falcon(tip + np.array([0.0, 0.0, dz]))
        result = rig.tick()
        assert result.approved is not None
        assert order[0] == k.approved_command
        assert sorted(order[1:]) == sorted([k.joint_request, k.falcon_force, k.falcon_guidance])


def test_with_haptics_at_the_falcon_guidance_is_off_while_blocked(default_scene, safety_gate, world):
    rig = falcon_rendered_rig(default_scene, safety_gate, world)
    q = np.asarray(default_scene.home_q)
    rig.falcon(default_scene.robot().tip(q))
    rig.arm(q, flags=READY & ~int(RobotFlags.ARMED))
    assert rig.tick().blocked == "ROBOT_DISARMED"
    assert rig.guidance[-1].mode == int(GuidanceMode.OFF)


def test_haptics_at_the_falcon_need_a_field_with_a_content_hash(default_scene, safety_gate, world):
    with pytest.raises(LiveConfigError, match="content hash"):
        Rig(default_scene, safety_gate, world, haptics_at="falcon")
    with pytest.raises(LiveConfigError, match="haptics_at"):
        LiveConfig(haptics_at="somewhere")


def test_verdicts_are_rate_limited_when_ok(rig, default_scene):
    rig.arm(default_scene.home_q)
    for _ in range(50):  # 0.1 s of ticks at 500 Hz, run faster than real time
        rig.falcon(tip_above_home(default_scene))
        rig.tick()
        rig.arm(rig.approved[-1].q)
    assert len(rig.approved) == 50
    assert 1 <= len(rig.verdicts) < 50


def test_the_loop_thread_approves_at_its_rate_and_stops(default_scene, safety_gate, world):
    rig = Rig(default_scene, safety_gate, world, rate_hz=200.0)
    rig.arm(default_scene.home_q)
    rig.falcon(tip_above_home(default_scene))
    rig.loop.start()
    deadline = time.monotonic() + 5.0
    try:
        while len(rig.approved) < 5 and time.monotonic() < deadline:
            rig.arm(rig.approved[-1].q if rig.approved else default_scene.home_q)
            rig.falcon(tip_above_home(default_scene))
            time.sleep(0.005)
    finally:
        rig.loop.stop()
    rig.bus.flush()
    assert len(rig.approved) >= 5
    n = len(rig.approved)
    time.sleep(0.05)  # a time window of ten loop periods: a loop still running would approve within it
    rig.bus.flush()
    assert len(rig.approved) == n  # stopped: nothing more is published


@pytest.mark.parametrize(
    "bad",
    [
        dict(rate_hz=0.0),
        dict(falcon_stale_s=float("nan")),
        dict(robot_stale_s=-1.0),
        dict(valid_for_s=2.0),
        dict(button_mask=3),
        dict(input_mailbox=0),
        dict(max_verify_per_tick=10**6),
    ],
)
def test_bad_settings_are_refused_by_name(bad):
    with pytest.raises(LiveConfigError, match=next(iter(bad))):
        LiveConfig(**bad)


@pytest.mark.parametrize("flag, mode", [((), AlignMode.CATCH_UP), (("--align", "hold"), AlignMode.HOLD)])
def test_the_twin_node_starts_following_as_the_align_flag_says(flag, mode):
    """``--align hold``: the arm holds until the grip is still, then follows from there (no catch-up)."""
    import argparse

    from twin.cli import twin_node

    parser = argparse.ArgumentParser()
    twin_node.add_arguments(parser)
    config = twin_node.live_config(parser.parse_args(list(flag)))
    assert config.follow_config().align_mode is mode
    with pytest.raises(SystemExit):
        parser.parse_args(["--align", "sideways"])


def test_the_twin_node_refuses_an_unknown_target_stone_before_opening_the_bus(capsys, tmp_path, monkeypatch):
    from drivers.auth import write_key_file
    from twin.cli import main

    write_key_file(tmp_path / "k")
    monkeypatch.setenv("PCNL_KEY_FILE", str(tmp_path / "k"))
    assert main(["twin-node", "--stone", "stone_nowhere", "--duration-s", "0.1"]) == 2
    assert "stone_nowhere" in capsys.readouterr().err


def test_the_twin_node_refuses_to_run_without_a_deployment_key(capsys, monkeypatch):
    from twin.cli import main

    monkeypatch.delenv("PCNL_KEY_FILE", raising=False)
    assert main(["twin-node", "--duration-s", "0.1"]) == 2
    assert "no deployment key" in capsys.readouterr().err


# ----------------------------------------------------------------------------- the threat model


def _refused(inp) -> int:
    """Records an input refused, whichever rule caught them (dropped unverified, bad tag, or the guard)."""
    return (
        inp.foreign_dropped
        + inp.flood_dropped
        + inp.old_dropped
        + inp.decoder.rejected_total
        + inp.guard.rejected_total
    )


def _ready(rig, scene):
    """Both streams fresh, the arm at home: one tick approves."""
    rig.arm(scene.home_q)
    rig.falcon(tip_above_home(scene))
    assert rig.tick().approved is not None


def test_inputs_tagged_with_another_key_or_sent_by_another_identity_are_never_acted_on(rig, default_scene):
    _ready(rig, default_scene)
    n, base = len(rig.approved), rig.loop.q_base.copy()
    far = tip_above_home(default_scene) + np.array([0.0, 0.08, 0.0])
    msg = FalconState(tuple(DEFAULT_MAPPING.to_device(far)), tuple(far), (0.0,) * 3, 0, 0, 0, 7)
    for enc in (Encoder("falcon-driver", AuthKey.generate()), Encoder("operator", KEY)):
        rig.bus.publish(rig.keys.falcon_state, enc.encode(msg))
    rogue_arm = RobotState(0.0, tuple(base + 0.3), (0.0,) * 6, READY)
    rig.bus.publish(rig.keys.robot_state, Encoder("meca500-driver", AuthKey.generate()).encode(rogue_arm))
    rig.tick()
    assert _refused(rig.loop.falcon_in) == 2 and _refused(rig.loop.robot_in) == 1
    tip = default_scene.robot().tip(np.array(rig.approved[-1].q))
    assert np.linalg.norm(tip - far) > 0.07 and len(rig.approved) == n + 1  # it kept following the genuine grip


def test_a_robot_state_stamped_in_the_future_is_refused_and_never_rebases_the_mirror(rig, default_scene):
    _ready(rig, default_scene)
    forged = np.asarray(default_scene.home_q) + np.array([0.4, 0.2, 0, 0, 0, 0])
    rig.arm(forged, t_ns=time.monotonic_ns() + int(3e9))  # a genuine key holder with a clock 3 s ahead
    r = rig.tick()
    assert rig.loop.robot_in.guard.rejected == {"from_future": 1}
    assert r.blocked is None and np.max(np.abs(rig.loop.q_base - forged)) > 0.3


def test_records_that_arrive_while_a_late_tick_begins_are_judged_by_the_clock_after_they_arrived(rig, default_scene):
    """On a loaded machine the loop's thread can be descheduled for milliseconds between reading its
    clock and draining its inputs; the records that came meanwhile are genuine, not "from the future"."""
    _ready(rig, default_scene)
    t0 = time.monotonic_ns()
    reads = iter([t0])
    rig.loop.clock_ns = lambda: next(reads, t0 + 8_000_000)  # the tick starts at t0, the drain happens 8 ms later
    rig.arm(default_scene.home_q, t_ns=t0 + 6_000_000)
    rig.falcon(tip_above_home(default_scene), t_ns=t0 + 6_000_000)
    rig.arm(default_scene.home_q, t_ns=t0 + 8_000_000 + int(3e9))  # this one is from the future, whatever the drain
    rig.tick()
    assert rig.loop.robot_in.guard.rejected == {"from_future": 1}
    assert "from_future" not in rig.loop.falcon_in.guard.rejected
    assert rig.loop._robot.t_mono_ns == t0 + 6_000_000 and rig.loop._falcon.t_mono_ns == t0 + 6_000_000


def test_a_falcon_state_stamped_in_the_future_does_not_move_the_target(rig, default_scene):
    _ready(rig, default_scene)
    far = tip_above_home(default_scene) + np.array([0.0, 0.0, 0.086])
    rig.falcon(far, t_ns=time.monotonic_ns() + int(3e9))
    rig.tick()
    assert rig.loop.falcon_in.guard.rejected == {"from_future": 1}
    assert np.linalg.norm(np.asarray(rig.loop._falcon.message.position_workspace_m) - far) > 0.08


def test_a_press_from_an_old_record_is_never_processed(default_scene, safety_gate, world):
    rig = Rig(default_scene, safety_gate, world)
    port = np.asarray(default_scene.port.center_m)
    q_port = np.array(rig.loop.teleop.solver.solve_free(port, default_scene.home_q).q)
    rig.arm(q_port)
    rig.falcon(port)
    rig.tick()
    old = rig.falcon_enc.encode(
        FalconState(
            tuple(DEFAULT_MAPPING.to_device(port)), tuple(port), (0.0,) * 3, Buttons.CENTER, Buttons.CENTER, 0, 7
        ),
        time.monotonic_ns() - int(10e9),
    )
    rig.bus.publish(rig.keys.falcon_state, old)  # newer seq, but stamped 10 s before the last accepted record
    rig.arm(rig.approved[-1].q)
    rig.tick()
    assert rig.loop.falcon_in.old_dropped == 1  # too old to act on: dropped before it was even verified
    assert rig.loop.teleop.phase is Phase.FREE
    recent = rig.falcon_enc.encode(
        FalconState(
            tuple(DEFAULT_MAPPING.to_device(port)), tuple(port), (0.0,) * 3, Buttons.CENTER, Buttons.CENTER, 0, 7
        ),
        rig.loop._falcon.t_mono_ns - 1,
    )
    rig.bus.publish(rig.keys.falcon_state, recent)  # fresh, but stamped before the last accepted record
    rig.arm(rig.approved[-1].q)
    rig.tick()
    assert rig.loop.falcon_in.guard.rejected == {"stamp_backwards": 1}
    assert rig.loop.teleop.phase is Phase.FREE


def test_a_replayed_falcon_record_is_refused(rig, default_scene):
    rig.arm(default_scene.home_q)
    raw = rig.falcon_enc.encode(
        FalconState((0.0, 0.0, 0.125), tuple(tip_above_home(default_scene)), (0.0,) * 3, 0, 0, 0, 7)
    )
    rig.bus.publish(rig.keys.falcon_state, raw)
    rig.tick()
    rig.bus.publish(rig.keys.falcon_state, raw)
    rig.tick()
    assert rig.loop.falcon_in.guard.rejected == {"replayed": 1}


def test_a_second_falcon_session_is_refused_while_the_first_is_live_and_followed_once_it_is_gone(rig, default_scene):
    _ready(rig, default_scene)
    second = Encoder("falcon-driver", KEY)  # the same identity restarted (or a second process with the key)
    far = tip_above_home(default_scene) + np.array([0.0, 0.0, 0.05])
    msg = FalconState(tuple(DEFAULT_MAPPING.to_device(far)), tuple(far), (0.0,) * 3, 0, 0, 0, 7)
    now = time.monotonic_ns()
    rig.bus.publish(rig.keys.falcon_state, second.encode(msg, now))
    rig.arm(rig.approved[-1].q, t_ns=now)
    rig.tick(now)
    assert rig.loop.falcon_in.foreign_dropped == 1  # dropped on its header, before its tag was checked
    assert rig.loop._falcon.session_id == rig.falcon_enc.session_id
    later = now + int(2 * rig.loop.config.falcon_stale_s * 1e9)  # the first session has gone quiet
    rig.bus.publish(rig.keys.falcon_state, second.encode(msg, later))
    rig.arm(rig.approved[-1].q, t_ns=later)
    rig.tick(later)
    assert rig.loop._falcon.session_id == second.session_id
    assert "SESSION_CHANGED" in rig.kinds()


def test_the_twin_never_rebases_onto_an_unsafe_measured_pose_and_only_the_operator_clears_it(
    rig, default_scene, safety_gate
):
    unsafe = np.asarray(default_scene.home_q) + np.array([0.0, 0.6, 0.0, 0.0, 0.0, 0.0])  # tool into the phantom
    assert not safety_gate.check_pose(unsafe).ok
    rig.arm(unsafe)
    rig.falcon(tip_above_home(default_scene))
    r = rig.tick()
    assert r.blocked == "MEASURED_UNSAFE" and rig.approved == [] and len(rig.stops) == 1
    assert rig.loop.q_base is None or np.max(np.abs(rig.loop.q_base - unsafe)) > 0.1
    rig.arm(default_scene.home_q)  # back at a safe pose: still latched
    rig.falcon(tip_above_home(default_scene))
    assert rig.tick().blocked == "MEASURED_UNSAFE"
    rig.operator(OperatorOp.RESET_ERROR)
    rig.arm(default_scene.home_q)
    rig.falcon(tip_above_home(default_scene))
    assert rig.tick().approved is not None


def test_no_stop_is_sent_while_the_driver_waits_for_the_operator_so_a_resume_is_not_undone(rig, default_scene):
    rig.arm(default_scene.home_q, flags=READY & ~int(RobotFlags.ARMED))
    rig.falcon(tip_above_home(default_scene))
    for _ in range(5):
        assert rig.tick().blocked == "ROBOT_DISARMED"
    assert rig.stops == [] and rig.approved == []
    rig.arm(default_scene.home_q)  # the operator resumed
    rig.falcon(tip_above_home(default_scene))
    assert rig.tick().approved is not None


def test_stopping_the_loop_sends_a_stop(rig, default_scene):
    _ready(rig, default_scene)
    rig.loop.stop()
    rig.bus.flush()
    assert len(rig.stops) == 1


def test_a_flood_of_valid_records_costs_one_verification_and_the_newest_wins(rig, default_scene):
    _ready(rig, default_scene)
    target = tip_above_home(default_scene)
    inp = rig.loop.falcon_in
    accepted0 = inp.decoder.accepted
    for i in range(5000):  # 10x the device rate for a second, all before the next tick
        rig.falcon(target + np.array([0.0, 0.0, 1e-6 * i]))
    rig.arm(rig.approved[-1].q)
    rig.tick()
    assert inp.decoder.accepted - accepted0 == 1  # only the newest was even verified
    assert (
        inp.superseded == rig.loop.config.input_mailbox - 1
    )  # the mailbox kept the newest 64; the rest were overwritten
    assert rig.loop._falcon.message.position_workspace_m[2] == pytest.approx(target[2] + 1e-6 * 4999, abs=1e-12)


def test_a_flood_of_forged_records_in_the_live_session_costs_bounded_work_and_the_genuine_record_still_wins(
    rig, default_scene
):
    _ready(rig, default_scene)
    inp = rig.loop.falcon_in
    forger = Encoder("falcon-driver", AuthKey.generate())
    forger.session_id = rig.falcon_enc.session_id  # the live session's header, a tag it cannot make
    far = tip_above_home(default_scene) + np.array([0.0, 0.05, 0.0])
    forged = FalconState(tuple(DEFAULT_MAPPING.to_device(far)), tuple(far), (0.0,) * 3, 0, 0, 0, 7)
    rig.falcon(tip_above_home(default_scene))  # the genuine record, then a burst of forgeries after it
    for _ in range(20):
        rig.bus.publish(rig.keys.falcon_state, forger.encode(forged))
    rig.arm(rig.approved[-1].q)
    rig.tick()
    assert inp.decoder.rejected == {"bad_tag": 20} and rig.loop._falcon.session_id == rig.falcon_enc.session_id
    assert np.linalg.norm(np.asarray(rig.loop._falcon.message.position_workspace_m) - far) > 0.04
    for _ in range(1000):
        rig.bus.publish(rig.keys.falcon_state, forger.encode(forged))
    rig.tick()
    assert (
        inp.decoder.rejected["bad_tag"] == 20 + rig.loop.config.max_verify_per_tick
    )  # bounded: the rest dropped unverified
    assert inp.flood_dropped == rig.loop.config.input_mailbox - rig.loop.config.max_verify_per_tick


def test_a_flood_of_bad_operator_records_gives_one_event_per_interval(rig, default_scene):
    rig.arm(default_scene.home_q)
    rogue = Encoder("operator", AuthKey.generate())
    for _ in range(2000):
        rig.operator(OperatorOp.RESET_ERROR, rogue)
    rig.tick()
    rig.tick()
    assert rig.kinds().count("REJECTED_OPERATOR") == 1
    assert next(e for e in rig.events if e.kind == "REJECTED_OPERATOR").code == 2000


def test_the_twin_publishes_its_status_for_the_console(rig, default_scene):
    rig.arm(default_scene.home_q, flags=READY & ~int(RobotFlags.ARMED))
    rig.falcon(tip_above_home(default_scene))
    rig.tick()
    assert rig.status and rig.status[-1].blocked == "ROBOT_DISARMED" and "operator" in rig.status[-1].detail


# --------------------------------------------------------------------------- follow mode, clutch, scale, event-driven


class SimClock:
    """The loop's time for a test: records are stamped and ticks run on it, 2 ms a tick by default."""

    def __init__(self) -> None:
        self.ns = time.monotonic_ns()

    def advance(self, dt_s: float = 0.002) -> int:
        self.ns += int(round(dt_s * 1e9))
        return self.ns


def drive(rig, clock, grip, ticks, buttons=0, q0=None, dt_s=0.002):
    """``ticks`` ticks with the grip at ``grip`` (buttons held) and a perfect arm; the TickResults."""
    out = []
    for _ in range(ticks):
        t = clock.advance(dt_s)
        rig.arm(rig.approved[-1].q if rig.approved else q0, t_ns=t)
        rig.falcon(grip, pressed=buttons, t_ns=t)
        out.append(rig.tick(t))
    return out


def follow_kinds(rig) -> list[str]:
    return [k for k in rig.kinds() if k.startswith("FOLLOW_")]


def test_teleoperation_aligns_then_follows_the_grip_relative_to_the_hand_over(default_scene, safety_gate, world):
    rig, clock = Rig(default_scene, safety_gate, world), SimClock()
    robot, home = default_scene.robot(), np.asarray(default_scene.home_q)
    grip = tip_above_home(default_scene, 0.002)
    drive(rig, clock, grip, 5, q0=home)
    assert rig.loop.teleop.follow.state.name == "ALIGNING"  # catching up with the grip, not yet still long enough
    drive(rig, clock, grip, 60, q0=home)
    assert rig.loop.teleop.follow.state.name == "FOLLOWING"
    tip0 = robot.tip(np.array(rig.approved[-1].q))
    np.testing.assert_allclose(tip0, grip, atol=3e-4)  # the default alignment brought the tip to the grip
    drive(rig, clock, grip + [0.0, 0.003, 0.0], 100)
    np.testing.assert_allclose(robot.tip(np.array(rig.approved[-1].q)), tip0 + [0.0, 0.003, 0.0], atol=2e-4)
    drive(rig, clock, grip + [0.0, 0.003, 0.0], 1, dt_s=0.5)  # the next reports are due
    assert follow_kinds(rig)[:1] == ["FOLLOW_ALIGNING"] and "FOLLOW_FOLLOWING" in follow_kinds(rig)
    assert rig.status[-1].follow == "following" and rig.status[-1].scale == 1.0


def test_the_clutch_button_holds_the_arm_and_its_release_re_anchors_without_a_jump(default_scene, safety_gate, world):
    rig, clock = Rig(default_scene, safety_gate, world, clutch_mask=Buttons.FORWARD), SimClock()
    robot, home = default_scene.robot(), np.asarray(default_scene.home_q)
    grip = robot.tip(home)
    drive(rig, clock, grip, 60, q0=home)
    assert rig.loop.teleop.follow.state.name == "FOLLOWING"
    q_held = np.array(rig.approved[-1].q)
    drive(rig, clock, grip, 1, buttons=Buttons.FORWARD)
    n = len(rig.approved)
    for k in range(50):  # clutched: the grip goes 10 mm aside, the arm holds
        drive(rig, clock, grip + [0.0, 0.01 * k / 49, 0.0], 1, buttons=Buttons.FORWARD)
    assert rig.loop.teleop.follow.state.name == "CLUTCHED"
    assert all(np.allclose(a.q, q_held, atol=1e-9) for a in rig.approved[n:])  # held, and re-approved
    assert rig.loop.holds >= 50
    # while clutched: no field force (the stub field would give the tip), only the gentle hold toward the clutch point
    clutch_point = np.asarray(grip)
    f = np.array(rig.forces[-1].force_workspace_n)
    assert np.linalg.norm(f) <= rig.loop.config.clutch_hold_max_n + 1e-9 and f[1] < 0 and np.dot(f, clutch_point) < 1
    moved = grip + [0.0, 0.01, 0.0]
    drive(rig, clock, moved, 1)  # released
    assert rig.loop.teleop.follow.state.name == "FOLLOWING"
    np.testing.assert_allclose(rig.approved[-1].q, q_held, atol=1e-6)  # the first target is the tip: no jump
    drive(rig, clock, moved + [0.0, 0.0, 0.002], 60)
    np.testing.assert_allclose(robot.tip(np.array(rig.approved[-1].q)), robot.tip(q_held) + [0, 0, 0.002], atol=2e-4)
    assert rig.loop.teleop.phase is Phase.FREE  # the clutch is not the entry button


def test_the_entry_button_cannot_be_the_clutch():
    with pytest.raises(LiveConfigError, match="must not be the entry button"):
        LiveConfig(button_mask=Buttons.CENTER, clutch_mask=Buttons.CENTER)


@pytest.mark.parametrize(
    "bad",
    [
        dict(scale=2.5),
        dict(scale=0.05),
        dict(clutch_mask=3),
        dict(align_mode="sideways"),
        dict(min_tick_interval_s=0.1),
    ],
)
def test_bad_follow_settings_are_refused_by_name(bad):
    with pytest.raises(LiveConfigError, match=next(iter(bad)).split("_")[0]):
        LiveConfig(**bad)


def test_the_operators_scale_is_refused_while_following_and_applied_while_clutched(default_scene, safety_gate, world):
    rig, clock = Rig(default_scene, safety_gate, world), SimClock()
    robot, home = default_scene.robot(), np.asarray(default_scene.home_q)
    grip = robot.tip(home)
    drive(rig, clock, grip, 60, q0=home)
    assert rig.loop.teleop.follow.state.name == "FOLLOWING"

    def set_scale(value: float) -> None:
        cmd = OperatorCommand(int(OperatorOp.SET_SCALE), "pytest", value)
        rig.bus.publish(rig.keys.robot_operator, rig.operator_enc.encode(cmd))

    set_scale(0.5)
    drive(rig, clock, grip, 1)
    refused = [e for e in rig.events if e.kind == "SCALE_REFUSED"]
    assert refused and "FOLLOWING" in refused[-1].text and rig.loop.teleop.follow.scale == 1.0
    drive(rig, clock, grip, 1, buttons=Buttons.FORWARD)
    set_scale(0.5)
    drive(rig, clock, grip, 1, buttons=Buttons.FORWARD)
    assert [e.kind for e in rig.events].count("SCALE_SET") == 1 and rig.loop.teleop.follow.scale == 0.5
    set_scale(7.0)
    drive(rig, clock, grip, 1, buttons=Buttons.FORWARD)
    assert "[0.1, 2]" in [e for e in rig.events if e.kind == "SCALE_REFUSED"][-1].text
    drive(rig, clock, grip, 1)  # released: re-anchored at 0.5
    tip0 = robot.tip(np.array(rig.approved[-1].q))
    drive(rig, clock, grip + [0.0, 0.004, 0.0], 60)
    np.testing.assert_allclose(robot.tip(np.array(rig.approved[-1].q)), tip0 + [0.0, 0.002, 0.0], atol=2e-4)
    drive(rig, clock, grip + [0.0, 0.004, 0.0], 1, dt_s=0.5)
    assert rig.status[-1].scale == 0.5


def test_a_block_disables_the_follow_mode_and_a_latch_faults_it_until_the_operator_resets(
    default_scene, safety_gate, world
):
    rig, clock = Rig(default_scene, safety_gate, world), SimClock()
    home = np.asarray(default_scene.home_q)
    grip = default_scene.robot().tip(home)
    drive(rig, clock, grip, 60, q0=home)
    follow = rig.loop.teleop.follow
    assert follow.state.name == "FOLLOWING"
    t = clock.advance()
    rig.arm(home, t_ns=t)
    rig.falcon(grip, homing=3, t_ns=t)
    assert rig.tick(t).blocked == "FALCON_NOT_HOMED" and follow.state.name == "DISABLED"
    drive(rig, clock, grip, 1)
    assert follow.state.name == "ALIGNING"  # enabled again: the grip must be still (and aligned) to follow
    t = clock.advance()
    rig.arm(home + 0.2, t_ns=t)  # the measured arm far from the approved command
    rig.falcon(grip, t_ns=t)
    assert rig.tick(t).blocked == "DIVERGED" and follow.state.name == "FAULT"
    assert follow_kinds(rig)[-1] == "FOLLOW_FAULT"  # at once, never held back
    rig.arm(home, t_ns=clock.advance())
    rig.operator(OperatorOp.RESET_ERROR)
    drive(rig, clock, grip, 1, q0=home)
    assert follow.state.name == "ALIGNING"  # FAULT -> DISABLED by the reset, then enabled


def test_follow_events_are_rate_limited_and_count_what_they_held_back(default_scene, safety_gate, world):
    rig, clock = Rig(default_scene, safety_gate, world), SimClock()
    home = np.asarray(default_scene.home_q)
    grip = default_scene.robot().tip(home)
    drive(rig, clock, grip, 60, q0=home)
    n0 = len(follow_kinds(rig))
    for _ in range(20):  # the clutch flickers: 40 changes in 80 ms
        drive(rig, clock, grip, 1, buttons=Buttons.FORWARD)
        drive(rig, clock, grip, 1)
    drive(rig, clock, grip, 1, dt_s=0.5)
    new = [e for e in rig.events if e.kind.startswith("FOLLOW_")][n0:]
    assert 1 <= len(new) <= 2 and new[-1].code > 1 and "changes since the last report" in new[-1].text


def test_a_tick_sooner_than_the_period_gets_a_proportionally_smaller_step(default_scene, safety_gate, world):
    """Event-driven ticks come at any time: the tip's speed cap holds per second, not per tick."""
    rig, clock = Rig(default_scene, safety_gate, world), SimClock()
    robot, home = default_scene.robot(), np.asarray(default_scene.home_q)
    drive(rig, clock, robot.tip(home), 60, q0=home)
    tips = [robot.tip(np.array(rig.approved[-1].q))]
    for _ in range(20):
        drive(rig, clock, robot.tip(home) + [0.0, 0.0, 0.02], 1, dt_s=0.001)
        tips.append(robot.tip(np.array(rig.approved[-1].q)))
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert steps.max() <= rig.loop.teleop.max_tip_speed_m_s * 0.001 + 2e-6
    assert steps.min() > 0.5 * rig.loop.teleop.max_tip_speed_m_s * 0.001  # it does move


def held_second_event_tick(default_scene, safety_gate, world, burst: int):
    """A 2 Hz loop (the clock alone ticks twice a second): one sample, then a second one whose event tick
    is held (a tick observer) while ``burst`` more samples arrive, then released. Returns the rig and the
    clock ticks counted at the release."""
    rig = Rig(default_scene, safety_gate, world, rate_hz=2.0, verdict_rate_hz=2.0)
    home = np.asarray(default_scene.home_q)
    grip = default_scene.robot().tip(home)
    in_tick, release = threading.Event(), threading.Event()

    def observer(report) -> None:  # holds the loop's second event tick until the test has sent its burst
        if rig.loop.event_ticks == 2 and not release.is_set():
            in_tick.set()
            release.wait(10.0)

    rig.loop.add_tick_observer(observer)
    rig.arm(home)
    rig.loop.start()
    try:
        rig.falcon(grip)
        assert wait_for(lambda: rig.loop.event_ticks >= 1), rig.loop.stats()

        def second() -> bool:  # a sample that lands just as a tick clears its wake is served by that tick: resend
            if rig.loop.event_ticks < 2:
                rig.arm(home)
                rig.falcon(grip)
            return in_tick.wait(0.005)

        assert wait_for(second), rig.loop.stats()
        for _ in range(burst):
            rig.falcon(grip)
        rig.bus.flush()
        clock_ticks = rig.loop.clock_ticks
        release.set()
    except BaseException:
        release.set()
        rig.loop.stop()
        raise
    return rig, clock_ticks


def test_a_new_falcon_sample_wakes_the_loop_and_at_most_one_tick_is_pending(default_scene, safety_gate, world):
    """A tick that follows a sample is an event tick, not a clock tick. A burst that arrives while a tick
    runs leaves one pending tick; the rest is counted as superseded."""
    rig, _ = held_second_event_tick(default_scene, safety_gate, world, burst=5)
    try:
        assert wait_for(lambda: rig.loop.event_ticks >= 3), rig.loop.stats()
    finally:
        rig.loop.stop()
    stats = rig.loop.stats()
    assert stats["wakes_superseded"] >= 4, stats  # one pending tick for the whole burst
    assert stats["event_ticks"] == 3 and stats["wake_backoffs"] == 0, stats


def test_a_flood_of_samples_cannot_make_the_loop_tick_faster_than_its_clock(default_scene, safety_gate, world):
    rig, clock_ticks = held_second_event_tick(default_scene, safety_gate, world, burst=50)
    try:
        assert wait_for(lambda: rig.loop.clock_ticks > clock_ticks), rig.loop.stats()
    finally:
        rig.loop.stop()
    stats = rig.loop.stats()
    assert stats["wake_backoffs"] == 1 and stats["event_ticks"] == 2, stats  # the next tick came on the clock


def test_during_a_flood_no_python_runs_per_sample_and_the_wake_comes_back_after_it(default_scene, safety_gate, world):
    """A flood has the wake subscription undeclared (the bus thread then runs no Python per record, and
    takes no GIL from the loop); the loop ticks on its clock and still sees the flood in its mailbox;
    once the stream is back to its rate a sample wakes the loop again."""
    rig = Rig(default_scene, safety_gate, world, rate_hz=200.0)
    grip = tip_above_home(default_scene)
    rig.arm(default_scene.home_q)
    rig.loop.start()
    try:
        assert wait_for(lambda: rig.loop.ticks >= 2)
        for _ in range(40):  # a burst of samples between two ticks
            rig.falcon(grip)
        assert wait_for(lambda: rig.loop.wake_detaches == 1), rig.loop.stats()
        rig.bus.flush()
        wakes = rig.loop.wakes
        for _ in range(3):  # the flood goes on: the mailbox shows it, no callback runs
            ticks = rig.loop.ticks
            for _ in range(40):
                rig.falcon(grip)
            rig.bus.flush()
            assert wait_for(lambda ticks=ticks: rig.loop.ticks > ticks + 1)
        assert rig.loop.wakes == wakes
        assert rig.loop.wake_detaches == 1  # one backoff for the whole flood
        event_ticks = rig.loop.event_ticks

        def paced_samples_wake_it_again() -> bool:
            rig.arm(rig.approved[-1].q if rig.approved else default_scene.home_q)
            rig.falcon(grip)  # one sample at a time, at the stream's own pace
            return rig.loop.event_ticks > event_ticks

        assert wait_for(paced_samples_wake_it_again), rig.loop.stats()
        assert rig.loop.wakes > wakes
    finally:
        rig.loop.stop()


def wait_for(predicate, timeout_s: float = 10.0) -> bool:
    """Wait on a condition (polled), with a timeout; True if it held."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return bool(predicate())


def test_clock_only_never_wakes_on_samples(default_scene, safety_gate, world):
    rig = Rig(default_scene, safety_gate, world, event_driven=False, rate_hz=200.0)
    rig.arm(default_scene.home_q)
    rig.loop.start()
    try:
        for _ in range(5):
            rig.falcon(tip_above_home(default_scene))
        assert wait_for(lambda: rig.loop.clock_ticks >= 3)
    finally:
        rig.loop.stop()
    assert rig.loop.wakes == 0 and rig.loop.event_ticks == 0


def test_the_console_sets_the_scale_and_the_twin_answers(default_scene, safety_gate, world):
    from twin.console import ConsoleError, OperatorConsole

    rig = Rig(default_scene, safety_gate, world)
    console = OperatorConsole(rig.bus, KEY, rig.keys, name="operator")
    rig.loop.start()  # no robot state: blocked, the follow mode DISABLED, so the scale may change
    try:
        result = console.set_scale(0.5, timeout_s=10.0)
        assert result.ok and result.kind == "SCALE_SET" and "0.5" in result.text
        with pytest.raises(ConsoleError, match=r"\[0.1, 2\]"):
            console.set_scale(2.5)
    finally:
        rig.loop.stop()
    assert rig.loop.teleop.follow.scale == 0.5


def test_the_operator_command_line_takes_a_value_for_scale_only(capsys):
    from twin.cli import main

    assert main(["operator", "scale"]) == 2
    assert main(["operator", "reset", "0.5"]) == 2
    assert "'scale' takes one value" in capsys.readouterr().err


def test_a_grip_beyond_the_arms_reach_keeps_the_arm_moving_along_the_edge_and_says_so_once_an_interval(
    rig, default_scene
):
    """The grip 20 cm above the home tip, out of the arm's reach with a vertical tool: the twin keeps
    approving motion (the tip slides along the reach limit, twin.teleop) instead of stretching the arm
    into holds, counts the ticks at the edge and reports them as REACH_LIMIT once an interval."""
    from ik.kinematics import wrist_reach_m

    q = np.asarray(default_scene.home_q)
    t0 = time.monotonic_ns()
    ticks = 900  # 1.8 s: the tip rises at 50 mm/s and meets the edge on the way
    for i in range(ticks):
        t = t0 + i * 2_000_000
        rig.arm(q, flags=READY | int(RobotFlags.MOTION_ENABLED), t_ns=t)
        rig.falcon(tip_above_home(default_scene, 0.2), t_ns=t)
        rig.tick(t)
        q = np.asarray(rig.approved[-1].q)  # a perfect arm
    assert len(rig.approved) == ticks and wrist_reach_m(q.tolist()) <= rig.loop.teleop.reach_limit_m + 1e-6
    assert rig.loop.stats()["holds"] == 0  # every tick a gated step of the teleoperation, none a hold
    reports = [e for e in rig.events if e.kind == "REACH_LIMIT"]
    at_edge = rig.loop.stats()["reach_limited"]
    assert at_edge > 100 and 1 <= len(reports) <= at_edge * 0.002 / rig.loop.config.event_interval_s + 1
    assert reports[0].text.startswith("the tool is at the edge of the arm's reach; it slides along it; ")
    assert rig.loop.stats()["ik_failures"] == 0


@pytest.mark.parametrize("haptics_at", ["falcon", "twin"])
def test_a_grip_beyond_the_arms_reach_feels_a_wall_pushing_it_back_and_none_within_it(
    default_scene, safety_gate, world, haptics_at
):
    """The force record carries the reach's wall (twin.teleop.reach_wall_force): zero while the grip asks
    for tips within the reach; beyond it, toward the shoulder, at most REACH_WALL_MAX_N. With the field
    rendered at the Falcon it is the record's whole content; rendered by the twin it is added to the field's
    force (the stub field's force is the measured tip: subtracted here)."""
    from ik.kinematics import SHOULDER_M, wrist_centre
    from twin.teleop import REACH_WALL_MAX_N

    if haptics_at == "falcon":
        rig = falcon_rendered_rig(default_scene, safety_gate, world)
    else:
        rig = Rig(default_scene, safety_gate, world)
    robot = default_scene.robot()

    def drive(height_m, ticks, q):
        walls = []
        for _ in range(ticks):
            rig.arm(q)
            rig.falcon(tip_above_home(default_scene, height_m))
            rig.tick()
            field = robot.tip(q) if haptics_at == "twin" else np.zeros(3)  # the stub's force: the measured tip
            walls.append(np.asarray(rig.forces[-1].force_workspace_n) - field)
            q = np.asarray(rig.approved[-1].q)
        return q, walls

    q, walls = drive(0.002, 50, np.asarray(default_scene.home_q))
    assert rig.loop.stage is Stage.TELEOP and np.max(np.abs(walls[5:])) < 1e-12  # (from the first teleop ticks)
    q, walls = drive(0.2, 900, q)
    wall = walls[-1]
    assert np.linalg.norm(wall) == pytest.approx(REACH_WALL_MAX_N, rel=1e-9)  # 0.1 m beyond: saturated
    q_before = np.asarray(rig.approved[-2].q)  # the tick's teleoperation started from it
    grip = tip_above_home(default_scene, 0.2)  # ALIGNING: where the grip asks for the tip
    expected_wrist = np.asarray(wrist_centre(q_before.tolist())) + grip - robot.tip(q_before)
    outward = expected_wrist - np.asarray(SHOULDER_M)
    assert float(np.dot(wall, outward)) < -0.999 * np.linalg.norm(wall) * np.linalg.norm(outward)  # straight back
    rig.loop.stop()


def test_a_tip_the_tool_cannot_reach_holds_the_arm_and_says_so_once_an_interval(rig, default_scene):
    """An IK step that does not converge requests nothing (the arm holds), is counted, and is reported
    as IK_FAILED at most once per event interval, with the count and what the solver got to."""
    import dataclasses

    solver = rig.loop.teleop.solver
    real = solver.solve_free

    def failing(*args, **kw):
        return dataclasses.replace(real(*args, **kw), converged=False, tip_error=0.0123)

    solver.solve_free = failing
    home = np.asarray(default_scene.home_q)
    t0 = time.monotonic_ns()
    for i in range(50):  # 0.1 s of ticks, inside one 0.2 s event interval
        t = t0 + i * 2_000_000
        rig.arm(home, flags=READY | int(RobotFlags.MOTION_ENABLED), t_ns=t)
        rig.falcon(tip_above_home(default_scene, 0.01), t_ns=t)
        rig.tick(t)
    assert rig.approved and all(np.array_equal(a.q, home) for a in rig.approved)  # held where it was
    reports = [e for e in rig.events if e.kind == "IK_FAILED"]
    assert len(reports) == 1 and "tip error 12.30 mm, constraint" in reports[0].text
    assert reports[0].text.endswith("arm held; 1 tick(s) since the last report")  # the whole sentence fits
    assert rig.loop.stats()["ik_failures"] == 50
    t = t0 + 60 * 2_000_000  # the next interval: the count since the last report
    rig.arm(home, flags=READY | int(RobotFlags.MOTION_ENABLED), t_ns=t + 400_000_000)
    rig.falcon(tip_above_home(default_scene, 0.01), t_ns=t + 400_000_000)
    rig.tick(t + 400_000_000)
    reports = [e for e in rig.events if e.kind == "IK_FAILED"]
    assert len(reports) == 2 and reports[1].text.endswith("; 50 tick(s) since the last report")
