"""The bus seam the twin node records at: :class:`RecordingBus` wraps a :class:`drivers.bus.Bus`.

Every payload it publishes is recorded on its key's ``sent`` channel (log time = the send time);
every payload a mailbox's ``drain()`` returns and every payload delivered to a subscriber is
recorded on the key's ``received`` channel (log time = the receive time on the loop's clock).
The publish time of each is the record's own stamp (``t_mono_ns`` of its header; the log time
for a payload that has no wire-2 header). Records of ``decode_keys`` (the node's own events and
verdicts) are also written, decoded, on a JSON channel, for people and plots.

Recording never changes what the bus does: a recorder that fails or is closed is counted
(:attr:`RecordingBus.record_errors`), and the payload still goes out / still reaches the node.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

from drivers import clock as _clock
from drivers.bus import Bus, Callback, Mailbox, Subscription
from drivers.wire import HEADER, SCHEMAS, Keys, WireError, peek_header
from twin.recording.writer import TOPIC_EVENT, TOPIC_VERDICT, SessionRecorder

TAG_BYTES = 32

EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "pcnl-twin event (drivers.wire.Event) published by the recording node",
    "type": "object",
    "properties": {
        "key": {"type": "string"},
        "seq": {"type": "integer"},
        "severity": {"type": "integer"},
        "code": {"type": "integer"},
        "kind": {"type": "string"},
        "text": {"type": "string"},
    },
    "required": ["key", "seq", "severity", "code", "kind", "text"],
}
VERDICT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "pcnl-twin gate verdict (drivers.wire.GateVerdict) published by the recording node",
    "type": "object",
    "properties": {
        "key": {"type": "string"},
        "seq": {"type": "integer"},
        "request_seq": {"type": "integer"},
        "ok": {"type": "integer"},
        "min_clearance_m": {"type": "number"},
        "surface_angle_deg": {"type": "number"},
        "check_time_s": {"type": "number"},
        "reasons": {"type": "string"},
    },
    "required": ["key", "seq", "request_seq", "ok", "reasons"],
}


def stamp_ns(payload: bytes, default_ns: int) -> int:
    """The record's own stamp (``t_mono_ns``), or ``default_ns`` if it has no wire-2 header."""
    h = peek_header(payload)
    return default_ns if h is None else h.t_mono_ns


def unpack_unverified(payload: bytes) -> tuple[int, Any] | None:
    """(seq, message) of a wire-2 record WITHOUT verifying its tag: only for records the caller
    itself made or trusts (a recording of its own output). None if it does not parse."""
    h = peek_header(payload)
    if h is None:
        return None
    cls = SCHEMAS.get(h.schema_id)
    if cls is None or h.version != cls.VERSION:
        return None
    try:
        return h.seq, cls.unpack_payload(bytes(payload[HEADER.size : len(payload) - TAG_BYTES]))
    except (WireError, TypeError, ValueError):
        return None


def decoded_json(key: str, payload: bytes) -> dict[str, Any]:
    """The fields of a (trusted, unverified) record as a JSON object, with its key and seq."""
    got = unpack_unverified(payload)
    if got is None:
        raise ValueError(f"a record on {key} does not parse")
    seq, msg = got
    obj: dict[str, Any] = {"key": key, "seq": seq}
    for name, _, _ in msg.LAYOUT:
        v = getattr(msg, name)
        obj[name] = list(v) if isinstance(v, tuple) else v
    return obj


def default_decode_keys(keys: Keys) -> dict[str, str]:
    """The keys whose records the twin node also records as JSON: its events and its verdicts."""
    return {keys.twin_event: TOPIC_EVENT, keys.gate_verdict: TOPIC_VERDICT}


class _RecordingMailbox:
    # drain() runs on the loop's thread every tick: one call into the recorder, nothing else
    def __init__(self, inner: Mailbox, key: str, owner: RecordingBus):
        self._inner_drain, self._key, self._owner = inner.drain, key, owner
        self._record_batch, self._clock_ns = owner.recorder.record_bus_batch, owner.clock_ns

    def drain(self) -> list[bytes]:
        payloads = self._inner_drain()
        if payloads:
            try:
                self._record_batch(self._key, payloads, self._clock_ns(), "received")
            except Exception:
                self._owner.record_errors += 1
        return payloads


class RecordingBus:
    """A :class:`drivers.bus.Bus` that records what passes through it (module docstring)."""

    def __init__(
        self,
        inner: Bus,
        recorder: SessionRecorder,
        clock_ns: Callable[[], int] = _clock.stamp_ns,
        decode_keys: Mapping[str, str] | None = None,
    ):
        self.inner = inner
        self.recorder = recorder
        self.clock_ns = clock_ns
        self.decode_keys = dict(decode_keys or {})
        self.record_errors = 0
        # bound once: publish() runs on the loop's thread several times per tick
        self._inner_publish = inner.publish
        self._record_bus = recorder.record_bus

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def _record(self, key: str, payload: bytes, t_ns: int, direction: str) -> None:
        try:
            self.recorder.record_bus(key, payload, t_ns, None, direction)  # the stamp is read on the writer thread
        except Exception:
            self.record_errors += 1

    def publish(self, key: str, payload: bytes) -> None:
        t = self.clock_ns()
        self._inner_publish(key, payload)
        try:
            self._record_bus(key, payload, t, None, "sent")  # the stamp is read on the writer thread
        except Exception:
            self.record_errors += 1
        if key in self.decode_keys:
            self._record_decoded(self.decode_keys[key], key, payload, t)

    def publish_many(self, items: list[tuple[str, bytes]]) -> None:
        """:meth:`publish` of each (key, payload), in order, recorded in one call (a tick's telemetry)."""
        t = self.clock_ns()
        publish = self._inner_publish
        for key, payload in items:
            publish(key, payload)
        try:
            self.recorder.record_bus_sent(items, t)  # the stamps are read on the writer thread
        except Exception:
            self.record_errors += 1
        for key, payload in items:
            if key in self.decode_keys:
                self._record_decoded(self.decode_keys[key], key, payload, t)

    def _record_decoded(self, topic: str, key: str, payload: bytes, t: int) -> None:
        schema = EVENT_SCHEMA if topic == TOPIC_EVENT else VERDICT_SCHEMA if topic == TOPIC_VERDICT else None
        try:  # decoded on the writer thread
            self.recorder.record_computed(topic, functools.partial(decoded_json, key, payload), t, schema)
        except Exception:
            self.record_errors += 1

    def subscribe(self, key: str, callback: Callback) -> Subscription:
        def recorded(payload: bytes) -> None:
            self._record(key, payload, self.clock_ns(), "received")
            callback(payload)

        return self.inner.subscribe(key, recorded)

    def mailbox(self, key: str, capacity: int) -> Mailbox:
        return _RecordingMailbox(self.inner.mailbox(key, capacity), key, self)

    def close(self) -> None:
        self.inner.close()

    def __enter__(self) -> RecordingBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
