"""Haptic guidance rendered in the Falcon driver (drivers/falcon/haptics.py): the field's force at the mapped
grip point every cycle, the constraint force added, the device limit, and every way it falls back to zero."""

from __future__ import annotations

import argparse
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wire
from drivers.auth import AuthKey
from drivers.bus import LocalBus
from drivers.falcon import haptics as fh
from drivers.falcon import kinematics as kin
from drivers.falcon import node as fnode
from drivers.falcon.device import DeviceConfig
from drivers.falcon.mapping import DEFAULT_MAPPING
from haptics import save_field
from haptics.field_file import baked_content_hash

from .falcon_support import home, make_rig, step
from .test_field_support import baked_vertical_field

KEY = AuthKey.generate()
TWIN_TELEMETRY = "twin-node/telemetry"
REST_DEVICE_M = (0.004, -0.003, 0.118)


@pytest.fixture(scope="module")
def field():
    return baked_vertical_field()


@pytest.fixture(scope="module")
def other_field():
    return baked_vertical_field(x_m=0.185)


def _guidance(
    field_hash, mode=wire.GuidanceMode.FIELD, grip=(0.0,) * 3, tip=(0.0,) * 3, scale=1.0, hold=0.0, hold_max=0.0
):
    return wire.HapticGuidance(field_hash, int(mode), tuple(grip), tuple(tip), float(scale), float(hold), hold_max)


class Rig:
    def __init__(self, store, config=DeviceConfig()):
        self.clock, self.mock, self.dev = make_rig(rest=REST_DEVICE_M, config=config)
        self.bus = LocalBus()
        self.keys = wire.Keys("test")
        self.events: list[wire.Event] = []
        self.bus.subscribe(
            self.keys.falcon_event, lambda b: self.events.append(wire.decode(b, KEY, wire.Event).message)
        )
        self.node = fnode.FalconNode(self.bus, self.dev, KEY, self.keys, fields=store)
        self.twin = wire.Encoder(TWIN_TELEMETRY, KEY)
        home(self.clock, self.dev)
        step(self.clock, self.dev, 600)

    def guide(self, msg, encoder=None, t_ns=None):
        enc = encoder or self.twin
        self.bus.publish(self.keys.falcon_guidance, enc.encode(msg, self.clock.ns() if t_ns is None else t_ns))
        self.bus.flush()

    def force(self, f_ws, t_ns=None):
        rec = self.twin.encode(wire.FalconForce(tuple(f_ws)), self.clock.ns() if t_ns is None else t_ns)
        self.bus.publish(self.keys.falcon_force, rec)
        self.bus.flush()

    def kinds(self):
        self.bus.flush()
        return [e.kind for e in self.events]

    def expected_guidance(self, field, msg):
        """The field's force at the mapped point, computed here the twin's way (vectorised lookup)."""
        p, v = self.dev._position, self.dev._velocity  # what the device's next cycle starts from
        grip = DEFAULT_MAPPING.to_workspace(p)
        x = np.asarray(msg.anchor_tip_m) + msg.scale * (grip - np.asarray(msg.anchor_grip_m))
        f_ws = field.force(x, msg.scale * DEFAULT_MAPPING.velocity_to_workspace(v))
        return p, DEFAULT_MAPPING.force_to_device(f_ws)

    def close(self):
        self.bus.close()


@pytest.fixture
def rig(field):
    store = fh.FieldStore()
    h = store.add(field)
    r = Rig(store)
    r.hash = h
    yield r
    r.close()


# ----------------------------------------------------------------------------- the force rendered


@settings(max_examples=200, deadline=None)
@given(
    grip=st.tuples(*[st.floats(-0.04, 0.04)] * 2, st.floats(0.09, 0.16)),
    vel=st.tuples(*[st.floats(-0.2, 0.2)] * 3),
    anchor_grip=st.tuples(*[st.floats(-0.05, 0.05)] * 3),
    anchor_tip=st.tuples(st.floats(0.16, 0.20), st.floats(-0.02, 0.02), st.floats(0.11, 0.21)),
    scale=st.floats(0.1, 2.0),
)
def test_the_local_guidance_force_is_the_fields_force_at_the_mapped_grip_point(
    field, grip, vel, anchor_grip, anchor_tip, scale
):
    store = fh.FieldStore()
    h = store.add(field)
    g = fh.LocalGuidance(DEFAULT_MAPPING, store, stale_s=0.02)
    ws_anchor = DEFAULT_MAPPING.offset_m + np.asarray(anchor_grip)
    msg = _guidance(h, grip=ws_anchor, tip=anchor_tip, scale=scale)
    g.offer(msg, t_mono_ns=10**9, now_ns=10**9)
    got = g.force_device(np.asarray(grip), np.asarray(vel), now_ns=10**9 + 1000)
    # independently: the mapped point as the follow mode defines it, the field's vectorised lookup
    point = np.asarray(anchor_tip) + scale * (DEFAULT_MAPPING.to_workspace(grip) - ws_anchor)
    v_point = scale * DEFAULT_MAPPING.velocity_to_workspace(vel)
    want = DEFAULT_MAPPING.force_to_device(field.force(point, v_point))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)
    assert np.linalg.norm(got) <= field.max_force_n + 1e-9


def test_the_driver_renders_the_named_field_at_the_mapped_grip_point_every_cycle(rig, field):
    msg = _guidance(rig.hash, grip=(0.181, 0.003, 0.159), tip=(0.178, 0.002, 0.150), scale=0.5)
    rig.guide(msg)
    p, want = rig.expected_guidance(field, msg)
    s = step(rig.clock, rig.dev)
    assert np.linalg.norm(want) > 0.1  # the grip is off the path: a real pull
    np.testing.assert_allclose(s.guidance_device_n, want, rtol=1e-6, atol=1e-9)
    assert rig.mock.last_command.motors == kin.motor_commands(p, want).commands
    assert rig.node.guidance.stats.rendered == 1 and rig.kinds().count(fh.FIELD_UNKNOWN) == 0


def test_the_twins_constraint_force_is_added_to_the_guidance(rig, field):
    msg = _guidance(rig.hash)
    rig.guide(msg)
    constraint_ws = (0.0, 0.5, -1.0)
    rig.force(constraint_ws)
    p, g = rig.expected_guidance(field, msg)
    s = step(rig.clock, rig.dev)
    total = g + DEFAULT_MAPPING.force_to_device(constraint_ws)
    np.testing.assert_allclose(s.force_device_n, total, rtol=1e-6, atol=1e-9)
    assert rig.mock.last_command.motors == kin.motor_commands(p, total).commands


def test_the_sum_is_limited_to_the_devices_force_limit(field):
    store = fh.FieldStore()
    h = store.add(field)
    r = Rig(store, DeviceConfig(max_force_n=3.0))
    try:
        r.guide(_guidance(h, tip=(0.18, 0.03, 0.15), grip=DEFAULT_MAPPING.to_workspace(r.dev._position)))  # far off
        r.force((0.0, -6.0, 0.0))  # the same way as the pull toward the path
        s = step(r.clock, r.dev)
        assert np.linalg.norm(s.guidance_device_n) > 5.0
        assert np.linalg.norm(s.force_device_n) == pytest.approx(3.0)
    finally:
        r.close()


def test_hold_mode_renders_the_clutchs_gentle_hold_toward_the_clutch_point_without_a_field(rig):
    from twin.teleop import clutch_hold_force

    here = DEFAULT_MAPPING.to_workspace(rig.dev._position)
    for clutch, k, cap in ((here + (0.0, 0.0, 0.004), 100.0, 1.0), (here + (0.03, -0.02, 0.0), 20.0, 0.5)):
        rig.guide(_guidance("", wire.GuidanceMode.HOLD, grip=clutch, hold=k, hold_max=cap))
        s = step(rig.clock, rig.dev)
        want = clutch_hold_force(DEFAULT_MAPPING.to_workspace(rig.dev._position), clutch, k, cap)  # the twin's rule
        np.testing.assert_allclose(s.guidance_device_n, DEFAULT_MAPPING.force_to_device(want), atol=1e-9)
        assert np.linalg.norm(s.guidance_device_n) <= cap + 1e-12


def test_guidance_off_renders_nothing(rig):
    rig.guide(_guidance(rig.hash, wire.GuidanceMode.OFF))
    s = step(rig.clock, rig.dev, 3)
    assert not np.any(s.guidance_device_n) and rig.mock.last_command.motors == (0, 0, 0)


# ----------------------------------------------------------------------------- falling back to zero


def test_stale_guidance_gives_zero_guidance_force_and_one_event(rig):
    rig.guide(_guidance(rig.hash))
    assert np.any(step(rig.clock, rig.dev).guidance_device_n)
    s = step(rig.clock, rig.dev, 25)  # 26 ms after the record's stamp, the limit is 20 ms
    assert not np.any(s.guidance_device_n) and rig.mock.last_command.motors == (0, 0, 0)
    assert rig.kinds().count(fh.GUIDANCE_STALE) == 1


def test_guidance_stamped_long_ago_is_never_rendered(rig):
    rig.guide(_guidance(rig.hash), t_ns=rig.clock.ns() - 25_000_000)
    assert not np.any(step(rig.clock, rig.dev).guidance_device_n)


def test_a_hash_the_driver_does_not_hold_gives_zero_force_and_a_rate_limited_event(field, other_field):
    store = fh.FieldStore()
    store.add(field)
    r = Rig(store)
    try:
        for _ in range(50):  # 50 records at 1 kHz: one event
            r.guide(_guidance(baked_content_hash(other_field)))
            s = step(r.clock, r.dev)
            assert not np.any(s.guidance_device_n)
        assert r.kinds().count(fh.FIELD_MISMATCH) == 1
        assert r.mock.last_command.motors == (0, 0, 0)
        text = next(e.text for e in r.events if e.kind == fh.FIELD_MISMATCH)
        assert baked_content_hash(other_field)[:12] in text and "zero" in text
    finally:
        r.close()


def test_without_any_field_guidance_is_zero_and_said_once():
    r = Rig(fh.FieldStore())
    try:
        r.guide(_guidance("ab" * 32))
        assert not np.any(step(r.clock, r.dev).guidance_device_n)
        assert r.kinds().count(fh.FIELD_UNKNOWN) == 1
    finally:
        r.close()


def test_a_field_found_by_hash_in_the_directory_is_loaded_checked_and_rendered(tmp_path, field):
    save_field(tmp_path / f"field-{baked_content_hash(field)[:24]}.npz", field)
    store = fh.FieldStore(directory=tmp_path)
    r = Rig(store)
    try:
        msg = _guidance(baked_content_hash(field))
        r.guide(msg)
        assert store.wait_idle(10.0)
        assert not np.any(step(r.clock, r.dev).guidance_device_n)  # not yet: the record came before the load
        r.guide(msg)
        _, want = r.expected_guidance(field, msg)
        np.testing.assert_allclose(step(r.clock, r.dev).guidance_device_n, want, rtol=1e-6, atol=1e-9)
        assert r.kinds().count(fh.FIELD_LOADED) == 1
    finally:
        r.close()


def test_a_file_whose_content_does_not_match_the_hash_it_is_found_by_is_refused(tmp_path, field, other_field):
    wanted = baked_content_hash(other_field)
    save_field(tmp_path / f"field-{wanted[:24]}.npz", field)  # the wrong field under the name of the wanted one
    store = fh.FieldStore(directory=tmp_path)
    r = Rig(store)
    try:
        r.guide(_guidance(wanted))
        assert store.wait_idle(10.0)
        r.guide(_guidance(wanted))
        assert not np.any(step(r.clock, r.dev, 3).guidance_device_n)
        assert r.kinds().count(fh.FIELD_MISMATCH) == 1 and wanted not in store.hashes
        text = next(e.text for e in r.events if e.kind == fh.FIELD_MISMATCH)
        assert baked_content_hash(field)[:12] in text  # names what the file really holds
    finally:
        r.close()


# ----------------------------------------------------------------------------- records refused


def _tampered_guidance(h: str) -> bytes:
    """A guidance record with mode 7 and a valid tag (the encoder would refuse to make one)."""
    rec = bytearray(wire.Encoder(TWIN_TELEMETRY, KEY).encode(_guidance(h), t_mono_ns=100 * 10**9))
    struct.pack_into("<B", rec, wire.HEADER.size + 64, 7)
    body = bytes(rec[:-32])
    return body + KEY.tag(body)


@pytest.mark.parametrize(
    "make, reason",
    [
        (lambda h: b"garbage", "short"),
        (lambda h: wire.Encoder(TWIN_TELEMETRY, AuthKey.generate()).encode(_guidance(h), 100 * 10**9), "bad_tag"),
        (lambda h: wire.Encoder("rogue-console", KEY).encode(_guidance(h), 100 * 10**9), "wrong_sender"),
        (lambda h: wire.Encoder("twin-node", KEY).encode(_guidance(h), 100 * 10**9), "wrong_sender"),
        (lambda h: wire.Encoder(TWIN_TELEMETRY, KEY).encode(_guidance(h), 103 * 10**9), "from_future"),
        (_tampered_guidance, "bad_field"),
    ],
    ids=["garbage", "another-key", "not-the-twin", "the-approval-identity", "stamped-in-the-future", "bad-mode"],
)
def test_a_guidance_record_not_from_the_twin_or_without_a_valid_tag_is_refused_and_never_rendered(rig, make, reason):
    rig.bus.publish(rig.keys.falcon_guidance, make(rig.hash))
    rig.bus.flush()
    s = step(rig.clock, rig.dev, 3)
    assert not np.any(s.guidance_device_n) and rig.mock.last_command.motors == (0, 0, 0)
    assert rig.node.rejected_guidance == 1 and rig.node.guidance.active is None
    assert {**rig.node.guidance_decoder.rejected, **rig.node.guidance_guard.rejected} == {reason: 1}
    assert rig.kinds().count("BAD_GUIDANCE_RECORD") == 1


def test_a_replayed_guidance_record_is_refused(rig):
    rec = rig.twin.encode(_guidance(rig.hash), rig.clock.ns())
    rig.bus.publish(rig.keys.falcon_guidance, rec)
    rig.bus.publish(rig.keys.falcon_guidance, rec)
    rig.bus.flush()
    assert rig.node.guidance.stats.accepted == 1 and rig.node.guidance_guard.rejected == {"replayed": 1}


@pytest.mark.parametrize(
    "kw, what",
    [
        ({"mode": 5}, "mode"),
        ({"scale": 0.0}, "scale"),
        ({"hold": -1.0}, "hold_stiffness"),
        ({"hold_max": 9.0}, "hold_max"),
        ({"h": "XY"}, "hash"),
    ],
)
def test_the_wire_refuses_guidance_it_cannot_render(kw, what):
    h = kw.pop("h", "0" * 64)
    msg = _guidance(h, **kw)
    with pytest.raises(wire.WireError, match=what):
        wire.Encoder(TWIN_TELEMETRY, KEY).encode(msg)


# ----------------------------------------------------------------------------- the command line


def _args(*argv):
    p = argparse.ArgumentParser()
    fnode.add_arguments(p)
    return p.parse_args(list(argv))


def test_a_field_file_given_on_the_command_line_is_loaded_and_known_by_its_content_hash(tmp_path, field):
    path = save_field(tmp_path / "trial.npz", field)
    store = fh.FieldStore(_args("--field", str(path)).field)
    assert store.hashes == (baked_content_hash(field),)


def test_the_cli_refuses_an_unreadable_field_file_or_a_missing_folder_with_a_sentence(tmp_path, capsys, monkeypatch):
    from drivers.auth import write_key_file

    write_key_file(tmp_path / "k")
    monkeypatch.setenv("PCNL_KEY_FILE", str(tmp_path / "k"))
    (tmp_path / "bad.npz").write_bytes(b"not a field")
    assert fnode.run(_args("--mock", "--field", str(tmp_path / "bad.npz"))) == 2
    assert "bad.npz" in capsys.readouterr().err
    assert fnode.run(_args("--mock", "--field-dir", str(tmp_path / "nowhere"))) == 2
    assert "no such directory" in capsys.readouterr().err
