"""The pyftdi transport's own logic, with pyftdi's Ftdi class replaced by a recording fake."""

from __future__ import annotations

import pyftdi.ftdi
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from drivers.falcon import transport as tr
from drivers.falcon.mock import MockFalcon


class _PyftdiFT232R(pyftdi.ftdi.Ftdi):
    """pyftdi's own divisor maths for an FT232R (bcdDevice 0x0600, UART mode), without a device."""

    device_version = 0x0600
    is_H_series = False
    is_bitbang_enabled = False


_PYFTDI = _PyftdiFT232R()


def pyftdi_ft232r(requested_baud: int) -> tuple[int, int]:
    """(divisor word as pyftdi sends it: wValue | wIndex << 16, pyftdi's estimate of the line rate in baud)."""
    estimate, value, index = _PYFTDI._convert_baudrate(requested_baud)
    return value | index << 16, estimate


class FakeFtdi:
    fail_open: Exception | None = None
    instances: list[FakeFtdi] = []

    def __init__(self):
        self.calls = []
        self.rx = [b"", b"", b"<AAAA"]
        self.read_error: Exception | None = None
        FakeFtdi.instances.append(self)

    def open(self, **kw):
        self.calls.append(("open", kw))
        if FakeFtdi.fail_open:
            raise FakeFtdi.fail_open

    def __getattr__(self, name):
        def rec(*args):
            self.calls.append((name, args))
            if name == "write_data":
                return len(args[0])
            if name == "read_data_bytes":
                if self.read_error:
                    raise self.read_error
                return bytearray(self.rx.pop(0) if self.rx else b"")
            return None

        return rec


@pytest.fixture
def fake(monkeypatch):
    FakeFtdi.fail_open = None
    FakeFtdi.instances = []
    monkeypatch.setattr(pyftdi.ftdi, "Ftdi", FakeFtdi)
    return FakeFtdi


def test_opens_the_falcon_by_vid_pid_on_interface_1_in_8n1_without_flow_control(fake):
    t = tr.PyFtdiTransport(serial="FTABC")
    f = fake.instances[0]
    assert f.calls[0] == ("open", {"vendor": 0x0403, "product": 0xCB48, "index": 0, "serial": "FTABC", "interface": 1})
    assert ("set_line_property", (8, 1, "N")) in f.calls and ("set_flowctrl", ("",)) in f.calls
    t.set_baud(tr.BAUD_RUN)
    t.set_latency_timer(tr.LATENCY_RUN_MS)
    t.set_dtr(True)
    t.set_rts(False)
    t.purge()
    assert f.calls[-5:] == [
        ("set_baudrate", (1500000,)),
        ("set_latency_timer", (1,)),
        ("set_dtr", (True,)),
        ("set_rts", (False,)),
        ("purge_buffers", ()),
    ]


def test_read_polls_until_data_or_timeout(fake):
    t = tr.PyFtdiTransport()
    assert t.read(16, 1.0) == b"<AAAA"  # two empty USB reads, then data
    assert t.read(16, 0.01) == b""


def test_usb_errors_become_transport_errors_and_a_vanished_device_device_gone(fake):
    t = tr.PyFtdiTransport()
    fake.instances[0].read_error = OSError("[Errno 5] Input/Output Error")
    with pytest.raises(tr.TransportError, match="USB read failed") as e:
        t.read(16, 0.01)
    assert not isinstance(e.value, tr.DeviceGone)
    fake.instances[0].read_error = OSError("[Errno 19] No such device (it may have been disconnected)")
    with pytest.raises(tr.DeviceGone):
        t.read(16, 0.01)
    t.close()
    with pytest.raises(tr.DeviceGone, match="closed"):
        t.write(b"x")


def test_a_missing_device_gives_a_sentence_about_what_to_check(fake):
    fake.fail_open = ValueError("No backend available")
    with pytest.raises(tr.DeviceGone, match="cannot open the Falcon.*libusb"):
        tr.PyFtdiTransport()


def test_mock_and_pyftdi_transports_both_satisfy_the_seam(fake):
    assert isinstance(MockFalcon(), tr.Transport)
    assert isinstance(tr.PyFtdiTransport(), tr.Transport)


# ----------------------------------------------------------------------------- FT232R baud divisor model


@pytest.mark.parametrize(
    "requested_baud, word, line_rate_baud",
    [
        (9600, 0x4138, 9600.0),  # falcon-protocol.md 1.2: the boot-loader handshake
        (142857, 0x0015, 142857.142857),  # divisor 21, the upload as libnifalcon sends it
        (140000, 0x10015, 140350.877193),  # libnifalcon's nominal upload rate: divisor 21.375
        (1456312, 0x0002, 1.5e6),  # libnifalcon's nominal run rate: divisor 2
        (1500000, 0x0002, 1.5e6),
        (115200, 0x001A, 115384.615385),  # divisor 26
        (3000000, 0x0000, 3.0e6),  # divisor 1 is sent as the reserved word 0
        (2000000, 0x0001, 2.0e6),  # divisor 1.5 is sent as the reserved word 1
    ],
)
def test_ft232r_line_rate_of_the_documented_requests(requested_baud, word, line_rate_baud):
    assert tr.ft232r_divisor_word(requested_baud) == word
    assert tr.ft232r_line_rate(requested_baud) == pytest.approx(line_rate_baud, rel=1e-9)


@given(st.integers(min_value=tr.FT232R_MIN_BAUD, max_value=tr.FT232R_CLOCK_HZ))
@example(1456312)
@example(1454545)
@example(1454546)
@example(1548387)
@example(1548388)
@example(184)
def test_ft232r_divisor_word_and_line_rate_agree_with_pyftdi_for_every_requested_baud(requested_baud):
    word, estimate_baud = pyftdi_ft232r(requested_baud)
    assert tr.ft232r_divisor_word(requested_baud) == word
    assert tr.ft232r_line_rate(requested_baud) == pytest.approx(estimate_baud, abs=1.0)  # pyftdi truncates to int


@pytest.mark.parametrize("requested_baud", [0, -9600, tr.FT232R_MIN_BAUD - 1, tr.FT232R_CLOCK_HZ + 1])
def test_ft232r_line_rate_refuses_rates_the_chip_cannot_be_set_to(requested_baud):
    with pytest.raises(ValueError, match="cannot run at"):
        tr.ft232r_line_rate(requested_baud)
