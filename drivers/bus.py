"""One bus interface with two backends: Zenoh (real) and in-process (virtual).

Modelled on python-can: nodes are written against :class:`Bus`; tests of a
node's logic can use :class:`LocalBus`, and the HIL tests use
:class:`ZenohBus` between processes. Only raw bytes travel; the layouts are in
:mod:`drivers.wire`.

Zenoh configuration is loopback-only by default: multicast and gossip
scouting off, listening and connecting on 127.0.0.1 endpoints given
explicitly.
"""

from __future__ import annotations

import json
import threading
from collections import defaultdict
from typing import Callable, Protocol, Sequence

Callback = Callable[[bytes], None]


class Bus(Protocol):
    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key: str, callback: Callback) -> object: ...

    def mailbox(self, key: str, capacity: int) -> "Mailbox": ...

    def close(self) -> None: ...


class Mailbox(Protocol):
    """The newest ``capacity`` payloads of a key, kept without running any Python per sample
    (Zenoh's ring channel; a bounded deque in-process). ``drain()`` returns them oldest first and
    empties the box; older ones were overwritten (a consumer that needs a count of those follows
    the records' sequence numbers)."""

    def drain(self) -> list[bytes]: ...


class _DequeMailbox:
    def __init__(self, capacity: int):
        from collections import deque

        self._q: deque = deque(maxlen=capacity)
        self._lock = threading.Lock()

    def put(self, payload: bytes) -> None:
        with self._lock:
            self._q.append(bytes(payload))

    def drain(self) -> list[bytes]:
        with self._lock:
            out = list(self._q)
            self._q.clear()
        return out


class _RingMailbox:
    def __init__(self, subscriber):
        self._sub = subscriber

    def drain(self) -> list[bytes]:
        out = []
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                return out
            out.append(sample.payload.to_bytes())


class LocalBus:
    """An in-process bus: publish calls every matching subscriber synchronously."""

    def __init__(self) -> None:
        self._subs: dict[str, list[Callback]] = defaultdict(list)
        self._lock = threading.Lock()
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            raise RuntimeError("bus is closed")
        with self._lock:
            subs = list(self._subs.get(key, ()))
        for cb in subs:
            cb(bytes(payload))

    def subscribe(self, key: str, callback: Callback) -> object:
        with self._lock:
            self._subs[key].append(callback)
        return (key, callback)

    def mailbox(self, key: str, capacity: int) -> _DequeMailbox:
        box = _DequeMailbox(capacity)
        self.subscribe(key, box.put)
        return box

    def close(self) -> None:
        self.closed = True
        with self._lock:
            self._subs.clear()


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``tcp/`` or ``udp/`` endpoints on 127.0.0.0/8, ``[::1]`` or ``localhost``."""
    import ipaddress

    proto, sep, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp") or not sep:
        return False
    host, colon, port = rest.rpartition(":")
    if not colon or not port.isdigit():
        return False
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def loopback_config(listen: Sequence[str] = (), connect: Sequence[str] = ()):
    """A zenoh.Config for peer mode on loopback only, scouting off.

    ``listen`` and ``connect`` are endpoints such as ``tcp/127.0.0.1:7447``.
    """
    import zenoh

    for ep in list(listen) + list(connect):
        if not is_loopback_endpoint(ep):
            raise ValueError(f"endpoint {ep!r} is not on loopback; pcnl-twin's default config is loopback only")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


class ZenohBus:
    """A Zenoh session behind the :class:`Bus` interface."""

    def __init__(self, listen: Sequence[str] = (), connect: Sequence[str] = ()):
        import zenoh

        self._zenoh = zenoh
        self.session = zenoh.open(loopback_config(listen, connect))
        self._pubs: dict[str, object] = {}
        self._subs: list[object] = []
        self._lock = threading.Lock()

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self.session.declare_publisher(key)
                self._pubs[key] = pub
        pub.put(bytes(payload))

    def subscribe(self, key: str, callback: Callback) -> object:
        def _on_sample(sample) -> None:
            callback(sample.payload.to_bytes())

        sub = self.session.declare_subscriber(key, _on_sample)
        self._subs.append(sub)
        return sub

    def mailbox(self, key: str, capacity: int) -> _RingMailbox:
        sub = self.session.declare_subscriber(key, self._zenoh.handlers.RingChannel(capacity))
        self._subs.append(sub)
        return _RingMailbox(sub)

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._subs.clear()
        self._pubs.clear()
        self.session.close()

    def __enter__(self) -> "ZenohBus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
