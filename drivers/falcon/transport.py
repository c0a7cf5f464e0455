"""The transport seam between the Falcon driver and its USB/FTDI link.

:class:`Transport` is what the firmware loader and the device loop use; the
real implementation is :class:`PyFtdiTransport` (pyftdi, pure Python on pyusb;
libusb-1.0 comes from the OS or the ``libusb-package`` wheel), the software
one is :class:`drivers.falcon.mock.MockFalcon`.

Serial settings per mode (``falcon-protocol.md`` section 1.2): the FTDI stays
in UART mode, 8N1, no flow control; 9600 baud and a 16 ms latency timer for the
boot-loader handshake, 142857 baud (divisor 21) for the upload, 1.5 Mbaud
(divisor 2) and a 1 ms latency timer at run time. :func:`ft232r_line_rate` is
the one model of how the FT232R turns a requested baud into the rate on the wire.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

FALCON_VID = 0x0403
FALCON_PID = 0xCB48

BAUD_HANDSHAKE = 9600
BAUD_UPLOAD = 142857  # FT232R divisor 21, the same as libnifalcon's
BAUD_RUN = 1500000  # FT232R divisor 2 (libnifalcon asks for 1456312)
LATENCY_BOOT_MS = 16
LATENCY_RUN_MS = 1

FT232R_CLOCK_HZ = 3_000_000  # the baud generator's base clock (48 MHz / 16)
FT232R_MIN_BAUD = (FT232R_CLOCK_HZ >> 14) + 1  # 184: the slowest request whose divisor fits its 14 bits
#: the 3-bit sub-integer code the chip expects for each eighth (FTDI AN232B-05; pyftdi's FRAC_DIV_CODE)
_FRAC_CODE = (0, 3, 2, 4, 1, 5, 6, 7)
_FRAC_EIGHTHS = {code: eighths for eighths, code in enumerate(_FRAC_CODE)}


def ft232r_divisor_word(requested_baud: int) -> int:
    """The 17-bit baud divisor word the host sends an FT232R for ``requested_baud``.

    The divisor 3 MHz / baud is rounded to the nearest eighth, n + k/8 (as pyftdi's
    ``Ftdi._convert_baudrate`` and libftdi do); bits 0-13 carry n, bits 14-16 the code of
    k. Two divisors have reserved words: 1 is sent as word 0 (3 Mbaud) and 1.5 as word 1
    (2 Mbaud). Raises ValueError outside 184 .. 3 000 000 baud (as pyftdi does).
    """
    baud = int(requested_baud)
    if not FT232R_MIN_BAUD <= baud <= FT232R_CLOCK_HZ:
        raise ValueError(
            f"an FT232R cannot run at {requested_baud} baud (range {FT232R_MIN_BAUD} .. {FT232R_CLOCK_HZ})"
        )
    eighths = int(round(8 * FT232R_CLOCK_HZ / baud))
    word = (eighths >> 3) | (_FRAC_CODE[eighths & 7] << 14)
    if word == 1:  # divisor 1
        return 0
    if word == 0x4001:  # divisor 1.5
        return 1
    return word


def ft232r_line_rate(requested_baud: int) -> float:
    """The baud rate an FT232R actually runs its UART at when ``requested_baud`` is asked for.

    3 MHz / (n + k/8) for the divisor word of :func:`ft232r_divisor_word`, except the
    reserved words 0 -> 3 Mbaud and 1 -> 2 Mbaud. So 1456312 (libnifalcon's nominal run
    rate) and 1500000 both give 1.5 Mbaud (divisor 2), 115200 gives 115384.6 baud.
    Raises ValueError for a rate the chip cannot be set to.
    """
    word = ft232r_divisor_word(requested_baud)
    if word == 0:
        return float(FT232R_CLOCK_HZ)
    if word == 1:
        return 2.0e6
    eighths = 8 * (word & 0x3FFF) + _FRAC_EIGHTHS[word >> 14]
    return 8.0 * FT232R_CLOCK_HZ / eighths


class TransportError(IOError):
    """A USB read or write failed; the device may still be there."""


class DeviceGone(TransportError):
    """The device disappeared (unplugged, powered off, or closed)."""


@runtime_checkable
class Transport(Protocol):
    """A byte pipe to the Falcon's FTDI chip plus its few control lines."""

    def write(self, data: bytes) -> None:
        """Write all of ``data``. Raises :class:`TransportError` / :class:`DeviceGone`."""

    def read(self, n: int, timeout_s: float) -> bytes:
        """Return up to ``n`` bytes, waiting at most ``timeout_s`` for the first
        ones (``b""`` on timeout). Raises :class:`TransportError` / :class:`DeviceGone`."""

    def set_baud(self, baud: int) -> None: ...

    def set_latency_timer(self, ms: int) -> None: ...

    def set_dtr(self, state: bool) -> None: ...

    def set_rts(self, state: bool) -> None: ...

    def purge(self) -> None:
        """Drop everything in the receive and transmit buffers."""

    def close(self) -> None: ...


def read_exact(transport: Transport, n: int, timeout_s: float) -> bytes:
    """Read until ``n`` bytes arrived or ``timeout_s`` passed; returns what came."""
    deadline = time.monotonic() + timeout_s
    out = bytearray()
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        out += transport.read(n - len(out), left)
    return bytes(out)


def _prime_libusb_backend() -> None:
    """If the ``libusb-package`` wheel is installed, load its bundled libusb-1.0
    into pyusb's libusb1 backend (which caches it, so pyftdi then uses it);
    otherwise pyusb finds the OS library itself."""
    try:
        import libusb_package  # optional
        import usb.backend.libusb1 as libusb1
    except ImportError:
        return
    libusb1.get_backend(find_library=libusb_package.find_library)


class PyFtdiTransport:
    """The real Falcon over pyftdi (``Ftdi().open(vendor=0x0403, product=0xCB48, interface=1)``).

    Errors from pyftdi and pyusb are re-raised as :class:`TransportError`, or
    :class:`DeviceGone` when the device cannot be found or went away.
    """

    def __init__(self, serial: str | None = None, index: int = 0):
        try:
            from pyftdi.ftdi import Ftdi
        except ImportError as exc:  # pragma: no cover - pyftdi is a project dependency
            raise TransportError(f"pyftdi is not importable: {exc}") from exc
        _prime_libusb_backend()
        self._ftdi = Ftdi()
        try:
            self._ftdi.open(vendor=FALCON_VID, product=FALCON_PID, index=index, serial=serial, interface=1)
            self._ftdi.set_line_property(8, 1, "N")
            self._ftdi.set_flowctrl("")
        except Exception as exc:
            raise DeviceGone(
                f"cannot open the Falcon (USB 0403:cb48{', serial ' + serial if serial else ''}): {exc}. "
                "Is it plugged in and powered, is libusb-1.0 installed, and does udev give you access?"
            ) from exc
        self._closed = False

    def _call(self, what: str, fn, *args):
        if self._closed:
            raise DeviceGone(f"{what}: the transport is closed")
        try:
            return fn(*args)
        except Exception as exc:
            text = str(exc)
            gone = any(s in text.lower() for s in ("no such device", "not found", "disconnected", "errno 19"))
            cls = DeviceGone if gone else TransportError
            raise cls(f"USB {what} failed: {text}") from exc

    def write(self, data: bytes) -> None:
        n = self._call("write", self._ftdi.write_data, bytes(data))
        if n != len(data):
            raise TransportError(f"USB write sent {n} of {len(data)} bytes")

    def read(self, n: int, timeout_s: float) -> bytes:
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            data = self._call("read", self._ftdi.read_data_bytes, n, 1)
            if data or time.monotonic() >= deadline:
                return bytes(data)

    def set_baud(self, baud: int) -> None:
        self._call("set baud rate", self._ftdi.set_baudrate, int(baud))

    def set_latency_timer(self, ms: int) -> None:
        self._call("set latency timer", self._ftdi.set_latency_timer, int(ms))

    def set_dtr(self, state: bool) -> None:
        self._call("set DTR", self._ftdi.set_dtr, bool(state))

    def set_rts(self, state: bool) -> None:
        self._call("set RTS", self._ftdi.set_rts, bool(state))

    def purge(self) -> None:
        self._call("purge", self._ftdi.purge_buffers)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._ftdi.close()
            except Exception:
                pass
