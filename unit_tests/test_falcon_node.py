"""The Falcon node over the in-process bus: state out, force in, bad records refused; CLI options."""

from __future__ import annotations

import argparse
import struct

import numpy as np
import pytest

from drivers import wire
from drivers.auth import AuthKey
from drivers.bus import LocalBus
from drivers.falcon import kinematics as kin
from drivers.falcon import node as fnode
from drivers.falcon.codec import Buttons
from drivers.falcon.mapping import DEFAULT_MAPPING

from .falcon_support import home, make_rig, step

KEY = AuthKey.generate()
TWIN_TELEMETRY = "twin-node/telemetry"


@pytest.fixture
def rig():
    clock, mock, dev = make_rig(rest=(0.01, 0.0, 0.12))
    bus = LocalBus()
    keys = wire.Keys("test")
    states, events = [], []
    bus.subscribe(keys.falcon_state, lambda b: states.append(wire.decode(b, KEY, wire.FalconState)))
    bus.subscribe(keys.falcon_event, lambda b: events.append(wire.decode(b, KEY, wire.Event).message))
    node = fnode.FalconNode(bus, dev, KEY, keys)
    yield clock, mock, dev, bus, keys, node, states, events
    bus.close()


def test_node_publishes_state_in_both_frames_every_cycle(rig):
    clock, mock, dev, bus, keys, node, states, events = rig
    home(clock, dev)
    step(clock, dev, 600)
    bus.flush()
    assert [r.message.cycle for r in states] == list(range(1, len(states) + 1))
    last = states[-1].message
    assert last.homing == 7
    np.testing.assert_allclose(last.position_device_m, (0.01, 0.0, 0.12), atol=2e-4)
    np.testing.assert_allclose(
        last.position_workspace_m, DEFAULT_MAPPING.to_workspace(last.position_device_m), atol=1e-12
    )
    assert any(e.kind == "HOMED" for e in events)


def test_force_record_from_the_bus_reaches_the_motors_mapped_back_to_the_device_frame(rig):
    clock, mock, dev, bus, keys, node, states, events = rig
    home(clock, dev)
    step(clock, dev, 600)
    f_ws = (0.0, 1.0, -2.0)
    bus.publish(
        keys.falcon_force, wire.Encoder(TWIN_TELEMETRY, KEY).encode(wire.FalconForce(f_ws), t_mono_ns=clock.ns())
    )
    bus.flush()
    step(clock, dev)
    p = kin.ForwardKinematics().solve_encoders(mock.encoders).position_m
    assert mock.last_command.motors == kin.motor_commands(p, DEFAULT_MAPPING.force_to_device(f_ws)).commands


def _tampered_force_record() -> bytes:
    """A FalconForce record carrying NaN with a valid tag (the encoder would refuse to make one)."""
    rec = bytearray(wire.Encoder(TWIN_TELEMETRY, KEY).encode(wire.FalconForce((0.0, 0.0, 1.0)), t_mono_ns=100 * 10**9))
    struct.pack_into("<d", rec, wire.HEADER.size, float("nan"))
    body = bytes(rec[:-32])
    return body + KEY.tag(body)


def _force(sender: str, key: AuthKey = KEY, t_ns: int = 100 * 10**9) -> bytes:
    return wire.Encoder(sender, key).encode(wire.FalconForce((0.0, 0.0, 1.0)), t_mono_ns=t_ns)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"garbage", "short"),
        (_tampered_force_record(), "non_finite"),
        (_force(TWIN_TELEMETRY, AuthKey.generate()), "bad_tag"),
        (_force("rogue-console"), "wrong_sender"),
        (_force(TWIN_TELEMETRY, t_ns=103 * 10**9), "from_future"),
    ],
    ids=["garbage", "nan-with-valid-tag", "another-key", "not-the-twin", "stamped-in-the-future"],
)
def test_bad_force_records_are_rejected_with_an_event_and_never_forwarded(rig, payload, reason):
    clock, mock, dev, bus, keys, node, states, events = rig
    home(clock, dev)
    step(clock, dev, 600)
    bus.publish(keys.falcon_force, payload)
    bus.flush()
    step(clock, dev, 3)
    bus.flush()
    assert node.rejected_forces == 1 and mock.last_command.motors == (0, 0, 0)
    assert {**node.force_decoder.rejected, **node.force_guard.rejected} == {reason: 1}
    assert [e.kind for e in events if e.kind == "BAD_FORCE_RECORD"] == ["BAD_FORCE_RECORD"]


def test_a_flood_of_bad_force_records_gives_one_event_and_one_log_line_per_second(rig, caplog):
    clock, mock, dev, bus, keys, node, states, events = rig
    home(clock, dev)
    step(clock, dev, 600)
    with caplog.at_level("WARNING", logger="pcnl.falcon.node"):
        for _ in range(2000):
            bus.publish(keys.falcon_force, b"garbage")
        bus.flush()
    assert node.rejected_forces == 2000
    assert len([e for e in events if e.kind == "BAD_FORCE_RECORD"]) == 1
    assert len([r for r in caplog.records if "force command rejected" in r.getMessage()]) == 1


def test_button_edges_become_events_and_state_bits(rig):
    clock, mock, dev, bus, keys, node, states, events = rig
    step(clock, dev)
    mock.set_buttons(Buttons.CENTER)
    step(clock, dev, 3)
    mock.set_buttons(0)
    step(clock, dev, 2)
    bus.flush()
    pressed = [r.message.pressed for r in states]
    assert pressed.count(Buttons.CENTER) == 1
    kinds = [(e.kind, e.code) for e in events if e.kind.startswith("BUTTON")]
    assert kinds == [("BUTTON_PRESSED", 4), ("BUTTON_RELEASED", 4)]


def _args(*argv):
    p = argparse.ArgumentParser()
    fnode.add_arguments(p)
    return p.parse_args(list(argv))


def test_cli_mapping_options_build_the_documented_mapping():
    assert fnode.build_mapping(_args()) == DEFAULT_MAPPING
    m = fnode.build_mapping(_args("--scale", "2", "--offset", "0.1", "0", "0.2", "--axes", "x,y,z"))
    np.testing.assert_allclose(m.to_workspace((0.01, 0.0, 0.125)), (0.12, 0.0, 0.2))


def test_cli_refuses_to_run_without_a_deployment_key(capsys, monkeypatch):
    monkeypatch.delenv("PCNL_KEY_FILE", raising=False)
    assert fnode.run(_args("--mock")) == 2
    assert "no deployment key" in capsys.readouterr().err


def test_cli_refuses_bad_options_with_a_sentence(capsys, tmp_path, monkeypatch):
    from drivers.auth import write_key_file

    write_key_file(tmp_path / "k")
    monkeypatch.setenv("PCNL_KEY_FILE", str(tmp_path / "k"))
    assert fnode.run(_args("--mock", "--axes", "x,x,z")) == 2
    assert "permutation" in capsys.readouterr().err
    assert fnode.run(_args("--firmware", str(tmp_path / "missing.bin"))) == 2
    assert "not shipped" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _args("--mock-press", "BIG@1")
    assert _args("--mock-press", "center@1.5:0.2").mock_press == [(4, 1.5, 0.2)]
