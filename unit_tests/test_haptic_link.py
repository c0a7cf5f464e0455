"""The twin's half of the Falcon's local haptics (twin/haptic_link.py): the field's hash, the guidance
message of each tick, and the driver rendering what the twin asked for."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wire
from drivers.auth import AuthKey
from drivers.bus import LocalBus
from drivers.falcon import haptics as fh
from drivers.falcon import node as fnode
from drivers.falcon.mapping import DEFAULT_MAPPING
from haptics import GridSpec, PotentialField, bake_field, load_field, save_field
from haptics.field_file import baked_content_hash, content_hash
from twin.haptic_link import (
    ABSOLUTE,
    FollowAnchors,
    HapticLink,
    HapticLinkError,
    HoldSpring,
    field_hash,
    guidance_message,
)

from .falcon_support import home, make_rig, step

KEY = AuthKey.generate()
HASH = "c0ffee" + "0" * 58


def _field():
    s = np.linspace(0.0, 0.06, 121)
    pts = np.stack([np.full_like(s, 0.18), np.zeros_like(s), 0.19 - s], axis=1)
    f = PotentialField(pts, 600.0, 1.5e-3, -0.15 * s, 2.0)
    f.provenance = {"demo_checksums": ("d1", "d2"), "params": {"sigma_m": 1.5e-3, "profile": {"port_n_per_m": 600.0}}}
    grid = GridSpec.covering((0.16, -0.02, 0.11), (0.20, 0.02, 0.21), 0.002)
    return f, grid, bake_field(f, grid)


@pytest.fixture(scope="module")
def field():
    return _field()[2]


# ----------------------------------------------------------------------------- the field's name


def test_the_hash_the_twin_names_is_the_cache_key_before_and_after_the_file_round_trip(tmp_path):
    f, grid, baked = _field()
    key = content_hash(f, grid, baked.truncation_ratio)
    assert baked_content_hash(baked) == key == field_hash(baked)
    assert baked_content_hash(load_field(save_field(tmp_path / "f.npz", baked))) == key


def test_the_default_fields_hash_names_its_cache_file(tmp_path, default_scene):
    from haptics.defaults import default_field

    baked = default_field(default_scene, target="stone_lower", grid_spacing_m=4e-3, cache_dir=tmp_path)
    h = field_hash(baked)
    assert baked.cache_path is not None and baked.cache_path.name == f"field-{h[:24]}.npz"
    assert field_hash(load_field(baked.cache_path)) == h  # what the Falcon driver recomputes from the file


def test_without_a_field_the_hash_is_empty():
    assert field_hash(None) == ""


# ----------------------------------------------------------------------------- the tick's message


def test_guidance_is_on_only_while_following_unclutched_with_a_target_and_a_field():
    anchors = FollowAnchors((0.18, 0.0, 0.16), (0.17, 0.01, 0.15), 0.5)
    on = guidance_message(HASH, following=True, anchors=anchors)
    assert on.mode == wire.GuidanceMode.FIELD and on.field_hash == HASH
    assert on.anchor_grip_m == anchors.grip_m and on.anchor_tip_m == anchors.tip_m and on.scale == 0.5
    for kw in ({"following": False}, {"following": True, "clutched": True}, {"following": True, "has_target": False}):
        off = guidance_message(HASH, anchors=anchors, **kw)
        assert off.mode == wire.GuidanceMode.OFF and off.field_hash == HASH  # named early: the driver can load it
    assert guidance_message("", following=True).mode == wire.GuidanceMode.OFF  # no haptics: no field


def test_without_anchors_the_mapping_is_the_absolute_one():
    msg = guidance_message(HASH, following=True)
    assert (msg.anchor_grip_m, msg.anchor_tip_m, msg.scale) == (ABSOLUTE.grip_m, ABSOLUTE.tip_m, 1.0)


def test_while_clutched_a_hold_spring_pulls_toward_the_clutch_point():
    hold = HoldSpring((0.18, 0.01, 0.16), 40.0, 0.3)
    msg = guidance_message(HASH, following=True, clutched=True, hold=hold)
    assert msg.mode == wire.GuidanceMode.HOLD and msg.anchor_grip_m == hold.clutch_grip_m
    assert msg.hold_stiffness_n_per_m == 40.0 and msg.hold_max_n == 0.3
    assert guidance_message(HASH, following=True, clutched=True).mode == wire.GuidanceMode.OFF


@settings(max_examples=200, deadline=None)
@given(
    grip=st.tuples(*[st.floats(-0.2, 0.4)] * 3),
    tip=st.tuples(*[st.floats(-0.2, 0.4)] * 3),
    scale=st.floats(0.1, 2.0),
)
def test_the_target_at_engagement_is_the_tip_at_engagement(grip, tip, scale):
    a = FollowAnchors(grip, tip, scale)
    np.testing.assert_allclose(a.target(grip), tip, atol=1e-15)


@pytest.mark.parametrize(
    "make",
    [
        lambda: FollowAnchors((0.0, 0.0), (0.0, 0.0, 0.0)),
        lambda: FollowAnchors((0.0, 0.0, float("nan")), (0.0, 0.0, 0.0)),
        lambda: FollowAnchors((0.0,) * 3, (0.0,) * 3, 0.0),
        lambda: FollowAnchors((0.0,) * 3, (0.0,) * 3, 11.0),
        lambda: HoldSpring((0.0,) * 3, -1.0),
        lambda: HoldSpring((0.0,) * 3, 1e6),
        lambda: HoldSpring((0.0,) * 3, 20.0, 9.0),
    ],
    ids=["two-numbers", "nan", "zero-scale", "huge-scale", "negative-hold", "stiff-hold", "strong-hold"],
)
def test_anchors_and_springs_that_cannot_go_on_the_wire_are_refused(make):
    with pytest.raises(HapticLinkError):
        make()


# ----------------------------------------------------------------------------- twin -> driver


def test_the_driver_renders_the_field_at_the_target_the_twins_follow_mode_computes(field):
    clock, mock, dev = make_rig(rest=(-0.003, 0.002, 0.121))
    bus = LocalBus()
    keys = wire.Keys("test")
    store = fh.FieldStore()
    store.add(field)
    node = fnode.FalconNode(bus, dev, KEY, keys, fields=store)
    states: list[wire.FalconState] = []
    bus.subscribe(keys.falcon_state, lambda b: states.append(wire.decode(b, KEY, wire.FalconState).message))
    sent: list[wire.Record] = []
    bus.subscribe(keys.falcon_guidance, lambda b: sent.append(wire.decode(b, KEY, wire.HapticGuidance)))
    try:
        home(clock, dev)
        step(clock, dev, 600)
        bus.flush()
        grip_now = np.asarray(states[-1].position_workspace_m)
        # engaged a while ago with the grip 3 mm lower and the tip at (0.179, 0.001, 0.165), scale 0.7
        anchors = FollowAnchors(grip_now - (0.0, 0.0, 0.003), (0.179, 0.001, 0.165), 0.7)
        link = HapticLink(bus, keys, wire.Encoder("twin-node/telemetry", KEY), field)
        link.tick(following=True, anchors=anchors, now_ns=clock.ns())
        bus.flush()
        s = step(clock, dev)
        grip = DEFAULT_MAPPING.to_workspace(dev._position)
        v = anchors.scale * DEFAULT_MAPPING.velocity_to_workspace(dev._velocity)
        want = DEFAULT_MAPPING.force_to_device(field.force(np.asarray(anchors.target(grip)), v))
        np.testing.assert_allclose(s.guidance_device_n, want, rtol=1e-6, atol=1e-9)
        assert np.linalg.norm(want) > 0.05
        assert sent[-1].sender_id == wire.sender_id_for("twin-node/telemetry") and link.sent == 1
        assert node.rejected_guidance == 0 and node.guidance.stats.rendered == 1
        link.tick(following=True, clutched=True, now_ns=clock.ns())  # the clutch: no guidance from the next cycle
        bus.flush()
        assert not np.any(step(clock, dev).guidance_device_n)
    finally:
        bus.close()
