"""The gate's shortcuts change no verdict: the gate against its reference (``SafetyGate(..., reference=True)``).

The fast gate skips fcl calls that a cheaper exact bound proves unnecessary (the solid separation bounds of
``twin.gate.parts.solid_segment_gap``, the per-structure no-go boxes) and skips the robot's contact checks
altogether while a separation certificate from an earlier configuration still holds (``_robot_contacts``).
The reference takes none of these. Both judge the same fuzzed steps, poses and limited steps near the port,
the stones, the no-go structures, the table and the robot itself, in sequences (the certificate carries
over from one call to the next) and around the boundaries where a verdict flips; every verdict must be
equal: ok, every reason's code and sentence, the clearance, the kidney angle and the samples checked.
A session recorded through the reference replays exactly through a fresh (fast) gate too.
"""

from __future__ import annotations

import math

import fcl
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.gate import SafetyGate
from twin.gate.parts import solid_segment_gap
from unit_tests.gate_support import approach, port_to_stone_path, scene_solver

RNG_SEED = 20261216


@pytest.fixture(scope="module")
def reference_gate(default_scene):
    return SafetyGate(default_scene, reference=True)


@pytest.fixture(scope="module")
def fast_gate(default_scene):
    return SafetyGate(default_scene)


@pytest.fixture(scope="module")
def solver(default_scene):
    return scene_solver(default_scene)


def same_verdict(a, b) -> bool:
    def num(x, y):
        return (x is None and y is None) or (
            x is not None and y is not None and (x == y or (math.isnan(x) and math.isnan(y)))
        )

    return (
        a.ok == b.ok
        and a.reasons == b.reasons
        and num(a.min_clearance_m, b.min_clearance_m)
        and num(a.surface_angle_deg, b.surface_angle_deg)
        and a.samples_checked == b.samples_checked
    )


class Judge:
    """Both gates on the same calls; counts what was compared and how many were rejections."""

    def __init__(self, reference, fast, rcm=None):
        self.reference, self.fast, self.rcm = reference, fast, rcm
        self.n = 0
        self.rejected = 0
        self.codes: set[str] = set()

    def step(self, qa, qb, rcm="default", period_s=None):
        rcm = self.rcm if rcm == "default" else rcm
        vr = self.reference.check(qa, qb, rcm, period_s)
        vf = self.fast.check(qa, qb, rcm, period_s)
        assert same_verdict(vr, vf), f"step {list(qa)} -> {list(qb)} rcm {rcm}:\nreference {vr}\nfast      {vf}"
        self.n += 1
        self.rejected += not vr.ok
        self.codes.update(c.split(":")[0] for c in vr.codes)
        return vr

    def pose(self, q, rcm="default"):
        rcm = self.rcm if rcm == "default" else rcm
        vr = self.reference.check_pose(q, rcm)
        vf = self.fast.check_pose(q, rcm)
        assert same_verdict(vr, vf), f"pose {list(q)} rcm {rcm}:\nreference {vr}\nfast      {vf}"
        self.n += 1
        self.rejected += not vr.ok
        self.codes.update(c.split(":")[0] for c in vr.codes)
        return vr

    def walk(self, q0, rng, n: int, scale_rad: float, rcm="default"):
        """A random walk of n steps (a 1 kHz stream's sizes up to a few sub-samples), judged step by step."""
        q = np.asarray(q0, float)
        for _ in range(n):
            dq = rng.normal(size=6) * scale_rad * rng.choice([0.01, 0.1, 1.0, 3.0])
            nq = q + dq
            v = self.step(q, nq, rcm)
            if v.ok:
                q = nq

    def boundary(self, qa, qb, rcm="default", offsets=(1e-9, 1e-7, 1e-5, 1e-3)):
        """If qa is accepted as a pose and qb is not, bisect to the flip and judge poses and steps around it."""
        rcm = self.rcm if rcm == "default" else rcm
        qa, qb = np.asarray(qa, float), np.asarray(qb, float)
        if not self.reference.check_pose(qa, rcm).ok or self.reference.check_pose(qb, rcm).ok:
            return
        lo, hi = 0.0, 1.0
        for _ in range(32):
            mid = 0.5 * (lo + hi)
            if self.reference.check_pose(qa + mid * (qb - qa), rcm).ok:
                lo = mid
            else:
                hi = mid
        for eps in offsets:
            for s in (lo - eps, lo, hi, hi + eps):
                self.pose(qa + s * (qb - qa), rcm)
            self.step(qa + (lo - eps) * (qb - qa), qa + lo * (qb - qa), rcm)
            self.step(qa + (lo - eps) * (qb - qa), qa + (hi + eps) * (qb - qa), rcm)


def test_streams_from_the_port_to_each_stone_with_jitter_get_the_reference_verdicts(
    default_scene, solver, reference_gate, fast_gate
):
    rng = np.random.default_rng(RNG_SEED)
    port = default_scene.port.center_m
    j = Judge(reference_gate, fast_gate, port)
    for stone in default_scene.stones:
        path = port_to_stone_path(solver, default_scene, stone, n=150)
        for a, b in zip(path[:-1], path[1:], strict=True):
            j.step(a, b)  # the exact stream (every step accepted)
            j.step(a, b + rng.normal(size=6) * 2e-4)  # off the rcm by up to a few tenths of a millimetre
        j.walk(path[-1], rng, 150, 2e-3)
        j.walk(path[len(path) // 2], rng, 150, 2e-3, rcm=None)
    assert j.n > 1500 and j.rejected > 50
    assert {"RCM_DRIFT"} <= j.codes


def test_tips_pushed_into_and_grazing_the_nogo_structures_get_the_reference_verdicts(
    default_scene, solver, reference_gate, fast_gate
):
    rng = np.random.default_rng(RNG_SEED + 1)
    port = np.asarray(default_scene.port.center_m, float)
    j = Judge(reference_gate, fast_gate, None)
    for nogo in default_scene.nogo.values():
        pts, faces = nogo.mesh.sample(8, return_index=True, seed=int(rng.integers(1 << 30)))
        normals = nogo.mesh.face_normals[faces]
        for p, n in zip(pts, normals, strict=True):
            outside = p + n * rng.uniform(0.002, 0.02)
            inside = p - n * rng.uniform(0.0001, 0.003)
            d = (p - port) / np.linalg.norm(p - port)
            try:
                qa = approach(solver, outside, d, default_scene.home_q)
                qb = approach(solver, inside, d, qa)
            except AssertionError:
                continue  # not reachable along this line: nothing to compare
            j.pose(qa)
            j.pose(qb)
            j.step(qa, qb)
            j.boundary(qa, qb)
            j.walk(qa, rng, 25, 1e-3)
    assert j.n > 200 and j.rejected > 30
    assert "COLLISION_NOGO" in j.codes


def test_random_configurations_and_walks_through_the_workspace_get_the_reference_verdicts(
    default_scene, reference_gate, fast_gate
):
    """Uniform over the joint limits: table, phantom and self collisions, the shaft against the links."""
    rng = np.random.default_rng(RNG_SEED + 2)
    lim = default_scene.limits
    lo, hi = np.asarray(lim.lower, float), np.asarray(lim.upper, float)
    j = Judge(reference_gate, fast_gate, None)
    home = np.asarray(default_scene.home_q, float)
    for _ in range(80):
        q = rng.uniform(lo, hi)
        j.pose(q)
        j.boundary(home, q, offsets=(1e-9, 1e-6, 1e-4))
        j.walk(q, rng, 12, 5e-3)
        j.step(home, home + (q - home) * 0.01)
    assert j.n > 1500 and j.rejected > 300
    assert {"COLLISION_TABLE", "COLLISION_SELF", "COLLISION_PHANTOM"} <= j.codes


def test_a_certificate_from_a_clear_pose_is_never_carried_into_a_colliding_one(
    default_scene, reference_gate, fast_gate
):
    """Alternate between a clear configuration and ones ever closer to a collision (the certificate of the
    clear one is what the next call may reuse), and jump far away and back."""
    rng = np.random.default_rng(RNG_SEED + 3)
    lim = default_scene.limits
    lo, hi = np.asarray(lim.lower, float), np.asarray(lim.upper, float)
    home = np.asarray(default_scene.home_q, float)
    j = Judge(reference_gate, fast_gate, None)
    found = 0
    for _ in range(60):
        q = rng.uniform(lo, hi)
        if j.reference.check_pose(q).ok:
            continue
        found += 1
        for s in (0.5, 0.9, 0.99, 0.999, 1.0):
            j.pose(home)
            j.pose(home + s * (q - home))
            j.step(home, home + s * (q - home) * 1e-3)
        j.pose(q)
        j.pose(home)
    assert found > 10


def test_limited_steps_match_the_reference(default_scene, solver, reference_gate, fast_gate):
    rng = np.random.default_rng(RNG_SEED + 4)
    port = default_scene.port.center_m
    path = port_to_stone_path(solver, default_scene, "stone_lower", n=60)
    cases = 0
    for k in range(0, len(path) - 1, 3):
        qa = path[k]
        qb = qa + rng.normal(size=6) * 5e-3
        for rcm in (port, None):
            ra = reference_gate.limit(qa, qb, rcm, 0.002)
            rb = fast_gate.limit(qa, qb, rcm, 0.002)
            assert ra.fraction == rb.fraction
            assert np.array_equal(ra.q_safe, rb.q_safe)
            assert same_verdict(ra.verdict, rb.verdict)
            assert (ra.safe_verdict is None) == (rb.safe_verdict is None)
            if ra.safe_verdict is not None:
                assert same_verdict(ra.safe_verdict, rb.safe_verdict)
            cases += not ra.verdict.ok
    assert cases > 5


def test_the_fast_gate_leaves_fcl_out_where_the_bounds_prove_separation(default_scene, solver, monkeypatch):
    """On the port-to-stone stream the reference asks fcl about the base against the upper arm every time;
    the fast gate, whose bounds prove them apart, asks fcl only about the surfaces and the no-go structures."""
    import twin.gate.core as core

    calls: list[int] = []
    real = fcl.collide

    class Counting:
        def __getattr__(self, name):
            return getattr(fcl, name)

        @staticmethod
        def collide(*a):
            calls.append(1)
            return real(*a)

    path = port_to_stone_path(solver, default_scene, "stone_lower", n=80)
    port = default_scene.port.center_m
    counts = {}
    for reference in (True, False):
        gate = SafetyGate(default_scene, reference=reference)
        monkeypatch.setattr(core, "fcl", Counting())
        calls.clear()
        for a, b in zip(path[:-1], path[1:], strict=True):
            assert gate.check(a, b, port, 0.05).ok
        monkeypatch.setattr(core, "fcl", fcl)
        counts[reference] = len(calls)
    assert counts[False] <= counts[True] - 2 * (len(path) - 1)


def _box_distance(p, half):
    d = np.maximum(np.abs(p) - half, 0.0)
    return float(np.linalg.norm(d))


def _cylinder_distance(p, radius, half):
    radial = max(0.0, math.hypot(p[0], p[1]) - radius)
    axial = max(0.0, abs(p[2]) - half)
    return math.hypot(radial, axial)


unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    kind=st.sampled_from(["box", "cylinder"]),
    dims=st.tuples(st.floats(0.005, 0.1), st.floats(0.005, 0.1), st.floats(0.005, 0.1)),
    rot=st.tuples(unit, unit, unit, unit),
    centre=st.tuples(unit, unit, unit),
    a=st.tuples(unit, unit, unit),
    b=st.tuples(unit, unit, unit),
    scale=st.sampled_from([0.02, 0.1, 0.3]),
)
def test_the_solid_separation_bound_never_exceeds_the_true_distance(kind, dims, rot, centre, a, b, scale):
    """solid_segment_gap is a lower bound of the distance from the segment to the solid (checked against the
    exact point-to-solid distance at 2001 points of the segment: their minimum is at least the true one)."""
    w = np.asarray(rot, float)
    if np.linalg.norm(w) < 1e-3:
        w = np.array([1.0, 0.0, 0.0, 0.0])
    w /= np.linalg.norm(w)
    x, y, z, s = w
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * s), 2 * (x * z + y * s)],
            [2 * (x * y + z * s), 1 - 2 * (x * x + z * z), 2 * (y * z - x * s)],
            [2 * (x * z - y * s), 2 * (y * z + x * s), 1 - 2 * (x * x + y * y)],
        ]
    )
    c = np.asarray(centre) * scale
    pa, pb = np.asarray(a) * scale * 2, np.asarray(b) * scale * 2
    sdims = (dims[0] / 2, dims[1] / 2, dims[2] / 2) if kind == "box" else (dims[0], dims[1] / 2)
    gap = solid_segment_gap(kind, sdims, tuple(R.reshape(-1)), tuple(c), tuple(pa), tuple(pb))
    ts = np.linspace(0.0, 1.0, 2001)
    local = (pa[None, :] + ts[:, None] * (pb - pa)[None, :] - c) @ R  # rows: R^T (p - c)
    if kind == "box":
        true_upper = min(_box_distance(p, np.asarray(sdims)) for p in local)
    else:
        true_upper = min(_cylinder_distance(p, sdims[0], sdims[1]) for p in local)
    assert gap <= true_upper + 1e-12


def test_a_session_recorded_through_the_reference_gate_replays_exactly_through_the_fast_gate(
    tmp_path, default_scene, reference_gate, world
):
    from twin.recording.reader import open_recording
    from twin.recording.replay import replay_recording
    from unit_tests.test_recording_replay import N_TICKS, Session, grip_path

    s = Session(tmp_path, default_scene, reference_gate, world)
    s.run(grip_path(default_scene, N_TICKS))
    stats = s.close()
    assert stats.error is None and stats.lost == 0
    result = replay_recording(open_recording(s.recorder.path))  # the replay builds a default (fast) gate
    assert result.mismatch is None, result.mismatch.sentence()
    assert result.ok and result.ticks == N_TICKS and result.approvals > 1000
