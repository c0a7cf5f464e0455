"""The bus contract (drivers.bus module docstring), proved on both backends by one suite; the
in-process backend's flush(); the loopback-only Zenoh configuration."""

from __future__ import annotations

import itertools
import json
import threading
import time
from dataclasses import dataclass

import pytest

from drivers.bus import (
    Bus,
    BusClosedError,
    BusError,
    LocalBus,
    SubscriberError,
    ZenohBus,
    is_loopback_endpoint,
    loopback_config,
)
from twin.rig import free_tcp_port, wait_until

T = 10.0  # s, the longest any wait here may take (Zenoh links come up in well under a second)


@dataclass
class Link:
    """A sender and a receiver: one LocalBus playing both, or two Zenoh sessions linked on loopback."""

    tx: Bus
    rx: Bus
    _probes = itertools.count()

    def routes_up(self) -> None:
        """Wait until the sender knows every subscription the receiver declared so far: a probe
        subscription declared after them gets a payload through (a link carries declarations in order)."""
        key = f"probe/{next(self._probes)}"
        probe = self.rx.mailbox(key, 1)
        wait_until(
            lambda: self.tx.publish(key, b"?") or probe.drain(),
            T,
            "a route from the sender to the receiver",
            poll_s=0.01,
        )

    def flush(self) -> None:
        """Report a LocalBus callback failure now rather than at close (a no-op across Zenoh)."""
        if isinstance(self.rx, LocalBus):
            self.rx.flush(T)


@pytest.fixture(params=["local", "zenoh"])
def link(request):
    if request.param == "local":
        bus = LocalBus()
        link = Link(bus, bus)
    else:
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        rx = ZenohBus(listen=[endpoint])
        link = Link(ZenohBus(connect=[endpoint]), rx)
    yield link
    link.tx.close()
    link.rx.close()


class Inbox:
    """A callback that keeps what it is given, and the threads it was called on."""

    def __init__(self):
        self.payloads: list[bytes] = []
        self.threads: set[int] = set()

    def __call__(self, payload: bytes) -> None:
        self.threads.add(threading.get_ident())
        self.payloads.append(payload)

    def wait_for(self, n: int) -> list[bytes]:
        wait_until(lambda: len(self.payloads) >= n, T, f"{n} payloads delivered")
        return self.payloads


def _n(i: int) -> bytes:
    return i.to_bytes(4, "little")


def _ints(payloads) -> list[int]:
    return [int.from_bytes(p, "little") for p in payloads]


# ----------------------------------------------------------------------------- the contract, on both backends


def test_a_payload_reaches_every_subscriber_of_its_key_and_no_other(link):
    a, b, other = Inbox(), Inbox(), Inbox()
    link.rx.subscribe("k/a", a)
    link.rx.subscribe("k/a", b)
    link.rx.subscribe("k/other", other)
    link.routes_up()
    link.tx.publish("k/a", b"\x01\x02")
    link.tx.publish("k/last", b"")
    assert a.wait_for(1) == [b"\x01\x02"] and b.wait_for(1) == [b"\x01\x02"]
    link.flush()
    assert other.payloads == []


def test_the_payloads_of_one_publisher_on_one_key_arrive_in_publish_order(link):
    inbox = Inbox()
    link.rx.subscribe("k/seq", inbox)
    link.routes_up()
    for i in range(200):
        link.tx.publish("k/seq", _n(i))
    assert _ints(inbox.wait_for(200)) == list(range(200))


def test_callbacks_run_off_the_publishers_thread_and_never_two_at_once_for_one_subscription(link):
    inbox, running, overlaps = Inbox(), [0], [0]
    guard = threading.Lock()

    def slow(payload: bytes) -> None:
        with guard:
            running[0] += 1
            overlaps[0] += running[0] > 1
        time.sleep(0.001)  # hold the callback open so that a concurrent second call would overlap it
        with guard:
            running[0] -= 1
        inbox(payload)

    link.rx.subscribe("k/slow", slow)
    link.routes_up()
    for i in range(20):
        link.tx.publish("k/slow", _n(i))
    inbox.wait_for(20)
    assert threading.get_ident() not in inbox.threads
    assert overlaps[0] == 0


def test_a_full_mailbox_keeps_the_newest_payloads_oldest_first_and_a_drain_empties_it(link):
    capacity = 8
    box = link.rx.mailbox("k/box", capacity)
    arrived = Inbox()
    link.rx.subscribe("k/box", arrived)  # tells the test when all 100 have reached the receiver
    link.routes_up()
    for i in range(100):
        link.tx.publish("k/box", _n(i))
    arrived.wait_for(100)
    got = _ints(box.drain())
    assert len(got) == capacity  # full: the oldest were overwritten, not the newest refused
    while got[-1] != 99:  # on Zenoh the last one may still be on its way into the ring
        got += _ints(wait_until(box.drain, T, "the last payload in the mailbox"))
    assert got == list(range(got[0], 100)) and got[0] >= 100 - capacity - 1
    assert box.drain() == []


@pytest.mark.parametrize("capacity", [0, -1])
def test_a_mailbox_must_hold_at_least_one_payload(link, capacity):
    with pytest.raises(ValueError, match="at least one"):
        link.rx.mailbox("k/box", capacity)


def test_an_unsubscribed_callback_gets_nothing_more_and_unsubscribing_twice_is_harmless(link):
    gone, staying = Inbox(), Inbox()
    sub = link.rx.subscribe("k/u", gone)
    link.rx.subscribe("k/u", staying)
    link.routes_up()
    link.tx.publish("k/u", b"1")
    gone.wait_for(1)
    staying.wait_for(1)
    sub.unsubscribe()
    sub.unsubscribe()
    link.tx.publish("k/u", b"2")
    assert staying.wait_for(2) == [b"1", b"2"]
    link.flush()
    assert gone.payloads == [b"1"]


def test_a_callback_that_raises_keeps_its_subscription(link):
    inbox = Inbox()

    def fails_on_the_first(payload: bytes) -> None:
        inbox(payload)
        if payload == b"first":
            raise ValueError("a subscriber's bug")

    link.rx.subscribe("k/fail", fails_on_the_first)
    link.routes_up()
    link.tx.publish("k/fail", b"first")
    link.tx.publish("k/fail", b"second")
    assert inbox.wait_for(2) == [b"first", b"second"]
    if isinstance(link.rx, LocalBus):
        with pytest.raises(SubscriberError, match="a subscriber's bug"):
            link.rx.flush()


def test_close_is_idempotent_and_every_use_after_it_raises_bus_closed(link):
    box = link.rx.mailbox("k/c", 4)
    for bus in {id(b): b for b in (link.tx, link.rx)}.values():
        bus.close()
        bus.close()
        assert bus.closed
        with pytest.raises(BusClosedError, match="closed"):
            bus.publish("k/c", b"late")
        with pytest.raises(BusClosedError):
            bus.subscribe("k/c", Inbox())
        with pytest.raises(BusClosedError):
            bus.mailbox("k/c", 4)
    with pytest.raises(BusClosedError):
        box.drain()


def test_a_closed_bus_starts_no_callback_and_drops_what_it_had_not_delivered(link):
    started, release, inbox = threading.Event(), threading.Event(), Inbox()

    def blocks_on_the_first(payload: bytes) -> None:
        inbox(payload)
        started.set()
        release.wait(T)

    link.rx.subscribe("k/close", blocks_on_the_first)
    link.routes_up()
    for i in range(3):
        link.tx.publish("k/close", _n(i))
    assert started.wait(T)
    closer = threading.Thread(target=link.rx.close)
    closer.start()
    wait_until(lambda: link.rx.closed, T, "the receiver closed")
    release.set()
    closer.join(T)
    assert not closer.is_alive()
    time.sleep(0.2)  # a time window: payloads 1 and 2 would be delivered within it if close() had not dropped them
    assert _ints(inbox.payloads) == [0]


@pytest.mark.parametrize("make_bus", [LocalBus, ZenohBus], ids=["local", "zenoh"])
def test_a_bus_used_as_a_context_manager_is_closed_on_exit(make_bus):
    with make_bus() as bus:
        bus.publish("k/ctx", b"open")
    assert bus.closed
    with pytest.raises(BusClosedError):
        bus.publish("k/ctx", b"closed")


# ----------------------------------------------------------------------------- LocalBus.flush


def test_local_flush_returns_once_every_callback_due_has_run_including_what_callbacks_published():
    with LocalBus() as bus:
        pongs = Inbox()
        bus.subscribe("ping", lambda b: bus.publish("pong", b))
        bus.subscribe("pong", pongs)
        for i in range(50):
            bus.publish("ping", _n(i))
        bus.flush()
        assert _ints(pongs.payloads) == list(range(50))


def test_local_flush_and_close_report_a_callback_failure_once():
    bus = LocalBus()
    bus.subscribe("k", lambda b: 1 / 0)
    bus.publish("k", b"x")
    with pytest.raises(SubscriberError, match="ZeroDivisionError") as failure:
        bus.flush()
    assert isinstance(failure.value.__cause__, ZeroDivisionError)
    bus.flush()
    after = threading.Event()
    bus.subscribe("k/after", lambda b: after.set())
    bus.publish("k", b"y")
    bus.publish("k/after", b"")  # LocalBus delivers in publish order across keys: once this arrives, "y" has failed
    assert after.wait(T)
    with pytest.raises(SubscriberError):
        bus.close()
    bus.close()


def test_local_flush_from_a_callback_is_refused_rather_than_waiting_for_itself():
    with LocalBus() as bus:
        refused = []

        def flushes(payload: bytes) -> None:
            try:
                bus.flush()
            except BusError as exc:
                refused.append(str(exc))

        bus.subscribe("k", flushes)
        bus.publish("k", b"x")
        bus.flush()
        assert refused and "itself" in refused[0]


def test_local_flush_gives_up_after_its_timeout_when_a_callback_blocks():
    release = threading.Event()
    with LocalBus() as bus:
        bus.subscribe("k", lambda b: release.wait(T))
        bus.publish("k", b"x")
        with pytest.raises(TimeoutError, match="pending"):
            bus.flush(timeout_s=0.05)
        release.set()


# ----------------------------------------------------------------------------- the loopback-only Zenoh configuration


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/10.0.0.5:7447",
        "tcp/0.0.0.0:7447",
        "udp/192.168.1.2:7447",
        "tcp/example.org:7447",
        "tcp/127.evil.example:7447",
    ],
)
def test_zenoh_config_refuses_any_endpoint_off_loopback(endpoint):
    with pytest.raises(ValueError, match="loopback"):
        loopback_config(listen=[endpoint])
    with pytest.raises(ValueError, match="loopback"):
        loopback_config(connect=[endpoint])


@pytest.mark.parametrize(
    "endpoint", ["tcp/127.0.0.1:7447", "tcp/127.3.4.5:1", "udp/127.0.0.1:9", "tcp/[::1]:7447", "tcp/localhost:7447"]
)
def test_loopback_endpoints_are_accepted(endpoint):
    assert is_loopback_endpoint(endpoint)


@pytest.mark.parametrize(
    "endpoint", ["tcp/127.evil.example:7447", "tcp/127.0.0.1", "tls/127.0.0.1:7447", "127.0.0.1:7447", "tcp/[::2]:7447"]
)
def test_lookalike_endpoints_are_not_loopback(endpoint):
    assert not is_loopback_endpoint(endpoint)


def test_zenoh_config_is_peer_mode_with_scouting_off_and_only_the_given_endpoints():
    doc = json.loads(str(loopback_config(listen=["tcp/127.0.0.1:7447"], connect=["tcp/127.0.0.1:7448"])))
    assert doc["mode"] == "peer"
    assert doc["scouting"]["multicast"]["enabled"] is False
    assert doc["scouting"]["gossip"]["enabled"] is False
    assert doc["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert doc["connect"]["endpoints"] == ["tcp/127.0.0.1:7448"]
