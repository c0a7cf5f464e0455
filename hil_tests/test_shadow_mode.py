"""Shadow mode end to end: Falcon (mock) -> twin node -> Meca500 driver -> mock Meca500, over Zenoh.

Each node is its own process on loopback (:class:`twin.rig.ShadowRig`): ``pcnl-twin mock-meca500``
(with its fault port, from which the mock's own motion record is read), ``pcnl-twin meca500-driver``
(it activates and homes the robot at start, then waits halted for the operator; it moves the arm
only on fresh approvals of the twin's armed session), ``pcnl-twin falcon-driver --mock --grip
scripted --hand-path waypoints`` and ``pcnl-twin twin-node``, all with a deployment key made for
the run. This process listens and is the operator (it re-arms the driver).

The phases are separate tests on one module-scoped rig, in order, so a failure names its phase.

Start procedure (documented in twin/live.py): the mock starts at q = 0; once the Falcon is
homed and the robot state is fresh, the twin approves a gate-checked joint move to the scene's
``home_q`` at 0.5 rad/s, then teleoperation starts. The scripted grip (workspace frame, seconds
after the Falcon's homing gesture) rests at P_FOLLOW (the tip must follow it), rises beyond the
arm's reach (the tool must slide along the edge, the grip feel the wall), dives at a point
inside the colon through the skin away from the port (the gate must hold the arm outside), goes
back over the port where a CENTER press engages the RCM, pushes 90 mm straight in (the tool goes
in through the sheath until the gate stops it), then pulls out; the twin is killed on the way out.

Zenoh topology: peers without gossip do not forward, so every pair that talks is connected
directly: the test listens on E0, the twin listens on E1 and connects to E0, the Falcon and the
Meca500 drivers connect to both.

The rig is :func:`hil_tests.conftest.shadow_run` (shared with ``test_recording.py`` and
``test_clutch.py``), here with the Falcon started by phase 2; the mock Falcon's homing gesture starts
at 1.5 s of mock time (:data:`hil_tests.conftest.HOMING_START_S`, why there).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from drivers.wire import GuidanceMode
from hil_tests.conftest import scripted_grip, shadow_run
from twin.meshtools import inside, segment_crossings
from twin.rig import PYTHON, free_tcp_port, wait_for_port, wait_until
from twin.scene import load_scene

pytestmark = pytest.mark.hil

T = 20.0  # seconds: the timeout of every wait in this module
P_FOLLOW = (0.17, 0.0, 0.18)  # above the phantom, 38 mm from the tip at home
P_HIGH = (0.17, 0.0, 0.28)  # 110 mm above the home tip: beyond the arm's reach with a vertical tool
P_NOGO = (0.235, 0.0, 0.075)  # inside the colon (and under the skin, away from the port)
PORT = load_scene().port  # the one source of the port (base frame): the grip's path goes through it


def _along_port_axis(depth_m: float) -> tuple[float, float, float]:
    """The point ``depth_m`` into the body along the port's axis from its centre (< 0: outside)."""
    return tuple(float(v) for v in PORT.center_m + depth_m * PORT.axis)


P_ABOVE_PORT = _along_port_axis(-0.025)
P_PORT = _along_port_axis(0.0)  # the scene's port centre (the entry point on the skin)
P_DEEP = _along_port_axis(0.090)  # straight down through the port, 90 mm in: past what the gate allows
P_OUT = _along_port_axis(-0.060)  # back out along the shaft
SKIN_TOLERANCE_M = 2e-4  # the gate lets the tip touch the skin (touching is not crossing)
PRESS_S = 22.0  # waypoint time of the CENTER press, with the grip held at the port
WAYPOINTS = [
    (0.0, P_FOLLOW),
    (10.0, P_FOLLOW),
    (11.0, P_HIGH),
    (13.0, P_HIGH),
    (15.0, P_NOGO),
    (17.0, P_NOGO),
    (18.5, P_ABOVE_PORT),
    (19.5, P_PORT),
    (23.0, P_PORT),
    (25.0, P_DEEP),
    (28.0, P_DEEP),
    (31.0, P_OUT),
]


@pytest.fixture(scope="module")
def scene():
    from twin.scene import load_scene

    return load_scene()


@pytest.fixture(scope="module")
def shadow(tmp_path_factory):
    """The module's run (the Falcon is started by phase 2); ``shadow.handed``: what a phase hands on."""
    grip = scripted_grip(WAYPOINTS, presses=[("CENTER", PRESS_S, 0.3)], duration_s=90.0)
    with shadow_run(tmp_path_factory.mktemp("shadow"), grip, start_falcon=False, timeout_s=T) as run:
        yield run


def inside_mesh(mesh, pts: np.ndarray) -> np.ndarray:
    """twin.meshtools.inside, run only on the points inside the mesh's bounding box (the rest are outside)."""
    lo, hi = mesh.bounds
    near = np.all((pts >= lo) & (pts <= hi), axis=1)
    out = np.zeros(len(pts), dtype=bool)
    if near.any():
        out[near] = inside(mesh, pts[near])
    return out


def tool_points(robot, qs, n: int = 16) -> np.ndarray:
    """(len(qs) * n, 3) points along the tool shaft, frame-6 origin to tip (the shaft is straight)."""
    a = np.array([robot.flange(q)[:3, 3] for q in qs])
    b = np.array([robot.tip(q) for q in qs])
    s = np.linspace(0.0, 1.0, n)[None, :, None]
    return (a[:, None, :] + s * (b - a)[:, None, :]).reshape(-1, 3)


def test_1_without_a_falcon_nothing_is_approved_and_the_arm_does_not_move(shadow):
    rig = shadow.rig
    rig.wait(lambda: "BLOCKED:NO_FALCON_STATE" in rig.events("twin_event"), "the twin blocked for want of a Falcon", T)
    t_quiet = time.monotonic()
    rig.wait(lambda: len(rig.motion_record(t_quiet)) > 100, "100 samples of the mock's motion record", T)
    quiet = rig.motion_record(t_quiet)
    assert all(np.array_equal(q, quiet[0][1]) for _, q in quiet)
    assert [r for _, r in rig.get("approved") if r.message.action == 1] == []


def test_2_the_driver_waits_for_the_operator_then_the_twin_homes_the_arm_and_the_tip_follows_the_grip(shadow):
    rig = shadow.rig
    shadow.start_falcon()
    t_start = shadow.t_falcon
    rig.wait(
        lambda: "BLOCKED:ROBOT_DISARMED" in rig.events("twin_event"), "the twin waiting for the operator's resume", T
    )
    assert rig.motion_record(t_start)[-1][1].tolist() == rig.motion_record(t_start)[0][1].tolist()
    rig.arm()
    shadow.wait(lambda: "STAGE_TELEOP" in rig.events("twin_event"), "teleoperation after the homing move")
    follow = np.array(P_FOLLOW)
    shadow.wait(lambda: np.linalg.norm(shadow.tip() - follow) < 1.5e-3, "the tip at the grip")
    print(f"tip at the grip {time.monotonic() - t_start:.1f} s after the Falcon started")
    assert shadow.falcon_at(follow), "the grip had already left P_FOLLOW: the follow check proves nothing"


def test_2b_the_falcon_driver_renders_the_twins_field_itself(shadow):
    """Haptics beside the Falcon: the twin names its field by hash, the Falcon driver finds and loads
    that very field (by hash, from this machine's cache) and is told to render it while the trainee drives."""
    rig = shadow.rig
    shadow.wait(lambda: "GUIDANCE_FIELD_LOADED" in rig.events("falcon_event"), "the Falcon driver loading the field")
    shadow.wait(
        lambda: any(g.message.mode == GuidanceMode.FIELD for _, g in rig.get("guidance")), "guidance on at the Falcon"
    )
    bad = {"GUIDANCE_FIELD_UNKNOWN", "GUIDANCE_FIELD_MISMATCH", "GUIDANCE_FAILED"} & set(rig.events("falcon_event"))
    assert not bad, bad


def test_2c_a_grip_beyond_the_arms_reach_slides_the_tool_along_the_edge_and_feels_a_wall(shadow):
    """The grip 110 mm above the home tip: the arm rises to the edge of its reach and keeps moving along it
    (no IK_FAILED hold, no stretched arm), the twin says REACH_LIMIT, and the force record pushes the grip
    back toward the shoulder (the reach's wall, summed with the field by the Falcon driver)."""
    from ik.kinematics import ELBOW_STRETCH_Q3_RAD
    from twin.teleop import ELBOW_MARGIN_RAD

    rig = shadow.rig
    high = np.array(P_HIGH)
    shadow.wait(lambda: shadow.falcon_at(high), "the grip beyond the reach")
    t_high = time.monotonic()
    shadow.wait(lambda: "REACH_LIMIT" in rig.events("twin_event", t_high - 1.0), "the twin at the edge of the reach")
    shadow.wait(
        lambda: any(f.message.force_workspace_n[2] < -0.5 for _, f in rig.get("force", t_high)),
        "a force pushing the grip back down",
    )
    shadow.wait(lambda: time.monotonic() - t_high > 1.0, "a second of the grip beyond the reach")
    assert shadow.falcon_at(high), "the grip had already left: the check proves nothing"
    assert "IK_FAILED" not in rig.events("twin_event", t_high - 1.0)
    qs = np.array([q for _, q in rig.motion_record(t_high)])
    assert np.min(qs[:, 2] - ELBOW_STRETCH_Q3_RAD) > ELBOW_MARGIN_RAD - 0.02  # the elbow never near the stretch
    tip = shadow.tip()
    assert tip[2] > P_FOLLOW[2] + 0.02 and np.linalg.norm(tip - high) > 0.03  # risen to the edge, not beyond it


def test_3_a_grip_in_the_colon_is_rejected_by_the_gate_and_the_arm_is_held_outside(shadow):
    rig = shadow.rig
    nogo = np.array(P_NOGO)
    shadow.wait(lambda: shadow.falcon_at(nogo), "the grip in the colon")
    shadow.wait(lambda: any(not v.message.ok for _, v in rig.get("verdict")), "a gate rejection")
    t_held = time.monotonic()
    shadow.wait(lambda: time.monotonic() - t_held > 1.0, "a second of the grip in the colon")
    assert np.linalg.norm(shadow.tip() - nogo) > 0.03


def test_4_at_the_port_the_button_engages_the_rcm_and_the_gate_stops_the_insertion(shadow, scene):
    rig = shadow.rig
    port = np.asarray(scene.port.center_m)
    shadow.wait(rig.rcm_engaged, "the RCM engaged by the button at the port")
    deep = np.array(P_DEEP)
    shadow.wait(lambda: shadow.falcon_at(deep), "the grip deep")
    n_verdicts = len(rig.get("verdict"))
    shadow.wait(
        lambda: any(not v.message.ok for _, v in rig.get("verdict")[n_verdicts:]), "a gate rejection in the body"
    )
    t_in = time.monotonic()
    shadow.wait(lambda: time.monotonic() - t_in > 0.5, "half a second held in the body")
    tip_in = shadow.tip()
    assert port[2] - tip_in[2] > 0.03, "the tool did not go in through the port"
    assert np.linalg.norm(tip_in - deep) > 0.005, "the arm went where the gate forbids"


def test_5_the_twin_killed_while_the_arm_moves_out_stops_the_arm(shadow):
    rig = shadow.rig
    deep = np.array(P_DEEP)
    shadow.wait(lambda: not shadow.falcon_at(deep, 0.01) and rig.arm_moving(), "the arm moving out")
    print(f"twin killed {time.monotonic() - shadow.t_falcon:.1f} s after the Falcon started")
    rig.nodes["twin-node"].kill()
    shadow.handed["t_kill"] = t_kill = time.monotonic()
    rig.wait(lambda: "STALE_COMMAND" in rig.events("robot_event", t_kill), "the driver's stale-stream stop", T)
    rig.wait(
        lambda: (r := rig.motion_record(t_kill + 0.6)) and r[-1][0] - r[0][0] > 0.3, "0.3 s of record after the stop", T
    )
    print(f"operator recoveries during the run: {shadow.recoveries}")
    after = [q for _, q in rig.motion_record(t_kill + 0.6)]
    assert len(after) > 100 and all(np.array_equal(q, after[0]) for q in after), (
        "the arm kept moving after the twin died"
    )
    assert np.linalg.norm(shadow.robot.tip(after[0]) - np.array(P_OUT)) > 0.01  # it never got there
    moves = [r for _, r in rig.get("approved") if r.message.action == 1]
    assert np.max(np.abs(after[0] - np.array(moves[-1].message.q))) < 0.02  # it ended where the twin last approved
    assert len({r.sender_id for r in moves}) == 1


def test_6_no_pose_the_arm_took_put_the_tool_into_a_nogo_structure_or_outside_the_port(shadow, scene):
    """Judged on every distinct pose the mock took, with the scene meshes: no tool point in a no-go
    structure or under the table; the shaft under the skin only through the port."""
    rig, robot = shadow.rig, shadow.robot
    assert "t_kill" in shadow.handed, "the run did not get to its end"
    port = np.asarray(scene.port.center_m)
    record = rig.motion_record(shadow.t_falcon)
    shadow.close()  # the run is over: what follows judges what it left, with the machine to itself
    qs = list(np.unique(np.array([q for _, q in record]), axis=0))
    pts = tool_points(robot, qs)
    assert pts[:, 2].min() > scene.table_top_z_m
    for name, mesh in scene.nogo.items():
        assert not inside_mesh(mesh.mesh, pts).any(), f"the tool entered {name}"
    tips = np.array([robot.tip(q) for q in qs])
    under = inside_mesh(scene.tissue.mesh, tips + np.array([0.0, 0.0, SKIN_TOLERANCE_M]))
    assert under.any(), "the tool never went under the skin: the port leg proves nothing"
    for q, tip in zip(np.array(qs)[under], tips[under], strict=True):
        crossings = segment_crossings(scene.tissue.mesh, robot.flange(q)[:3, 3], tip)
        assert crossings, "the tip is under the skin but the shaft does not cross it"
        entry = crossings[0].point
        assert np.linalg.norm(entry - port) <= scene.port.radius_m, (
            f"the shaft crossed the skin {np.linalg.norm(entry - port) * 1e3:.1f} mm from the port"
        )
    reasons = {c for _, v in rig.get("verdict") if not v.message.ok for c in v.message.reasons.split(",")}
    assert "TOOL_OUTSIDE_PORT" in reasons or "COLLISION_PHANTOM" in reasons, reasons
    print(f"rejection reasons published: {sorted(reasons)}; {int(under.sum())} poses under the skin")


def test_the_twin_node_exits_cleanly_on_sigterm_and_at_its_duration(spawn_node, tmp_path):
    """Alone (no robot, no Falcon): it publishes nothing for motion; SIGTERM or --duration-s ends it with 0."""
    from drivers.auth import write_key_file

    write_key_file(tmp_path / "k")
    cli = [
        PYTHON,
        "-m",
        "twin.cli",
        "twin-node",
        "--no-record",
        "--no-haptics",
        "--prefix",
        "exittest",
        "--key-file",
        str(tmp_path / "k"),
    ]
    p1, p2 = free_tcp_port(), free_tcp_port()
    by_signal = spawn_node(
        cli + ["--listen", f"tcp/127.0.0.1:{p1}", "--stats-json", str(tmp_path / "s1.json")], name="twin-sigterm"
    )
    by_time = spawn_node(
        cli + ["--listen", f"tcp/127.0.0.1:{p2}", "--duration-s", "1.0", "--stats-json", str(tmp_path / "s2.json")],
        name="twin-duration",
    )
    wait_for_port(p1, 60.0)
    wait_until(lambda: "twin-node: running" in by_signal.log(), T, "the twin node running")
    by_signal.proc.terminate()
    assert by_signal.proc.wait(timeout=T) == 0, by_signal.log()
    assert by_time.proc.wait(timeout=60.0) == 0, by_time.log()
    for name in ("s1.json", "s2.json"):
        stats = json.loads((tmp_path / name).read_text())
        assert stats["approvals"] == 0 and stats["stage"] == "waiting"
    assert json.loads((tmp_path / "s2.json").read_text())["ticks"] > 0  # it ran its second of ticks
