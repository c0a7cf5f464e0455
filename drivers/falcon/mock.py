"""A software Falcon behind the :class:`~drivers.falcon.transport.Transport` seam.

It behaves as the firmware does at the byte level (``falcon-protocol.md``
sections 2, 3 and 6):

* after a DTR low->high edge it answers ``0A 43 0D`` at 9600 baud with
  ``0A 44 2C 0D``; after DTR goes low it echoes the autobaud ``'A'`` and then
  echoes every uploaded byte while parsing the boot table
  (:class:`~drivers.falcon.firmware.BootTableStream`); a malformed table leaves
  it dead (silent) until the next DTR edge; a complete table starts the firmware;
* running, it answers each well-formed 16-byte command frame received at
  1.5 Mbaud with exactly one reply, sends nothing unsolicited and ignores
  malformed frames;
* a UART understands bytes only at its own line rate: every requested baud is
  turned into the FT232R's line rate (:func:`~drivers.falcon.transport.ft232r_line_rate`)
  and compared with the device's, so libnifalcon's nominal 1456312 baud works
  like 1500000 (both divisor 2) and 115200 does not;
* encoders come from a simulated grip position through the inverse
  kinematics; they stay frozen at 0 until the arm is homed (as users report);
  an arm is homed after it is pulled out past ``homing_out_z_m`` and pushed
  back in past ``homing_in_z_m`` while every command carries the homing bit; a
  command without the homing bit un-homes all arms;
* a command's torque acts on the grip only for ``torque_hold_s`` after it.

The simulated grip is one of :mod:`drivers.falcon.grips` (a
:class:`~drivers.falcon.grips.ScriptedGrip` by default). :class:`MockFaults`
injects faults.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from . import codec
from . import kinematics as kin
from .firmware import HANDSHAKE_REPLY, HANDSHAKE_REQUEST, BootTableStream
from .grips import ScriptedGrip
from .transport import BAUD_HANDSHAKE, BAUD_RUN, DeviceGone, TransportError, ft232r_line_rate

#: the line rates the device's UARTs run at: the PIC boot loader's and the running firmware's
HANDSHAKE_LINE_RATE_BAUD = ft232r_line_rate(BAUD_HANDSHAKE)
RUN_LINE_RATE_BAUD = ft232r_line_rate(BAUD_RUN)


class MockState(Enum):
    OFF = "off"  # powered, DSP idle, waiting for the DTR reset
    BOOT_WAIT_C = "boot_wait_c"  # waiting for the 0A 43 0D handshake
    PIC_READY = "pic_ready"  # handshake answered; DTR low enters the DSP boot loader
    DSP_AUTOBAUD = "dsp_autobaud"  # waiting for 'A'
    DSP_UPLOAD = "dsp_upload"  # echoing the boot table
    DSP_DEAD = "dsp_dead"  # malformed boot table: silent until the next DTR edge
    RUN = "run"  # firmware running


@dataclass
class MockFaults:
    """Faults to inject; counters count down as they fire."""

    fail_handshakes: int = 0  # the first N handshake requests get no reply
    corrupt_echo_at: int | None = None  # corrupt the echo of this upload byte (once)
    handshake_leading_zero: bool = False  # reply 00 0A 44 2C 0D (seen on some hosts)
    autobaud_prefix_13: bool = False  # echo 13 41 instead of 41
    drop_replies: int = 0  # the next N commands get no reply
    split_every: int = 0  # every k-th reply arrives in two reads
    merge_every: int = 0  # every k-th reply is held back and sent with the next one
    garbage_every: int = 0  # every k-th reply is preceded by a broken frame
    late_every: int = 0  # every k-th reply misses the host's first read and arrives just after it
    read_errors: int = 0  # the next N reads raise TransportError
    disappear_after_commands: int | None = None  # the device vanishes after this many commands


class MockFalcon:
    """A packet-faithful software Falcon (see the module docstring)."""

    def __init__(
        self,
        grip=None,
        faults: MockFaults | None = None,
        torque_hold_s: float = 0.004,
        homing_out_z_m: float = 0.160,
        homing_in_z_m: float = 0.140,
        clock: Callable[[], float] = time.monotonic,
        max_substep_s: float = 0.0005,
    ):
        self.grip = grip if grip is not None else ScriptedGrip()
        self.faults = faults if faults is not None else MockFaults()
        self.torque_hold_s = float(torque_hold_s)
        self._theta_out = kin.arm_angles((0.0, 0.0, homing_out_z_m))
        self._theta_in = kin.arm_angles((0.0, 0.0, homing_in_z_m))
        self.clock = clock
        self.max_substep_s = max_substep_s
        # The simulated hand's time starts with the host's first run-mode command (the
        # device loop's first packet), not at construction: firmware upload and bus set-up
        # take a variable time, and a scripted gesture (e.g. homing at 0.3 s) must not be
        # over before the host listens.
        self._t0: float | None = None
        self._t_sim = 0.0
        self._cv = threading.Condition()
        self._out: deque[bytes] = deque()
        self.state = MockState.OFF
        self.baud = BAUD_HANDSHAKE  # as requested by the host
        self.line_rate_baud = HANDSHAKE_LINE_RATE_BAUD  # what the FT232R makes of it
        self.latency_ms = 16
        self.dtr = True
        self.rts = True
        self.gone = False
        self.closed = False
        self._boot_buf = bytearray()
        self._table: BootTableStream | None = None
        self._upload_index = 0
        self._upload_line_rate_baud = 0.0
        self._reader = codec.FrameReader(codec.decode_command)
        self._held_reply: bytes | None = None
        self._late_reply: bytes | None = None
        self._pulled_out = [False, False, False]
        self.homing = 0
        self.buttons_override = 0
        self.encoders = (0, 0, 0)
        # what the host did, for tests
        self.commands = 0
        self.replies = 0
        self.last_command: codec.Command | None = None
        self.command_log: deque[codec.Command] = deque(maxlen=4096)
        self.handshakes_seen = 0
        self.boots = 0
        self.uploaded = bytearray()
        self.ignored_bytes = 0
        self._force_n = np.zeros(3)
        self._force_until = -1.0

    # ------------------------------------------------------------------ helpers for tests

    @property
    def malformed_frames(self) -> int:
        return self._reader.malformed_frames

    @property
    def sim_time_s(self) -> float:
        return self._t_sim

    def unplug(self) -> None:
        """The device disappears: every later call raises :class:`DeviceGone`."""
        with self._cv:
            self.gone = True
            self._cv.notify_all()

    def set_buttons(self, mask: int) -> None:
        with self._cv:
            self.buttons_override = int(mask) & codec.Buttons.ALL

    def force_on_grip(self) -> np.ndarray:
        """The force (N, device frame) the motors currently apply."""
        with self._cv:
            return self._force_n.copy() if self._t_sim < self._force_until else np.zeros(3)

    def restart_clock(self) -> None:
        """Start the simulated hand's time (and its scripted gestures) from zero now.

        The Falcon node calls this with ``--mock`` just before it starts the device
        loop, so that the scripted homing gesture and button presses are timed from
        the loop's start, however long the firmware upload and bus set-up took."""
        with self._cv:
            self._t0 = self.clock()
            self._t_sim = 0.0

    def advance(self) -> None:
        """Bring the simulated grip up to the clock's present."""
        with self._cv:
            self._simulate()

    # ------------------------------------------------------------------ transport

    def _check(self) -> None:
        if self.gone:
            raise DeviceGone("mock Falcon is gone (unplugged)")
        if self.closed:
            raise DeviceGone("mock Falcon transport is closed")

    def write(self, data: bytes) -> None:
        with self._cv:
            self._check()
            data = bytes(data)
            st = self.state
            if st in (MockState.OFF, MockState.DSP_DEAD, MockState.PIC_READY):
                if st is MockState.PIC_READY:
                    self._handshake_bytes(data)
                else:
                    self.ignored_bytes += len(data)
            elif st is MockState.BOOT_WAIT_C:
                self._handshake_bytes(data)
            elif st is MockState.DSP_AUTOBAUD:
                i = data.find(b"A")
                if i < 0:
                    self.ignored_bytes += len(data)
                else:
                    self._send(b"\x13A" if self.faults.autobaud_prefix_13 else b"A")
                    self.state = MockState.DSP_UPLOAD
                    self._upload_line_rate_baud = self.line_rate_baud  # the boot ROM autobauds on 'A'
                    self._table = BootTableStream()
                    self._upload_index = 0
                    self.uploaded = bytearray()
                    if data[i + 1 :]:
                        self._upload_bytes(data[i + 1 :])
            elif st is MockState.DSP_UPLOAD:
                if self.line_rate_baud != self._upload_line_rate_baud:  # garbage to the UART at another line rate
                    self.ignored_bytes += len(data)
                else:
                    self._upload_bytes(data)
            elif st is MockState.RUN:
                self._run_bytes(data)
            self._cv.notify_all()

    def read(self, n: int, timeout_s: float) -> bytes:
        with self._cv:
            self._check()
            if self.faults.read_errors > 0:
                self.faults.read_errors -= 1
                raise TransportError("mock USB read error (injected)")
            if not self._out:
                self._cv.wait_for(lambda: self._out or self.gone, timeout=max(0.0, timeout_s))
                self._check()
                if not self._out:
                    if self._late_reply is not None:  # it arrives just after this read gave up
                        self._out.append(self._late_reply)
                        self._late_reply = None
                    return b""
            chunk = self._out.popleft()
            if len(chunk) > n:
                self._out.appendleft(chunk[n:])
                chunk = chunk[:n]
            return chunk

    def set_baud(self, baud: int) -> None:
        """Request ``baud``; the FT232R runs at :func:`ft232r_line_rate` of it. A rate the chip
        cannot be set to raises :class:`TransportError` (as pyftdi's ValueError does through
        the real transport) and keeps the old rate."""
        with self._cv:
            self._check()
            try:
                line_rate_baud = ft232r_line_rate(baud)
            except ValueError as exc:
                raise TransportError(f"mock FT232R: {exc}") from exc
            self.baud = int(baud)
            self.line_rate_baud = line_rate_baud

    def set_latency_timer(self, ms: int) -> None:
        with self._cv:
            self._check()
            self.latency_ms = int(ms)

    def set_dtr(self, state: bool) -> None:
        with self._cv:
            self._check()
            state = bool(state)
            if state and not self.dtr:  # rising edge: the DSP resets into its boot ROM
                self.state = MockState.BOOT_WAIT_C
                self._boot_buf.clear()
                self._out.clear()
                self.homing = 0
                self._pulled_out = [False, False, False]
                self.encoders = (0, 0, 0)
            elif not state and self.dtr and self.state is MockState.PIC_READY:
                self.state = MockState.DSP_AUTOBAUD
            self.dtr = state

    def set_rts(self, state: bool) -> None:
        with self._cv:
            self._check()
            self.rts = bool(state)

    def purge(self) -> None:
        with self._cv:
            self._check()
            self._out.clear()
            self._held_reply = None
            self._late_reply = None
            self._reader.reset()
            self._boot_buf.clear()

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    # ------------------------------------------------------------------ byte-level behaviour

    def _send(self, data: bytes) -> None:
        self._out.append(bytes(data))

    def _handshake_bytes(self, data: bytes) -> None:
        self._boot_buf += data
        del self._boot_buf[:-64]
        if self.line_rate_baud != HANDSHAKE_LINE_RATE_BAUD or not self._boot_buf.endswith(HANDSHAKE_REQUEST):
            return
        self._boot_buf.clear()
        self.handshakes_seen += 1
        if self.faults.fail_handshakes > 0:
            self.faults.fail_handshakes -= 1
            return
        self._send((b"\x00" if self.faults.handshake_leading_zero else b"") + HANDSHAKE_REPLY)
        self.state = MockState.PIC_READY

    def _upload_bytes(self, data: bytes) -> None:
        table = self._table
        assert table is not None
        echo = bytearray()
        for b in data:
            if self.state is not MockState.DSP_UPLOAD:
                self.ignored_bytes += 1
                continue
            e = b
            if self.faults.corrupt_echo_at is not None and self._upload_index == self.faults.corrupt_echo_at:
                e = b ^ 0xFF
                self.faults.corrupt_echo_at = None
            echo.append(e)
            self.uploaded.append(b)
            self._upload_index += 1
            table.feed(bytes([b]))
            if table.error:
                self.state = MockState.DSP_DEAD
            elif table.done:
                self.state = MockState.RUN
                self.boots += 1
                self._reader.reset()
        if echo:
            self._send(bytes(echo))

    def _run_bytes(self, data: bytes) -> None:
        if self.line_rate_baud != RUN_LINE_RATE_BAUD:  # the UART sees garbage at another line rate
            self.ignored_bytes += len(data)
            return
        for cmd in self._reader.feed(data):
            self._command(cmd)
            if self.gone:
                return

    def _command(self, cmd: codec.Command) -> None:
        if self._t0 is None:
            self._t0 = self.clock()
        self._simulate()
        self.commands += 1
        self.last_command = cmd
        self.command_log.append(cmd)
        f = self.faults
        # homing
        if cmd.flags & codec.CommandFlags.HOMING:
            try:
                th = kin.arm_angles(self.grip.position_m)
            except kin.KinematicsError:
                th = None
            if th is not None:
                for i in range(3):
                    if th[i] > self._theta_out[i]:
                        self._pulled_out[i] = True
                    elif self._pulled_out[i] and th[i] < self._theta_in[i]:
                        self.homing |= 1 << i
        else:
            self.homing = 0
            self._pulled_out = [False, False, False]
        # torque, held for torque_hold_s
        try:
            self._force_n = kin.force_from_commands(self.grip.position_m, cmd.motors)
        except kin.KinematicsError:
            self._force_n = np.zeros(3)
        self._force_until = self._t_sim + self.torque_hold_s
        if f.disappear_after_commands is not None and self.commands >= f.disappear_after_commands:
            self.gone = True
            return
        if f.drop_replies > 0:
            f.drop_replies -= 1
            return
        reply = codec.encode_reply(
            self._encoders(), (self.grip.buttons(self._t_sim) | self.buttons_override) & codec.Buttons.ALL, self.homing
        )
        self.replies += 1
        k = self.replies
        if self._held_reply is not None:
            self._send(self._held_reply + reply)  # merged with the held-back one
            self._held_reply = None
        elif f.merge_every and k % f.merge_every == 0:
            self._held_reply = reply
        elif f.late_every and k % f.late_every == 0:
            self._late_reply = reply
        elif f.split_every and k % f.split_every == 0:
            self._send(reply[:7])
            self._send(reply[7:])
        elif f.garbage_every and k % f.garbage_every == 0:
            self._send(b"<AB" + reply)
        else:
            self._send(reply)

    def _encoders(self) -> tuple[int, int, int]:
        try:
            counts = kin.position_to_encoders(self.grip.position_m)
        except kin.KinematicsError:
            return self.encoders
        enc = []
        for i in range(3):
            if self.homing & (1 << i):
                enc.append(int(max(-32768, min(32767, round(float(counts[i]))))))
            else:
                enc.append(0)  # frozen until homed
        self.encoders = (enc[0], enc[1], enc[2])
        return self.encoders

    def _simulate(self) -> None:
        if self._t0 is None:
            return  # the host has not started the device loop yet: the hand waits
        now = self.clock() - self._t0
        gap = now - self._t_sim
        if gap <= 0:
            return
        t = self._t_sim
        if gap > 0.5:  # a long pause: only the last half second matters
            t = now - 0.5
        while t < now - 1e-12:
            dt = min(self.max_substep_s, now - t)
            force = self._force_n if t < self._force_until else np.zeros(3)
            t += dt
            self.grip.step(t, dt, force)
        self._t_sim = now
