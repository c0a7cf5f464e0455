"""Falcon firmware: boot-table validation and the boot-loader upload sequence.

The Falcon's DSP keeps no firmware: the host uploads it after every power-up
(``falcon-protocol.md`` section 2). The image is Novint's, so this project
never ships one: the user supplies the file, which is checked here as a TI
C2000 8-bit SCI boot table before anything is sent::

    key word 0x08AA (file starts AA 08), 8 reserved words (zero),
    32-bit entry point (high word first),
    blocks of {size in words, 32-bit destination (high word first), data},
    a block size of 0 that ends the table exactly at the end of the file.

All words are 16-bit little endian. :class:`BootTableStream` parses the table
one byte at a time; the validator and the mock (which must know when the
upload is complete) both use it. :func:`build_boot_table` makes synthetic
tables for tests and for ``--mock`` runs.

Upload sequence (section 2): purge, 16 ms latency, 9600 baud, RTS low, DTR low,
DTR high; ``0A 43 0D`` until a reply ends with ``0A 44 2C 0D`` (up to 100
tries); DTR low, 142857 baud, ``'A'`` until the reply ends with ``'A'``; the
image in 62-byte chunks, each echoed byte for byte; then 1 ms latency,
1.5 Mbaud, purge, and success only once a command frame gets a well-formed
reply. The whole sequence is retried (the real device often needs several tries).
"""

from __future__ import annotations

import hashlib
import logging
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from . import codec
from .transport import (
    BAUD_HANDSHAKE,
    BAUD_RUN,
    BAUD_UPLOAD,
    LATENCY_BOOT_MS,
    LATENCY_RUN_MS,
    DeviceGone,
    Transport,
    TransportError,
    read_exact,
)

log = logging.getLogger("pcnl.falcon.firmware")

KEY_WORD = 0x08AA
RESERVED_WORDS = 8
DEFAULT_ENTRY_POINT = 0x003F8002
MAX_IMAGE_BYTES = 1 << 20
HANDSHAKE_REQUEST = b"\x0a\x43\x0d"
HANDSHAKE_REPLY = b"\x0a\x44\x2c\x0d"
AUTOBAUD_BYTE = b"A"
DEFAULT_CHUNK = 62

#: SHA-256 prefixes of the known Novint images (section 2); only used to name a file in logs.
KNOWN_IMAGES = {
    "1119e39c39fab1f3": "nvent_firmware.bin",
    "ae838730": "novint_T0.bin or novint_T2.bin",
    "e0ae3598": "novint_T0.bin or novint_T2.bin",
    "b2700d5c": "test_firmware.bin",
}


class FirmwareError(Exception):
    """Base of the firmware errors."""


class FirmwareFileError(FirmwareError):
    """The firmware file is missing, unreadable or not a boot table."""


class BootTableError(FirmwareFileError):
    """The bytes are not a well-formed boot table; the message says where."""


class FirmwareMissing(FirmwareError):
    """No firmware is running and no firmware file was supplied."""


class FirmwareLoadError(FirmwareError):
    """Every upload attempt failed; the message gives the last reason."""


class _StepFailed(Exception):
    pass


# --------------------------------------------------------------------------- boot table


@dataclass(frozen=True)
class BootBlock:
    destination: int
    size_words: int


@dataclass(frozen=True)
class BootTable:
    entry_point: int
    blocks: tuple[BootBlock, ...]
    size_bytes: int
    sha256: str

    @property
    def known_image(self) -> str | None:
        for prefix, name in KNOWN_IMAGES.items():
            if self.sha256.startswith(prefix):
                return name
        return None


class BootTableStream:
    """Byte-at-a-time boot-table parser.

    ``feed`` returns the number of bytes it consumed (it stops at the end of the
    table). ``done`` is True once the terminating zero-size block was read;
    ``error`` holds a sentence once the bytes cannot be a boot table.
    """

    def __init__(self) -> None:
        self.offset = 0
        self.done = False
        self.error: str | None = None
        self.entry_point = 0
        self.blocks: list[BootBlock] = []
        self._lo: int | None = None
        self._state = "key"
        self._count = 0
        self._hi = 0
        self._size = 0

    def feed(self, data: bytes) -> int:
        used = 0
        for b in data:
            if self.done or self.error:
                break
            used += 1
            self.offset += 1
            if self._lo is None:
                self._lo = b
                continue
            word = self._lo | (b << 8)
            self._lo = None
            self._word(word)
        return used

    def _fail(self, text: str) -> None:
        self.error = f"{text} (at byte {self.offset - 2})"

    def _word(self, w: int) -> None:
        st = self._state
        if st == "key":
            if w != KEY_WORD:
                return self._fail(f"key word is 0x{w:04x}, not 0x{KEY_WORD:04x} (8-bit boot tables start with AA 08)")
            self._state, self._count = "reserved", 0
        elif st == "reserved":
            if w != 0:
                return self._fail(f"reserved word {self._count + 1} is 0x{w:04x}, not 0")
            self._count += 1
            if self._count == RESERVED_WORDS:
                self._state, self._count = "entry", 0
        elif st == "entry":
            if self._count == 0:
                self._hi, self._count = w, 1
            else:
                self.entry_point = (self._hi << 16) | w
                self._state = "size"
        elif st == "size":
            if w == 0:
                if not self.blocks:
                    return self._fail("the table ends before any data block")
                self.done = True
                return None
            self._size, self._state, self._count = w, "dest", 0
        elif st == "dest":
            if self._count == 0:
                self._hi, self._count = w, 1
            else:
                self.blocks.append(BootBlock((self._hi << 16) | w, self._size))
                self._state, self._count = "data", 0
        elif st == "data":
            self._count += 1
            if self._count == self._size:
                self._state = "size"
        return None


def parse_boot_table(data: bytes) -> BootTable:
    """Validate ``data`` as a whole boot table; raises :class:`BootTableError`."""
    data = bytes(data)
    if len(data) > MAX_IMAGE_BYTES:
        raise BootTableError(f"image is {len(data)} bytes, more than the {MAX_IMAGE_BYTES} a Falcon boot table can be")
    if len(data) % 2:
        raise BootTableError(f"image is {len(data)} bytes, an odd number; a boot table is made of 16-bit words")
    s = BootTableStream()
    used = s.feed(data)
    if s.error:
        raise BootTableError(f"not a boot table: {s.error}")
    if not s.done:
        raise BootTableError(
            f"boot table is truncated: it ends after {len(data)} bytes without the zero-size end block"
        )
    if used != len(data):
        raise BootTableError(f"boot table ends at byte {used} but the file has {len(data) - used} more bytes")
    return BootTable(s.entry_point, tuple(s.blocks), len(data), hashlib.sha256(data).hexdigest())


def build_boot_table(blocks: list[tuple[int, bytes]], entry_point: int = DEFAULT_ENTRY_POINT) -> bytes:
    """A synthetic boot table: ``blocks`` are (destination, data) with even-length data."""
    out = bytearray(struct.pack("<H", KEY_WORD))
    out += b"\0\0" * RESERVED_WORDS
    out += struct.pack("<HH", (entry_point >> 16) & 0xFFFF, entry_point & 0xFFFF)
    for dest, payload in blocks:
        if len(payload) % 2 or not payload:
            raise ValueError("block data must be a non-empty, even number of bytes")
        out += struct.pack("<HHH", len(payload) // 2, (dest >> 16) & 0xFFFF, dest & 0xFFFF)
        out += payload
    out += b"\0\0"
    return bytes(out)


def synthetic_image(n_bytes: int = 512) -> bytes:
    """A small synthetic boot table (not Novint's code) for tests and mock runs."""
    payload = bytes((i * 37 + 11) & 0xFF for i in range(n_bytes - n_bytes % 2))
    return build_boot_table([(0x008000, payload)])


def read_firmware_file(path) -> tuple[bytes, BootTable]:
    """Read and validate a user-supplied firmware file; raises :class:`FirmwareFileError`."""
    p = Path(path)
    if not p.exists():
        raise FirmwareFileError(
            f"firmware file {str(p)!r} does not exist. The Falcon firmware is Novint's and is not shipped "
            "with pcnl-twin: pass the path of your own copy (e.g. nvent_firmware.bin)."
        )
    if not p.is_file():
        raise FirmwareFileError(f"firmware path {str(p)!r} is not a regular file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise FirmwareFileError(f"cannot read firmware file {str(p)!r}: {exc}") from exc
    try:
        table = parse_boot_table(data)
    except BootTableError as exc:
        raise BootTableError(f"firmware file {str(p)!r}: {exc}") from exc
    return data, table


# --------------------------------------------------------------------------- upload


@dataclass(frozen=True)
class LoadReport:
    attempts: int  # upload attempts made (1 = first try worked)
    handshake_tries: int  # handshake writes over all attempts
    bytes_uploaded: int
    already_running: bool
    table: BootTable | None


@dataclass(frozen=True)
class LoaderConfig:
    attempts: int = 10
    handshake_tries: int = 100
    handshake_timeout_s: float = 0.05
    autobaud_timeout_s: float = 0.2
    chunk_size: int = DEFAULT_CHUNK
    echo_timeout_s: float = 0.5
    confirm_batches: int = 3
    confirm_tries: int = 20
    confirm_timeout_s: float = 0.005
    check_echo: bool = True


def run_mode(transport: Transport) -> None:
    """Serial settings for normal running: 1 ms latency, 1.5 Mbaud, purged."""
    transport.set_latency_timer(LATENCY_RUN_MS)
    transport.set_baud(BAUD_RUN)
    transport.purge()


def firmware_running(transport: Transport, cfg: LoaderConfig = LoaderConfig()) -> bool:
    """True when a quiet command frame (homing bit, red or green LED, zero torque)
    gets a well-formed 16-byte reply; ``cfg.confirm_batches`` x ``cfg.confirm_tries``
    writes at most. A byte-for-byte echo of the frame (what a boot loader still
    echoing would send) does not count; the LED flag alternates so that a real
    reply cannot look like an echo twice in a row."""
    frames = [
        codec.encode_command((0, 0, 0), codec.CommandFlags.HOMING | led)
        for led in (codec.CommandFlags.RED, codec.CommandFlags.GREEN)
    ]
    for _batch in range(cfg.confirm_batches):
        reader = codec.FrameReader()
        for i in range(cfg.confirm_tries):
            frame = frames[i % 2]
            transport.write(frame)
            deadline = time.monotonic() + cfg.confirm_timeout_s
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                data = transport.read(64, left)
                if data.startswith(frame) or frame in data:
                    continue  # an echo, not a reply
                if reader.feed(data):
                    transport.purge()
                    return True
        transport.purge()
    return False


def _handshake(t: Transport, cfg: LoaderConfig) -> int:
    t.purge()
    t.set_latency_timer(LATENCY_BOOT_MS)
    t.set_baud(BAUD_HANDSHAKE)
    t.set_rts(False)
    t.set_dtr(False)
    t.set_dtr(True)
    for tries in range(1, cfg.handshake_tries + 1):
        t.write(HANDSHAKE_REQUEST)
        got = bytearray()
        deadline = time.monotonic() + cfg.handshake_timeout_s
        while time.monotonic() < deadline:
            got += t.read(512, deadline - time.monotonic())
            if got.endswith(HANDSHAKE_REPLY):
                return tries
    raise _StepFailed(f"no boot-loader handshake reply (0A 44 2C 0D) after {cfg.handshake_tries} tries")


def _autobaud(t: Transport, cfg: LoaderConfig) -> None:
    t.set_dtr(False)
    t.set_baud(BAUD_UPLOAD)
    t.write(AUTOBAUD_BYTE)
    got = bytearray()
    deadline = time.monotonic() + cfg.autobaud_timeout_s
    while time.monotonic() < deadline:
        got += t.read(16, deadline - time.monotonic())
        if got.endswith(AUTOBAUD_BYTE):
            return
    raise _StepFailed(f"the DSP boot loader did not echo 'A' (got {bytes(got).hex() or 'nothing'})")


def _upload(t: Transport, image: bytes, cfg: LoaderConfig) -> None:
    for off in range(0, len(image), cfg.chunk_size):
        chunk = image[off : off + cfg.chunk_size]
        t.write(chunk)
        echo = read_exact(t, len(chunk), cfg.echo_timeout_s)
        if not cfg.check_echo:
            continue
        if len(echo) != len(chunk):
            raise _StepFailed(f"upload echo timed out at byte {off + len(echo)} of {len(image)}")
        if echo != chunk:
            bad = next(i for i in range(len(chunk)) if echo[i] != chunk[i])
            raise _StepFailed(
                f"upload echo mismatch at byte {off + bad}: sent 0x{chunk[bad]:02x}, got 0x{echo[bad]:02x}"
            )


def load_firmware(transport: Transport, image: bytes, cfg: LoaderConfig = LoaderConfig()) -> LoadReport:
    """Validate ``image`` and upload it, retrying the whole sequence up to ``cfg.attempts``
    times. Raises :class:`BootTableError` (nothing sent) or :class:`FirmwareLoadError`.
    :class:`DeviceGone` propagates: there is nothing left to retry on."""
    table = parse_boot_table(image)
    handshakes = 0
    reason = "no attempt made"
    for attempt in range(1, cfg.attempts + 1):
        try:
            handshakes += _handshake(transport, cfg)
            _autobaud(transport, cfg)
            _upload(transport, image, cfg)
            run_mode(transport)
            if firmware_running(transport, cfg):
                log.info(
                    "firmware loaded on attempt %d (%d bytes, %s)",
                    attempt,
                    len(image),
                    table.known_image or "unknown image",
                )
                return LoadReport(attempt, handshakes, len(image), False, table)
            reason = "the device sent no well-formed reply after the upload"
        except _StepFailed as exc:
            reason = str(exc)
            if "handshake" in reason:
                handshakes += cfg.handshake_tries
        except DeviceGone:
            raise
        except TransportError as exc:
            reason = f"USB error: {exc}"
        log.warning("firmware load attempt %d/%d failed: %s", attempt, cfg.attempts, reason)
    raise FirmwareLoadError(f"firmware upload failed after {cfg.attempts} attempts; last failure: {reason}")


def ensure_firmware(
    transport: Transport, image: bytes | None, force: bool = False, cfg: LoaderConfig = LoaderConfig()
) -> LoadReport:
    """Make sure firmware runs: skip the upload when a reply already comes back
    (unless ``force``), else upload ``image``; :class:`FirmwareMissing` if there is none."""
    if image is not None:
        parse_boot_table(image)  # a bad file is an error even when the device is already running
    if not force:
        run_mode(transport)
        if firmware_running(transport, cfg):
            log.info("firmware already running; upload skipped")
            return LoadReport(0, 0, 0, True, None)
    if image is None:
        raise FirmwareMissing(
            "the Falcon has no firmware running and no firmware file was given: pass --firmware PATH "
            "(Novint's image, which pcnl-twin does not ship)"
        )
    return load_firmware(transport, image, cfg)
