"""The Falcon's 16-byte runtime packet protocol (nVent / Novint SDK firmware).

Layout (``falcon-protocol.md`` section 3.1), every frame in both directions::

    byte 0      '<' (0x3C)
    bytes 1-12  three int16 values, 4 nibbles each, least significant first,
                each sent as 0x41 + nibble ('A'..'P')
    byte 13     host->device: 0x41 + flags (HOMING 0x01, GREEN 0x02, BLUE 0x04, RED 0x08)
                device->host: 0x41 + info (low nibble buttons, bits 4..6 homing status)
    byte 14     0x41 (meaning unknown; always sent as 0, ignored when read)
    byte 15     '>' (0x3E)

Host->device values are motor commands, device->host values are encoder
counts. Unlike libnifalcon, the encoder never wraps a value outside int16: it
raises :class:`CodecError`. :class:`FrameReader` resynchronises on a broken
stream by searching for ``'<'`` with ``'>'`` 15 bytes later and a valid body.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag

FRAME_LEN = 16
START = 0x3C
END = 0x3E
BASE = 0x41
INT16_MIN, INT16_MAX = -32768, 32767


class CodecError(ValueError):
    """A value that cannot be encoded, or bytes that are not a valid frame."""


class CommandFlags(IntFlag):
    """Byte 13 of a host->device frame (the code's values, not the doxygen comment's; see 3.2)."""

    NONE = 0
    HOMING = 0x01
    GREEN = 0x02
    BLUE = 0x04
    RED = 0x08


class Buttons(IntFlag):
    """The four buttons of the standard ball grip (low nibble of the reply's info byte)."""

    NONE = 0
    PLUS = 0x1  # far right, seen from the front
    FORWARD = 0x2  # centre forward
    CENTER = 0x4  # centre "circle"
    MINUS = 0x8  # far left
    ALL = PLUS | FORWARD | CENTER | MINUS  # the whole low nibble


@dataclass(frozen=True)
class Command:
    """A decoded host->device frame: three motor commands and the flag bits."""

    motors: tuple[int, int, int]
    flags: int


@dataclass(frozen=True)
class Reply:
    """A decoded device->host frame: three encoder counts, buttons and homing bits."""

    encoders: tuple[int, int, int]
    buttons: int
    homing: int

    @property
    def homed(self) -> bool:
        return self.homing == 0x7


def _put_int16(out: bytearray, value: int, what: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CodecError(f"{what} must be an int, got {type(value).__name__}")
    if not INT16_MIN <= value <= INT16_MAX:
        raise CodecError(f"{what} = {value} is outside int16 [{INT16_MIN}, {INT16_MAX}]; it would wrap on the wire")
    u = value & 0xFFFF
    for shift in (0, 4, 8, 12):
        out.append(BASE + ((u >> shift) & 0xF))


def _get_int16(frame: bytes, start: int) -> int:
    u = 0
    for i in range(4):
        u |= ((frame[start + i] - BASE) & 0xF) << (4 * i)
    return u - 0x10000 if u >= 0x8000 else u


def _check_nibbles(frame: bytes, lo: int, hi: int, what: str) -> None:
    for i in range(lo, hi):
        b = frame[i]
        if not BASE <= b <= BASE + 15:
            raise CodecError(f"{what} byte {i} is 0x{b:02x}, not a nibble character 'A'..'P'")


def _check_shape(frame: bytes, what: str) -> None:
    if len(frame) != FRAME_LEN:
        raise CodecError(f"{what} is {len(frame)} bytes, expected {FRAME_LEN}")
    if frame[0] != START or frame[-1] != END:
        raise CodecError(f"{what} does not start with '<' and end with '>'")


def encode_command(motors, flags: int = 0) -> bytes:
    """Encode one host->device frame. ``motors`` are three int16 motor commands."""
    motors = tuple(motors)
    if len(motors) != 3:
        raise CodecError(f"need 3 motor commands, got {len(motors)}")
    if not 0 <= int(flags) <= 0xF:
        raise CodecError(f"command flags 0x{int(flags):x} do not fit in one nibble")
    out = bytearray([START])
    for i, m in enumerate(motors):
        _put_int16(out, m, f"motor {i + 1} command")
    out.append(BASE + int(flags))
    out.append(BASE)
    out.append(END)
    return bytes(out)


def decode_command(frame: bytes) -> Command:
    """Decode one host->device frame (used by the mock); strict about every byte."""
    frame = bytes(frame)
    _check_shape(frame, "command frame")
    _check_nibbles(frame, 1, 15, "command frame")
    motors = (_get_int16(frame, 1), _get_int16(frame, 5), _get_int16(frame, 9))
    return Command(motors, frame[13] - BASE)


def encode_reply(encoders, buttons: int = 0, homing: int = 0) -> bytes:
    """Encode one device->host frame (used by the mock)."""
    encoders = tuple(encoders)
    if len(encoders) != 3:
        raise CodecError(f"need 3 encoder values, got {len(encoders)}")
    if not 0 <= int(buttons) <= Buttons.ALL:
        raise CodecError(f"buttons 0x{int(buttons):x} do not fit in the low nibble")
    if not 0 <= int(homing) <= 0x7:
        raise CodecError(f"homing bits 0x{int(homing):x} do not fit in bits 4..6")
    out = bytearray([START])
    for i, e in enumerate(encoders):
        _put_int16(out, e, f"encoder {i + 1}")
    out.append(BASE + (int(buttons) | (int(homing) << 4)))
    out.append(BASE)
    out.append(END)
    return bytes(out)


def decode_reply(frame: bytes) -> Reply:
    """Decode one device->host frame. Bytes 1-12 must be nibble characters and
    byte 13 must be 0x41..0xC0 (info 0..0x7F); byte 14 is ignored."""
    frame = bytes(frame)
    _check_shape(frame, "reply frame")
    _check_nibbles(frame, 1, 13, "reply frame")
    info = frame[13] - BASE
    if not 0 <= info <= 0x7F:
        raise CodecError(f"reply frame byte 13 is 0x{frame[13]:02x}, outside 0x41..0xC0")
    encoders = (_get_int16(frame, 1), _get_int16(frame, 5), _get_int16(frame, 9))
    return Reply(encoders, int(info & Buttons.ALL), (info >> 4) & 0x7)


class FrameReader:
    """Reassembles frames from a byte stream split or merged arbitrarily by USB reads.

    ``feed(data)`` returns the complete, valid frames found so far and keeps a
    partial tail for the next call. Bytes that cannot start a valid frame are
    discarded and counted in ``discarded_bytes``; ``malformed_frames`` counts
    candidate frames (``'<'`` ... ``'>'``) whose body failed validation.
    ``decoder`` is :func:`decode_reply` (host side) or :func:`decode_command` (mock side).
    """

    def __init__(self, decoder=decode_reply, max_buffer: int = 4096):
        self._decode = decoder
        self._buf = bytearray()
        self._max = max_buffer
        self.discarded_bytes = 0
        self.malformed_frames = 0

    def reset(self) -> None:
        self._buf.clear()

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list:
        buf = self._buf
        buf.extend(data)
        out = []
        while True:
            start = buf.find(START)
            if start < 0:
                self.discarded_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.discarded_bytes += start
                del buf[:start]
            if len(buf) < FRAME_LEN:
                break
            if buf[FRAME_LEN - 1] != END:
                # not a frame start: drop the '<' and look for the next one
                self.discarded_bytes += 1
                del buf[:1]
                continue
            try:
                out.append(self._decode(bytes(buf[:FRAME_LEN])))
            except CodecError:
                self.malformed_frames += 1
                self.discarded_bytes += 1
                del buf[:1]
                continue
            del buf[:FRAME_LEN]
        if len(buf) > self._max:
            self.discarded_bytes += len(buf) - self._max
            del buf[: len(buf) - self._max]
        return out
