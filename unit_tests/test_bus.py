"""The bus seam: the in-process backend, and the loopback-only Zenoh configuration."""

from __future__ import annotations

import json

import pytest

from drivers.bus import LocalBus, is_loopback_endpoint, loopback_config


def test_local_bus_delivers_to_every_subscriber_of_the_key_only():
    bus = LocalBus()
    got_a, got_b = [], []
    bus.subscribe("k/a", got_a.append)
    bus.subscribe("k/a", got_b.append)
    bus.subscribe("k/other", lambda b: pytest.fail("wrong key"))
    bus.publish("k/a", b"\x01\x02")
    assert got_a == got_b == [b"\x01\x02"]
    bus.close()
    with pytest.raises(RuntimeError, match="closed"):
        bus.publish("k/a", b"")


@pytest.mark.parametrize("endpoint", ["tcp/10.0.0.5:7447", "tcp/0.0.0.0:7447", "udp/192.168.1.2:7447", "tcp/example.org:7447", "tcp/127.evil.example:7447"])
def test_zenoh_config_refuses_any_endpoint_off_loopback(endpoint):
    with pytest.raises(ValueError, match="loopback"):
        loopback_config(listen=[endpoint])
    with pytest.raises(ValueError, match="loopback"):
        loopback_config(connect=[endpoint])


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/127.3.4.5:1", "udp/127.0.0.1:9", "tcp/[::1]:7447", "tcp/localhost:7447"])
def test_loopback_endpoints_are_accepted(endpoint):
    assert is_loopback_endpoint(endpoint)


@pytest.mark.parametrize("endpoint", ["tcp/127.evil.example:7447", "tcp/127.0.0.1", "tls/127.0.0.1:7447", "127.0.0.1:7447", "tcp/[::2]:7447"])
def test_lookalike_endpoints_are_not_loopback(endpoint):
    assert not is_loopback_endpoint(endpoint)


def test_zenoh_config_is_peer_mode_with_scouting_off_and_only_the_given_endpoints():
    doc = json.loads(str(loopback_config(listen=["tcp/127.0.0.1:7447"], connect=["tcp/127.0.0.1:7448"])))
    assert doc["mode"] == "peer"
    assert doc["scouting"]["multicast"]["enabled"] is False
    assert doc["scouting"]["gossip"]["enabled"] is False
    assert doc["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert doc["connect"]["endpoints"] == ["tcp/127.0.0.1:7448"]


def _zenoh_pair():
    from drivers.bus import ZenohBus
    from twin.rig import free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    return ZenohBus(listen=[ep]), ZenohBus(connect=[ep])


@pytest.mark.parametrize("backend", ["local", "zenoh"])
def test_a_mailbox_keeps_the_newest_payloads_oldest_first_and_empties_when_drained(backend):
    import time

    from drivers.bus import LocalBus

    if backend == "local":
        rx = tx = LocalBus()
    else:
        rx, tx = _zenoh_pair()
    try:
        box = rx.mailbox("mb/test", 8)
        probe = rx.mailbox("mb/probe", 1)
        deadline = time.monotonic() + 10.0
        while not probe.drain():  # the route is up once a probe gets through (zenoh declares asynchronously)
            assert time.monotonic() < deadline, "no route to the subscriber"
            tx.publish("mb/probe", b"p")
            time.sleep(0.01)
        for i in range(100):
            tx.publish("mb/test", i.to_bytes(2, "little"))
        got: list[int] = []
        while len(got) < 8 and time.monotonic() < deadline:
            got += [int.from_bytes(b, "little") for b in box.drain()]
            if got and got[-1] == 99:
                break
            time.sleep(0.005)
        assert got[-1] == 99 and got == sorted(got) and len(got) <= 8 * 2
        assert box.drain() == []
    finally:
        rx.close()
        if tx is not rx:
            tx.close()
