"""One bus interface with two backends: Zenoh between processes, and in-process for tests.

Modelled on python-can: nodes are written against :class:`Bus`; a node's logic is
unit-tested on :class:`LocalBus`, and the HIL tests run the nodes on :class:`ZenohBus`
between processes. Only raw bytes travel; the layouts are in :mod:`drivers.wire`. Both
backends pass the same contract suite (``unit_tests/test_bus.py``).

The contract, what a node may assume on either backend:

**Threads.** A callback never runs on the publisher's thread. On Zenoh each subscription
has a Python thread of its own (eclipse-zenoh 1.x runs a plain callable as
``handlers.Callback(indirect=True)``); on :class:`LocalBus` one dispatcher thread per bus
runs every callback of that bus. The callbacks of one subscription never run concurrently;
callbacks of different subscriptions may (on Zenoh), so state they share with each other or
with the node's own thread needs a lock. While a callback runs, later payloads of its
subscription wait: keep callbacks short.

**Order.** The payloads one bus object publishes on one key reach each subscription in
publish order. Nothing is promised between different keys or between different publishers.

**Delivery is best effort.** A payload reaches the subscriptions whose route exists when it
is published. Zenoh declares a subscription to its peers asynchronously, so what is
published before the link is up or just after a peer subscribed is lost; Zenoh also drops
payloads under congestion (``CongestionControl.DROP``, its default). A stream that must
not lose records unnoticed carries sequence numbers (:mod:`drivers.wire`), so the consumer
sees the gaps. :class:`LocalBus` loses nothing while it is open.

**Mailboxes.** ``mailbox(key, capacity)`` keeps the newest ``capacity`` payloads of a key
without running any Python per payload (Zenoh's ``RingChannel``, filled on Zenoh's own
threads; a bounded deque filled inside :meth:`LocalBus.publish`). When it is full, a new
payload overwrites the oldest one: the newest always wins. ``drain()`` returns what is
held, oldest first, and empties the box. Neither backend counts what was overwritten
(Zenoh's ring does not report it); a consumer that needs that count follows the records'
sequence numbers.

**Errors in callbacks.** An exception raised by a callback does not end its subscription:
Zenoh prints it to stderr and goes on; :class:`LocalBus` logs it, goes on, and raises it as
:class:`SubscriberError` from its next :meth:`~LocalBus.flush` or :meth:`~LocalBus.close`.

**Closing.** Both backends are context managers, and ``close()`` may be called any number of
times. Once ``close()`` returns, no callback starts and payloads not yet delivered are
dropped; a callback already under way is not interrupted (:meth:`LocalBus.close` waits for
it unless it is called from a callback). After ``close()``, ``publish``, ``subscribe``,
``mailbox`` and ``Mailbox.drain`` raise :class:`BusClosedError`.
``Subscription.unsubscribe()`` does the same for one subscription and may also be called
twice.

Zenoh configuration is loopback-only by default: multicast and gossip scouting off,
listening and connecting on 127.0.0.1 endpoints given explicitly. A node deployed across a
lab's machines gets its ``zenoh.Config`` from :mod:`drivers.bus_config` (TLS with mutual
authentication, access control per certificate, a router) and passes it as ``config``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

Callback = Callable[[bytes], None]

_log = logging.getLogger("pcnl.bus")


class BusError(RuntimeError):
    """A bus was used in a way its contract does not allow."""


class BusClosedError(BusError):
    """The bus was already closed."""


class SubscriberError(BusError):
    """A subscriber's callback raised (LocalBus reports it from ``flush()`` or ``close()``)."""


class Subscription(Protocol):
    def unsubscribe(self) -> None:
        """Stop delivering to this subscription's callback; safe to call twice."""


class Mailbox(Protocol):
    """The newest ``capacity`` payloads of a key; ``drain()`` returns them oldest first and
    empties the box (the overwritten ones are not counted: follow the records' sequence numbers)."""

    def drain(self) -> list[bytes]: ...


class Bus(Protocol):
    """What a node is written against; the contract is in this module's docstring."""

    @property
    def closed(self) -> bool: ...

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key: str, callback: Callback) -> Subscription: ...

    def mailbox(self, key: str, capacity: int) -> Mailbox: ...

    def close(self) -> None: ...

    def __enter__(self) -> Bus: ...

    def __exit__(self, *exc) -> None: ...


def _closed_error(bus: object) -> BusClosedError:
    return BusClosedError(f"this {type(bus).__name__} is closed; open a new bus to publish or subscribe again")


def _check_capacity(capacity: int) -> None:
    if capacity < 1:
        raise ValueError(f"a mailbox must hold at least one payload (capacity {capacity} given)")


class _Subscription:
    """One callback subscription: delivers while active; ``release`` runs once, on unsubscribe."""

    def __init__(self, callback: Callback, release: Callable[[_Subscription], None]):
        self._callback = callback
        self._release = release
        self._active = True
        self._lock = threading.Lock()

    def deliver(self, payload: bytes) -> None:
        if self._active:
            self._callback(payload)

    def deactivate(self) -> bool:
        """Stop delivering; True the first time."""
        with self._lock:
            was_active, self._active = self._active, False
        return was_active

    def unsubscribe(self) -> None:
        if self.deactivate():
            self._release(self)


class _DequeMailbox:
    def __init__(self, capacity: int, bus: LocalBus):
        self._q: deque[bytes] = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self._bus = bus

    def put(self, payload: bytes) -> None:
        with self._lock:
            self._q.append(payload)

    def drain(self) -> list[bytes]:
        if self._bus.closed:
            raise _closed_error(self._bus)
        with self._lock:
            out = list(self._q)
            self._q.clear()
        return out


class LocalBus:
    """An in-process bus with the Zenoh backend's contract (see the module docstring).

    Callbacks run on the bus's one dispatcher thread, in publish order across all keys;
    mailboxes are filled inside :meth:`publish`. :meth:`flush` waits until every callback
    due so far has run: a test publishes, flushes, then looks at what its callbacks saw.
    """

    def __init__(self) -> None:
        self._subs: dict[str, list[_Subscription]] = defaultdict(list)
        self._boxes: dict[str, list[_DequeMailbox]] = defaultdict(list)
        self._queue: deque[tuple[bytes, tuple[_Subscription, ...]]] = deque()
        self._busy = False
        self._closed = False
        self._state = threading.Condition()
        self._failures: list[BaseException] = []
        self._dispatcher = threading.Thread(target=self._dispatch, name="local-bus-dispatcher", daemon=True)
        self._dispatcher.start()

    @property
    def closed(self) -> bool:
        return self._closed

    def publish(self, key: str, payload: bytes) -> None:
        payload = bytes(payload)
        with self._state:
            if self._closed:
                raise _closed_error(self)
            for box in self._boxes.get(key, ()):
                box.put(payload)
            subs = tuple(self._subs.get(key, ()))
            if subs:
                self._queue.append((payload, subs))
                self._state.notify_all()

    def subscribe(self, key: str, callback: Callback) -> Subscription:
        def release(sub: _Subscription) -> None:
            with self._state:
                if sub in self._subs.get(key, ()):
                    self._subs[key].remove(sub)

        sub = _Subscription(callback, release)
        with self._state:
            if self._closed:
                raise _closed_error(self)
            self._subs[key].append(sub)
        return sub

    def mailbox(self, key: str, capacity: int) -> Mailbox:
        _check_capacity(capacity)
        box = _DequeMailbox(capacity, self)
        with self._state:
            if self._closed:
                raise _closed_error(self)
            self._boxes[key].append(box)
        return box

    def flush(self, timeout_s: float = 5.0) -> None:
        """Wait until every callback due so far has run, including for payloads the callbacks
        published meanwhile; then raise :class:`SubscriberError` if a callback raised since the
        last report. :class:`TimeoutError` if that takes longer than ``timeout_s``."""
        if threading.current_thread() is self._dispatcher:
            raise BusError("flush() was called from a callback of the same LocalBus; it would wait for itself")
        deadline = time.monotonic() + timeout_s
        with self._state:
            while (self._queue or self._busy) and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"LocalBus: {len(self._queue) + self._busy} deliveries still pending after {timeout_s} s "
                        "(a callback is blocked, or callbacks keep publishing to each other)"
                    )
                self._state.wait(remaining)
            if self._closed:
                raise _closed_error(self)
        self._report_failures()

    def close(self, timeout_s: float = 5.0) -> None:
        """Drop what is not yet delivered, stop the dispatcher (waiting up to ``timeout_s`` for a
        callback under way, unless called from one), then report callback failures."""
        with self._state:
            subs = [s for per_key in self._subs.values() for s in per_key]
            self._closed = True
            self._queue.clear()
            self._subs.clear()
            self._boxes.clear()
            self._state.notify_all()
        for sub in subs:
            sub.deactivate()
        if threading.current_thread() is not self._dispatcher:
            self._dispatcher.join(timeout_s)
            if self._dispatcher.is_alive():
                raise TimeoutError(f"LocalBus: a callback did not return within {timeout_s} s of close()")
        self._report_failures()

    def __enter__(self) -> LocalBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _dispatch(self) -> None:
        while True:
            with self._state:
                self._busy = False
                self._state.notify_all()
                while not self._queue and not self._closed:
                    self._state.wait()
                if self._closed:
                    return
                payload, subs = self._queue.popleft()
                self._busy = True
            for sub in subs:
                try:
                    sub.deliver(payload)
                except BaseException as exc:  # a failing callback must not end delivery to the others
                    _log.exception("a LocalBus subscriber callback raised")
                    with self._state:
                        self._failures.append(exc)

    def _report_failures(self) -> None:
        with self._state:
            failures, self._failures = self._failures, []
        if failures:
            more = f" (and {len(failures) - 1} more)" if len(failures) > 1 else ""
            raise SubscriberError(f"a subscriber callback raised {failures[0]!r}{more}") from failures[0]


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


#: Zenoh's link batch and receive buffer (bytes) for every node of the product: our records are under
#: 1 KB (a larger one is fragmented), and Zenoh's 64 KB default made a node's resident memory climb in
#: 3-6 MB steps each time it was stopped and resumed while its peers kept sending (the soak's SIGSTOPs;
#: a bare Zenoh pub/sub node: +15 to +18 MB over six 2 s stops with 64 KB, +3 MB with 8 KB)
ZENOH_LINK_BATCH_BYTES = 8192
#: the Zenoh configuration keys that carry it (the product's defaults: also drivers.bus_config.product_defaults)
ZENOH_LINK_DEFAULTS = {
    "transport/link/tx/batch_size": ZENOH_LINK_BATCH_BYTES,
    "transport/link/rx/buffer_size": ZENOH_LINK_BATCH_BYTES,
}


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
    for key, value in ZENOH_LINK_DEFAULTS.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


class _RingMailbox:
    def __init__(self, subscriber, bus: ZenohBus):
        self._sub = subscriber
        self._bus = bus

    def drain(self) -> list[bytes]:
        if self._bus.closed:
            raise _closed_error(self._bus)
        out: list[bytes] = []
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                return out
            out.append(sample.payload.to_bytes())


class ZenohBus:
    """A Zenoh session behind the :class:`Bus` interface: peer mode on loopback
    (:func:`loopback_config` of ``listen`` and ``connect``), or the ready ``config``
    that :func:`drivers.bus_config.bus_from_args` builds (then no ``listen``/``connect``)."""

    def __init__(self, listen: Sequence[str] = (), connect: Sequence[str] = (), *, config=None):
        import zenoh

        if config is not None and (listen or connect):
            raise ValueError("give ZenohBus either listen/connect endpoints or a config, not both")
        self._zenoh = zenoh
        self.session = zenoh.open(loopback_config(listen, connect) if config is None else config)
        self._pubs: dict[str, Any] = {}  # zenoh publishers
        self._subs: list[_Subscription] = []
        self._lock = threading.Lock()
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self._closed:
                raise _closed_error(self)
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(key)
        try:
            pub.put(bytes(payload))
        except self._zenoh.ZError as exc:
            if self._closed:  # closed by another thread meanwhile
                raise _closed_error(self) from exc
            raise

    def subscribe(self, key: str, callback: Callback) -> Subscription:
        def release(sub: _Subscription) -> None:
            zenoh_sub.undeclare()
            with self._lock:
                if sub in self._subs:
                    self._subs.remove(sub)

        sub = _Subscription(callback, release)
        with self._lock:
            if self._closed:
                raise _closed_error(self)
            zenoh_sub = self.session.declare_subscriber(key, lambda sample: sub.deliver(sample.payload.to_bytes()))
            self._subs.append(sub)
        return sub

    def mailbox(self, key: str, capacity: int) -> Mailbox:
        _check_capacity(capacity)
        with self._lock:
            if self._closed:
                raise _closed_error(self)
            ring = self.session.declare_subscriber(key, self._zenoh.handlers.RingChannel(capacity))
        return _RingMailbox(ring, self)

    def close(self) -> None:
        """Close the session (which undeclares every publisher and subscriber); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs, self._subs = self._subs, []
            self._pubs.clear()
        for sub in subs:
            sub.deactivate()
        self.session.close()

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
