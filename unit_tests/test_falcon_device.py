"""The device loop against the mock Falcon: homing, forces, staleness, buttons, faults."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from drivers.falcon import codec, grips
from drivers.falcon import kinematics as kin
from drivers.falcon.codec import Buttons, CommandFlags
from drivers.falcon.device import DeviceConfig, FalconDevice, ForceCommandError
from drivers.falcon.mapping import DEFAULT_MAPPING

from .falcon_support import home, loaded_mock, make_rig, step


def test_every_packet_carries_the_homing_bit_and_the_led_turns_green_once_homed():
    clock, mock, dev = make_rig()
    s = step(clock, dev)
    assert not s.homed and mock.last_command.flags == CommandFlags.HOMING | CommandFlags.RED
    home(clock, dev)
    step(clock, dev)
    assert mock.last_command.flags == CommandFlags.HOMING | CommandFlags.GREEN
    assert all(c.flags & CommandFlags.HOMING for c in mock.command_log)
    assert all(c.flags & CommandFlags.RED for c in list(mock.command_log)[:5])


def test_no_force_before_all_three_arms_are_homed():
    clock, mock, dev = make_rig(grip=grips.ScriptedGrip(lambda t: (0.0, 0.0, 0.125)))  # never homes by itself
    mock.homing = 0b011  # two arms of three
    for _ in range(50):
        dev.set_force_workspace((0.0, 0.0, 3.0))
        s = step(clock, dev)
        assert s.homing == 0b011 and not s.homed and s.commands == (0, 0, 0)
    assert all(c.motors == (0, 0, 0) for c in mock.command_log)
    mock.homing = 0b111
    step(clock, dev, 2)
    dev.set_force_workspace((0.0, 0.0, 3.0))
    assert step(clock, dev).commands != (0, 0, 0)


def test_zero_torque_at_start_and_at_close():
    clock, mock, dev = make_rig()
    dev.set_force_workspace((1.0, 1.0, 1.0))  # a force waiting before the first cycle
    step(clock, dev)
    assert mock.command_log[0].motors == (0, 0, 0)
    home(clock, dev)
    step(clock, dev, 300)
    dev.set_force_workspace((0.0, 0.0, 2.0))
    step(clock, dev)
    assert mock.last_command.motors != (0, 0, 0)
    dev.close()
    assert mock.last_command.motors == (0, 0, 0)


def test_force_command_produces_the_motor_values_the_mapping_predicts():
    rest = (0.012, -0.008, 0.118)
    clock, mock, dev = make_rig(rest=rest)
    home(clock, dev)
    step(clock, dev, 500)  # settle at rest
    f_ws = (1.5, -2.0, 2.5)
    dev.set_force_workspace(f_ws)
    step(clock, dev)
    # independent prediction from the encoders the mock sent and the documented mapping
    p = kin.ForwardKinematics().solve_encoders(mock.encoders).position_m
    np.testing.assert_allclose(p, rest, atol=2e-4)
    expected = kin.motor_commands(p, DEFAULT_MAPPING.force_to_device(f_ws)).commands
    assert mock.last_command.motors == expected
    # and the mock feels the force that was asked for (device frame), to within a count's worth
    np.testing.assert_allclose(mock.force_on_grip(), DEFAULT_MAPPING.force_to_device(f_ws), atol=0.02)


def test_force_is_limited_to_the_safe_maximum():
    clock, mock, dev = make_rig()
    home(clock, dev)
    step(clock, dev, 300)
    dev.set_force_device((0.0, 0.0, 30.0))
    s = step(clock, dev)
    assert np.linalg.norm(s.force_device_n) == pytest.approx(8.0)
    assert max(abs(c) for c in s.commands) < 4095  # this one is not also cut by the command clamp
    np.testing.assert_allclose(mock.force_on_grip(), (0, 0, 8.0), atol=0.05)


def test_stale_force_stream_is_zeroed_with_a_log_line(caplog):
    clock, mock, dev = make_rig(config=DeviceConfig(stale_force_s=0.020))
    home(clock, dev)
    step(clock, dev, 300)
    dev.set_force_device((0.0, 0.0, 2.0))
    with caplog.at_level(logging.WARNING, "pcnl.falcon.device"):
        s = step(clock, dev, 15)  # 15 ms old: still applied
        assert s.force_fresh and mock.last_command.motors != (0, 0, 0)
        s = step(clock, dev, 10)  # 25 ms old: zeroed
    assert not s.force_fresh and mock.last_command.motors == (0, 0, 0)
    assert dev.stats.stale_zeroings == 1
    assert "older than 20 ms: torque zeroed" in caplog.text


def test_a_force_stamped_long_ago_by_its_sender_is_never_applied():
    clock, mock, dev = make_rig()
    home(clock, dev)
    step(clock, dev, 300)
    dev.set_force_device((0.0, 0.0, 2.0), t_mono_ns=clock.ns() - 50_000_000)
    assert step(clock, dev).commands == (0, 0, 0)


@pytest.mark.parametrize("bad", [(float("nan"), 0, 0), (0, 0), (1, 2, float("inf"))])
def test_non_finite_force_is_refused(bad):
    _, _, dev = make_rig()
    with pytest.raises(ForceCommandError, match="finite"):
        dev.set_force_workspace(bad)


def test_button_edges_are_reported_once_per_press_and_release():
    clock, mock, dev = make_rig()
    step(clock, dev)
    mock.set_buttons(Buttons.CENTER)
    s1, s2 = step(clock, dev), step(clock, dev)
    assert (s1.buttons, s1.pressed, s1.released) == (Buttons.CENTER, Buttons.CENTER, 0)
    assert (s2.buttons, s2.pressed, s2.released) == (Buttons.CENTER, 0, 0)
    mock.set_buttons(Buttons.CENTER | Buttons.PLUS)
    assert step(clock, dev).pressed == Buttons.PLUS
    mock.set_buttons(0)
    s = step(clock, dev)
    assert (s.buttons, s.pressed, s.released) == (0, 0, Buttons.CENTER | Buttons.PLUS)


def test_velocity_estimate_follows_a_grip_moving_at_constant_speed():
    v = 0.05  # m/s along x
    grip = grips.ScriptedGrip(lambda t: (0.0, 0.0, 0.125))
    clock, mock, dev = make_rig(grip=grips.ScriptedGrip(grips.homing_motion(start_s=0.0, duration_s=0.3)))
    home(clock, dev)
    step(clock, dev, 400)
    t0 = mock.sim_time_s
    mock.grip = grip
    grip.path = lambda t: (-0.03 + v * (t - t0), 0.0, 0.125)
    s = step(clock, dev, 300)
    np.testing.assert_allclose(s.velocity_device_m_s, (v, 0, 0), atol=0.004)


def test_homing_positions_jump_and_fk_restarts_cleanly():
    clock, mock, dev = make_rig(rest=(0.02, 0.01, 0.11))
    s = step(clock, dev)
    np.testing.assert_allclose(s.position_device_m, kin.HOME_GUESS_M, atol=1e-3)  # encoders frozen at 0
    home(clock, dev)
    s = step(clock, dev, 600)
    np.testing.assert_allclose(s.position_device_m, (0.02, 0.01, 0.11), atol=2e-4)


# --------------------------------------------------------------------------- faults


def _homed_rig(faults):
    clock, mock, dev = make_rig()
    home(clock, dev)
    step(clock, dev, 800)  # the gesture is over and the grip at rest
    good = dev.latest.position_device_m.copy()
    for k, v in faults.items():
        setattr(mock.faults, k, v)
    return clock, mock, dev, good


def test_dropped_reply_is_logged_and_the_next_cycle_recovers(caplog):
    clock, mock, dev, good = _homed_rig({"drop_replies": 1})
    with caplog.at_level(logging.WARNING, "pcnl.falcon.device"):
        s = step(clock, dev)
    assert not s.reply_ok and dev.stats.missed_replies == 1
    assert "no reply within" in caplog.text
    s = step(clock, dev)
    assert s.reply_ok and s.homed
    np.testing.assert_allclose(s.position_device_m, good, atol=1e-6)


def test_usb_read_error_is_logged_and_the_loop_carries_on(caplog):
    clock, mock, dev, good = _homed_rig({"read_errors": 2})
    with caplog.at_level(logging.WARNING, "pcnl.falcon.device"):
        step(clock, dev, 5)
    assert dev.stats.read_errors == 2 and "USB read error" in caplog.text
    assert dev.latest.reply_ok and dev.latest.homed


@pytest.mark.parametrize("fault", ["split_every", "merge_every", "garbage_every"])
def test_split_merged_and_broken_reply_streams_still_give_the_right_position(fault, caplog):
    clock, mock, dev, good = _homed_rig({fault: 3})
    with caplog.at_level(logging.INFO, "pcnl.falcon.device"):
        samples = [step(clock, dev) for _ in range(30)]
    ok = [s for s in samples if s.reply_ok]
    assert len(ok) >= 20
    for s in ok:
        np.testing.assert_allclose(s.position_device_m, good, atol=1e-6)
    if fault == "garbage_every":
        assert dev.stats.discarded_bytes > 0 and "resynchronise" in caplog.text
    if fault == "merge_every":
        assert dev.stats.extra_replies > 0 and dev.stats.missed_replies > 0
        assert "replies arrived together; using the newest" in caplog.text


def test_device_that_disappears_stops_the_loop_with_an_error_and_no_crash(caplog):
    mock = loaded_mock(grip=grips.ScriptedGrip(), clock=time.monotonic)
    faults = []
    dev = FalconDevice(mock, on_fault=lambda kind, text: faults.append(kind))
    with caplog.at_level(logging.ERROR, "pcnl.falcon.device"):
        dev.start()
        deadline = time.monotonic() + 5
        while dev.stats.cycles < 20 and time.monotonic() < deadline:
            time.sleep(0.005)
        mock.unplug()
        dev._thread.join(5)
    assert not dev.running and "DEVICE_LOST" in faults
    assert "Falcon device lost" in caplog.text and dev.failed
    dev.close()  # closing a lost device is quiet


def test_a_device_that_never_answers_is_declared_lost():
    clock, mock, dev = make_rig(config=DeviceConfig(max_consecutive_errors=5, reply_timeout_s=0.0005))
    mock.faults.drop_replies = 10**6
    from drivers.falcon.transport import DeviceGone

    with pytest.raises(DeviceGone, match="5 cycles in a row"):
        step(clock, dev, 10)


def test_threaded_loop_homes_with_a_hand_model_and_closes_cleanly():
    hand = grips.HandModel(target=grips.homing_motion(start_s=0.05, duration_s=0.3))
    mock = loaded_mock(grip=hand, clock=time.monotonic)
    samples = []
    dev = FalconDevice(mock, on_sample=samples.append)
    dev.start()
    deadline = time.monotonic() + 10
    while not dev.homed and time.monotonic() < deadline:
        time.sleep(0.01)
    n = len(samples)
    while len(samples) < n + 50 and time.monotonic() < deadline:
        time.sleep(0.01)
    dev.close()
    assert dev.homed and not dev.running and dev.failed is None
    assert [s.cycle for s in samples] == list(range(1, len(samples) + 1))
    assert mock.last_command.motors == (0, 0, 0)
    assert codec.CommandFlags.GREEN & mock.command_log[-4].flags  # green while homed


def test_a_late_reply_is_dropped_so_the_loop_stays_in_strict_lockstep():
    grip = grips.ScriptedGrip(
        grips.homing_motion(then=lambda t: (0.02 * np.sin(5 * t), 0.0, 0.125), start_s=0.0, duration_s=0.3)
    )
    clock, mock, dev = make_rig(grip=grip)
    home(clock, dev)
    step(clock, dev, 50)
    mock.faults.late_every = 7
    ok = 0
    for _ in range(100):
        s = step(clock, dev)
        if s.reply_ok:
            ok += 1
            assert s.encoders == mock.encoders  # the reply to this cycle's command, not the previous one
    assert ok >= 80 and dev.stats.late_replies >= 10 and dev.stats.missed_replies >= 10
