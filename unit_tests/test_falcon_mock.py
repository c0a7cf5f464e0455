"""The mock Falcon behaves as the firmware does at the byte level, and its grip models."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from drivers.falcon import codec, grips
from drivers.falcon import firmware as fw
from drivers.falcon import kinematics as kin
from drivers.falcon import mock as fm
from drivers.falcon.codec import CommandFlags
from drivers.falcon.transport import (
    BAUD_HANDSHAKE,
    BAUD_RUN,
    FT232R_CLOCK_HZ,
    FT232R_MIN_BAUD,
    DeviceGone,
    TransportError,
)

from .falcon_support import FAST_LOADER, ManualClock, homing_path, loaded_mock
from .test_falcon_transport import pyftdi_ft232r

HOMING = CommandFlags.HOMING | CommandFlags.RED


def cmd(motors=(0, 0, 0), flags=HOMING) -> bytes:
    return codec.encode_command(motors, flags)


def replies(m, reads=4):
    data = b"".join(m.read(64, 0.0) for _ in range(reads))
    return codec.FrameReader().feed(data)


def home_mock(m: fm.MockFalcon, clock: ManualClock, steps=400):
    for _ in range(steps):
        clock.advance(0.001)
        m.write(cmd())
        m.read(64, 0.0)
    assert m.homing == 7


def test_no_unsolicited_data_and_exactly_one_reply_per_command():
    m = loaded_mock()
    assert m.read(64, 0.0) == b""
    m.write(cmd())
    assert len(replies(m)) == 1
    assert m.read(64, 0.0) == b""


def test_split_and_merged_command_frames_are_answered_one_reply_each():
    m = loaded_mock()
    f = cmd((1, 2, 3))
    m.write(f[:5])
    assert m.read(64, 0.0) == b""
    m.write(f[5:] + f + f)  # the rest of one, then two whole frames in one write
    assert len(replies(m)) == 3 and m.commands == 3
    assert m.last_command == codec.Command((1, 2, 3), int(HOMING))


def test_malformed_command_frames_are_ignored():
    m = loaded_mock()
    m.write(b"<AAAAZAAAAAAAAA>" + b"junk>>" + b"<AAAA")
    assert m.read(64, 0.0) == b"" and m.commands == 0 and m.malformed_frames == 1
    m.write(b"AAAAAAAAAA>")  # completes '<AAAA' + 11 bytes: a valid frame
    assert len(replies(m)) == 1


def test_frames_at_the_wrong_baud_rate_are_not_understood():
    m = loaded_mock()
    m.set_baud(BAUD_HANDSHAKE)
    m.write(cmd())
    assert m.read(64, 0.0) == b"" and m.commands == 0


def answered_at(m: fm.MockFalcon, requested_baud: int) -> bool:
    """Whether one quiet command frame sent at ``requested_baud`` gets a reply."""
    m.set_baud(requested_baud)
    m.write(cmd())
    return len(replies(m)) == 1


def test_run_frames_at_libnifalcons_nominal_1456312_baud_are_answered():
    """The FT232R rounds 1456312 baud to divisor 2, the 1.5 Mbaud the firmware listens at."""
    assert answered_at(loaded_mock(), 1456312)


@pytest.mark.parametrize("requested_baud", [BAUD_RUN, 1456312])
def test_run_frames_keep_being_answered_at_the_run_rates(requested_baud):
    m = loaded_mock()
    assert all(answered_at(m, requested_baud) for _ in range(3)) and m.commands == 3


@pytest.mark.parametrize("requested_baud", [115200, 1454545, 1548388, 2000000, 3000000])
def test_run_frames_at_a_baud_the_ft232r_maps_to_another_line_rate_get_no_reply(requested_baud):
    m = loaded_mock()
    assert not answered_at(m, requested_baud) and m.commands == 0
    assert answered_at(m, BAUD_RUN)  # and the firmware still runs


@given(st.integers(min_value=FT232R_MIN_BAUD, max_value=FT232R_CLOCK_HZ))
@example(1456312)
@example(1454545)
@example(1454546)
@example(1548387)
@example(1548388)
@example(BAUD_HANDSHAKE)
def test_the_mock_answers_exactly_when_pyftdi_sets_the_ft232r_to_the_run_line_rate(requested_baud):
    run_word, _ = pyftdi_ft232r(BAUD_RUN)
    word, _ = pyftdi_ft232r(requested_baud)
    assert answered_at(loaded_mock(), requested_baud) == (word == run_word)


def test_a_loader_asking_for_libnifalcons_nominal_rates_boots_and_runs_the_mock(monkeypatch):
    """libnifalcon asks for 140000 (upload; the boot ROM autobauds on 'A') and 1456312 (run)."""
    monkeypatch.setattr(fw, "BAUD_UPLOAD", 140000)
    monkeypatch.setattr(fw, "BAUD_RUN", 1456312)
    m = fm.MockFalcon(clock=ManualClock())
    fw.load_firmware(m, fw.synthetic_image(), FAST_LOADER)
    assert m.state is fm.MockState.RUN and m.baud == 1456312
    assert answered_at(m, 1456312)


@pytest.mark.parametrize("requested_baud", [0, FT232R_MIN_BAUD - 1, FT232R_CLOCK_HZ + 1])
def test_a_baud_the_ft232r_cannot_be_set_to_is_a_transport_error(requested_baud):
    m = loaded_mock()
    with pytest.raises(TransportError, match="cannot run at"):
        m.set_baud(requested_baud)
    assert answered_at(m, BAUD_RUN)  # the old rate is kept


def test_encoders_stay_frozen_until_homed_then_follow_the_grip_through_the_ik():
    clock = ManualClock()
    rest = (0.01, -0.005, 0.12)
    m = loaded_mock(grip=grips.ScriptedGrip(homing_path(rest)), clock=clock)
    clock.advance(0.001)
    m.write(cmd())
    assert replies(m)[0].encoders == (0, 0, 0)
    home_mock(m, clock)
    clock.advance(1.0)  # settle at rest
    m.write(cmd())
    r = replies(m)[0]
    assert r.homed
    expected = tuple(int(round(float(c))) for c in kin.position_to_encoders(rest))
    assert r.encoders == expected


def test_homing_needs_pull_out_then_push_in_and_is_lost_without_the_homing_bit():
    clock = ManualClock()
    grip = grips.ScriptedGrip(lambda t: (0.0, 0.0, 0.125))  # never pulled out
    m = loaded_mock(grip=grip, clock=clock)
    for _ in range(50):
        clock.advance(0.01)
        m.write(cmd())
    assert m.homing == 0
    grip.path = homing_path()
    m2 = loaded_mock(grip=grips.ScriptedGrip(homing_path()), clock=clock)
    home_mock(m2, clock)
    m2.write(cmd(flags=CommandFlags.GREEN))  # homing bit missing
    assert replies(m2)[-1].homing == 0


def test_torque_acts_only_for_the_hold_time_after_each_command():
    clock = ManualClock()
    m = loaded_mock(grip=grips.ScriptedGrip(), clock=clock, torque_hold_s=0.004)
    m.write(cmd((-500, -500, -500)))
    f = kin.force_from_commands(grips.REST_M, (-500, -500, -500))
    clock.advance(0.002)
    m.advance()
    np.testing.assert_allclose(m.force_on_grip(), f)
    assert f[2] > 0  # negative commands push the grip out (+z)
    clock.advance(0.003)
    m.advance()
    np.testing.assert_array_equal(m.force_on_grip(), np.zeros(3))


def _run_hand(force_device_n, steps=1500):
    """1.5 s of a hand moving along x, with a constant guidance force streamed at 1 kHz."""
    clock = ManualClock()
    hand = grips.HandModel(target=lambda t: (0.02 * np.sin(2 * t), 0.0, 0.125))
    m = loaded_mock(grip=hand, clock=clock)
    path = []
    for _ in range(steps):
        clock.advance(0.001)
        p = hand.position_m.copy()
        motors = kin.motor_commands(p, force_device_n, max_command=32767).commands
        m.write(cmd(motors))
        m.read(64, 0.0)
        path.append(p)
    return np.array(path)


def test_hand_model_guidance_force_visibly_changes_the_grip_motion():
    free = _run_hand((0.0, 0.0, 0.0))
    guided = _run_hand((0.0, 2.0, 0.0))
    # the free hand stays on its line; 2 N along +y pulls it about 2 / 150 m = 13 mm off it
    assert np.abs(free[:, 1]).max() < 1e-4
    offset = guided[-300:, 1].mean()
    assert offset == pytest.approx(2.0 / 150.0, rel=0.15)
    # and the motion along x is still the hand's
    np.testing.assert_allclose(guided[-300:, 0], free[-300:, 0], atol=2e-3)


def test_scripted_grip_ignores_forces_but_records_them():
    clock = ManualClock()
    grip = grips.ScriptedGrip(lambda t: (0.0, 0.0, 0.12))
    m = loaded_mock(grip=grip, clock=clock)
    m.write(cmd((-1000, -1000, -1000)))
    clock.advance(0.001)
    m.advance()
    np.testing.assert_array_equal(grip.position_m, (0.0, 0.0, 0.12))
    assert grip.last_force_n[2] > 0


def test_injected_split_merge_garbage_and_drop_faults():
    m = loaded_mock(faults=fm.MockFaults(split_every=2))
    m.write(cmd()), m.read(64, 0.0)
    m.write(cmd())
    first, second = m.read(64, 0.0), m.read(64, 0.0)
    assert (len(first), len(second)) == (7, 9)

    m = loaded_mock(faults=fm.MockFaults(merge_every=1))
    m.write(cmd())
    assert m.read(64, 0.0) == b""  # held back...
    m.write(cmd())
    assert len(m.read(64, 0.0)) == 32  # ...and sent with the next one

    m = loaded_mock(faults=fm.MockFaults(garbage_every=1))
    m.write(cmd())
    data = m.read(64, 0.0)
    assert data.startswith(b"<AB") and len(codec.FrameReader().feed(data)) == 1

    m = loaded_mock(faults=fm.MockFaults(drop_replies=1))
    m.write(cmd())
    assert m.read(64, 0.001) == b"" and m.commands == 1
    m.write(cmd())
    assert len(replies(m)) == 1


def test_injected_read_error_and_disappearing_device():
    m = loaded_mock(faults=fm.MockFaults(read_errors=1))
    m.write(cmd())
    with pytest.raises(TransportError, match="injected"):
        m.read(64, 0.0)
    assert len(replies(m)) == 1  # the reply is still there afterwards

    m = loaded_mock(faults=fm.MockFaults(disappear_after_commands=2))
    m.write(cmd()), m.read(64, 0.0)
    m.write(cmd())
    with pytest.raises(DeviceGone):
        m.read(64, 0.0)
    with pytest.raises(DeviceGone):
        m.write(cmd())


def test_a_slow_start_does_not_make_the_scripted_homing_gesture_happen_unseen():
    from drivers.falcon.device import FalconDevice

    from .falcon_support import home

    def rig(restart: bool):
        clock = ManualClock()
        grip = grips.ScriptedGrip(grips.homing_motion(start_s=0.05, duration_s=0.3))
        mock = loaded_mock(grip=grip, clock=clock)
        clock.advance(5.0)  # bus set-up, a loaded machine...
        if restart:
            mock.restart_clock()
        return clock, FalconDevice(mock, clock_ns=clock.ns)

    clock, dev = rig(restart=True)
    assert home(clock, dev).homed
    clock, dev = rig(restart=False)
    with pytest.raises(AssertionError, match="never homed"):
        home(clock, dev)
