"""Order, replay, stamp and session rules for verified records, shared by every consumer.

:func:`drivers.wire.decode` proves who may speak (the deployment key); a
:class:`StreamGuard` decides whether one verified record may be *acted on*:

- it comes from an allowed sender (``senders``; None allows any key holder);
- it is stamped in this node's time base (``time_base``, default the process's,
  :mod:`drivers.clock`): a stamp in another base cannot be compared with ours at all
  (``time_base``, with a sentence saying what to configure);
- it is not stamped in the future beyond ``future_tolerance_s`` (a broken or
  hostile clock cannot make a record look fresh for longer than it is);
- it is not older than ``max_age_s`` (if set);
- within its stream ``(sender_id, session_id)`` its ``seq`` is strictly newer
  and its stamp not older than the last accepted one (no replay, no re-order);
- it belongs to the *bound* session, following the guard's :class:`Binding`:

  * ``ANY``: every stream is accepted (e.g. operator consoles); streams are
    remembered (bounded) so that none can be replayed;
  * ``FOLLOW``: one stream is followed; another is taken over only after the
    followed one has been silent for ``rebind_after_s`` (a restarted Falcon or
    robot driver), never while it is alive (``foreign_session``);
  * ``EXPLICIT``: nothing is accepted until :meth:`arm` is called; the first
    accepted stream after it is bound, and no other stream is accepted until the
    next :meth:`arm` (the robot driver's approver: a restarted twin is obeyed only
    after the operator re-arms).

Callers pass ``now_ns`` from :func:`drivers.clock.stamp_ns` (the clock the records are
stamped with; never stepped, see :mod:`drivers.clock`). In the synced time base, skew between
two machines shows up as ``from_future`` or ``stale``, and those sentences say what clock offset
they imply. A refusal for the time base or the stamp is also logged (at most once per reason
every 5 s per guard). Thread-safe.

:class:`InputStream` puts a decoder, a guard and a flood budget together for one input key:
``offer(payload, now_ns)`` drops what can be dropped *before* the tag is verified (records
older than the stream's age limit, other sessions while the followed one is live, the
followed session's surplus over its rate), then verifies, decodes and guards the rest.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from enum import Enum

from drivers import clock
from drivers.auth import AuthKey
from drivers.wire import Decoder, Message, Record, peek_header, sender_id_for, time_base_of

_log = logging.getLogger("pcnl.guard")
#: refusals whose sentence is also logged (what an operator must see to fix a lab's clocks or time bases)
_LOGGED = frozenset({"time_base", "from_future", "stale"})
_LOG_INTERVAL_S = 5.0


class Binding(Enum):
    ANY = "any"
    FOLLOW = "follow"
    EXPLICIT = "explicit"


@dataclass(frozen=True)
class GuardVerdict:
    """``ok``, or a stable ``reason`` code with a sentence; ``rebound`` when this record moved the binding."""

    ok: bool
    reason: str
    text: str
    rebound: bool = False


_OK = GuardVerdict(True, "ok", "accepted")
_MAX_STREAMS = 64


class StreamGuard:
    def __init__(
        self,
        what: str,
        *,
        binding: Binding = Binding.FOLLOW,
        senders: frozenset[int] | None = None,
        future_tolerance_s: float = 0.005,
        max_age_s: float | None = None,
        rebind_after_s: float = 0.1,
        time_base: clock.TimeBase | None = None,
    ):
        self.what = what
        #: the time base records must be stamped in (None: this process's, read at every check)
        self.time_base = None if time_base is None else clock.parse_time_base(time_base)
        self.binding = binding
        self.senders = senders
        self.future_tolerance_ns = int(future_tolerance_s * 1e9)
        self.max_age_ns = None if max_age_s is None else int(max_age_s * 1e9)
        self.rebind_after_ns = int(rebind_after_s * 1e9)
        self._streams: OrderedDict[tuple[int, int], tuple[int, int]] = OrderedDict()  # stream -> (seq, t_mono_ns)
        self._bound: tuple[int, int] | None = None
        self._bound_seen_ns = 0  # receive time of the bound stream's last accepted record
        self._armed = binding is not Binding.EXPLICIT
        self.rejected: dict[str, int] = {}
        self.accepted = 0
        self.rebinds = 0
        self._logged_s: dict[str, float] = {}
        self._lock = threading.Lock()

    @classmethod
    def following(cls, what: str, sender: str, rebind_after_s: float = 0.1) -> StreamGuard:
        """A guard of the records of one node identity (``sender``, e.g. ``"twin-node"``) that
        follows its newest stream: a restarted node's new session is taken once the old one has
        been quiet for ``rebind_after_s``."""
        return cls(
            what, binding=Binding.FOLLOW, senders=frozenset({sender_id_for(sender)}), rebind_after_s=rebind_after_s
        )

    # ------------------------------------------------------------------ state

    @property
    def bound_stream(self) -> tuple[int, int] | None:
        return self._bound

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def arm(self) -> None:
        """EXPLICIT binding: accept the next stream that offers a valid record, and only it."""
        with self._lock:
            self._bound = None
            self._armed = True

    def disarm(self) -> None:
        """EXPLICIT binding: accept nothing until the next :meth:`arm`."""
        with self._lock:
            self._armed = False

    # ------------------------------------------------------------------ the rules

    def expected_time_base(self) -> clock.TimeBase:
        """The time base this guard judges stamps in."""
        return clock.time_base() if self.time_base is None else self.time_base

    def _reject(self, reason: str, text: str) -> GuardVerdict:
        n = self.rejected.get(reason, 0) + 1
        self.rejected[reason] = n
        verdict = GuardVerdict(False, reason, f"{self.what}: {text}")
        if reason in _LOGGED:
            t = time.monotonic()
            if t - self._logged_s.get(reason, -_LOG_INTERVAL_S) >= _LOG_INTERVAL_S:
                self._logged_s[reason] = t
                _log.warning("refused (%s, %d so far): %s", reason, n, verdict.text)
        return verdict

    def check(self, rec: Record, now_ns: int) -> GuardVerdict:
        """Accept or refuse ``rec`` (received at ``now_ns``); an accepted record advances its stream."""
        with self._lock:
            if self.senders is not None and rec.sender_id not in self.senders:
                return self._reject("wrong_sender", f"sender 0x{rec.sender_id:08x} may not publish here")
            base = self.expected_time_base()
            if rec.time_base is not base:
                return self._reject("time_base", clock.mismatch_sentence(rec.time_base, base))
            ahead = rec.t_mono_ns - now_ns
            if ahead > self.future_tolerance_ns:
                return self._reject("from_future", clock.future_sentence(ahead, self.future_tolerance_ns, base))
            if self.max_age_ns is not None and now_ns - rec.t_mono_ns > self.max_age_ns:
                return self._reject("stale", clock.stale_sentence(now_ns - rec.t_mono_ns, self.max_age_ns, base))
            stream = rec.stream
            last = self._streams.get(stream)
            if last is not None:
                if rec.seq <= last[0]:
                    return self._reject("replayed", f"seq {rec.seq} is not newer than {last[0]} of its session")
                if rec.t_mono_ns < last[1]:
                    return self._reject("stamp_backwards", "record stamped before the previous one of its session")
            rebound = False
            if self.binding is Binding.FOLLOW:
                if self._bound is not None and stream != self._bound:
                    if now_ns - self._bound_seen_ns <= self.rebind_after_ns:
                        return self._reject(
                            "foreign_session", "another session of this stream is live; the live one is followed"
                        )
                    rebound = True
                if self._bound != stream:
                    self._bound = stream
                    self.rebinds += rebound
            elif self.binding is Binding.EXPLICIT:
                if not self._armed:
                    return self._reject("not_armed", "not armed: the operator must re-arm before any session is obeyed")
                if self._bound is None:
                    self._bound = stream
                    rebound = True
                elif stream != self._bound:
                    return self._reject("foreign_session", "a session other than the one armed by the operator")
            self._streams[stream] = (rec.seq, rec.t_mono_ns)
            self._streams.move_to_end(stream)
            while len(self._streams) > _MAX_STREAMS:
                old, _ = self._streams.popitem(last=False)
                if old == self._bound:  # never forget the bound stream
                    self._streams[old] = _
            if stream == self._bound:
                self._bound_seen_ns = now_ns
            self.accepted += 1
            return GuardVerdict(True, "ok", "accepted", rebound) if rebound else _OK


class InputStream:
    """One input key: decoder, guard, flood budget, counters (newest wins; nothing dropped uncounted).

    The flood budget is a token bucket of ``burst`` records refilled at ``rate_hz`` (about twice
    the device's rate): only an *accepted* record spends a token, so records that fail their tag
    cannot exhaust it; while it is empty the followed session's surplus is dropped before the
    (costlier) verification. Records of another session are dropped unverified while the
    followed one is live, and records stamped older than ``max_age_s`` (a backlog after a pause)
    are dropped unverified too: they could not be acted on and must not spend the budget (unless
    they say they are stamped in another time base: the guard refuses those, saying why).
    The pre-verification drops read the unverified header: they only ever drop, never accept.
    """

    def __init__(
        self, cls: type[Message], key: AuthKey, guard: StreamGuard, rate_hz: float, burst: int, max_age_s: float
    ):
        self.decoder = Decoder(cls, key)
        self.guard = guard
        self.max_age_ns = int(max_age_s * 1e9)
        self.rate_per_ns = rate_hz * 1e-9
        self.burst = float(burst)
        self._tokens = float(burst)
        self._refill_ns = 0
        self._last_accept_ns = -(1 << 62)
        self._unread = False
        self.old_dropped = 0  # before verification: stamped older than the age limit
        self.foreign_dropped = 0  # before verification: not the live session
        self.flood_dropped = 0  # before verification: the flood budget was spent
        self.superseded = 0  # accepted, then replaced before the consumer read it
        self._lock = threading.Lock()

    def _admit(self, payload: bytes, now_ns: int) -> bool:
        h = peek_header(payload)
        if h is None:
            return True  # the decoder says what is wrong with it
        bound = self.guard.bound_stream
        if bound is None:
            return True
        if now_ns - h.t_mono_ns > self.max_age_ns and self._same_base(h.flags):
            self.old_dropped += 1
            return False
        if (h.sender_id, h.session_id) != bound:
            if now_ns - self._last_accept_ns <= self.guard.rebind_after_ns:
                self.foreign_dropped += 1
                return False
            return True
        self._tokens = min(self.burst, self._tokens + (now_ns - self._refill_ns) * self.rate_per_ns)
        self._refill_ns = now_ns
        if self._tokens < 1.0:
            self.flood_dropped += 1
            return False
        return True

    def _same_base(self, flags: int) -> bool:
        """The unverified header says its stamp is in the guard's time base (else its age means nothing:
        it goes on to the guard, which refuses it with the time-base sentence)."""
        return time_base_of(flags) is self.guard.expected_time_base()

    def offer(self, payload: bytes, now_ns: int) -> tuple[Record | None, bool]:
        """(the record if it may be acted on, whether it moved the guard's binding)."""
        with self._lock:
            if not self._admit(payload, now_ns):
                return None, False
        rec = self.decoder.decode(payload)
        if rec is None:
            return None, False
        verdict = self.guard.check(rec, now_ns)
        if not verdict.ok:
            return None, False
        with self._lock:
            self._tokens -= 1.0
            self._last_accept_ns = now_ns
            if self._unread:
                self.superseded += 1
            self._unread = True
        return rec, verdict.rebound

    def take(self, payloads: list[bytes], now_ns: int, max_verify: int = 32) -> tuple[Record | None, bool]:
        """The newest acceptable record of a batch (oldest first, e.g. a drained mailbox).

        Scans from the newest back: records too old or of another live session are skipped on
        their unverified header; at most ``max_verify`` are verified (the rest of a forged flood is
        dropped and counted); the first that verifies and passes the guard wins, and every older
        one is superseded. Bounded work whatever arrives."""
        verified = 0
        for i in range(len(payloads) - 1, -1, -1):
            payload = payloads[i]
            h = peek_header(payload)
            bound = self.guard.bound_stream
            if h is not None and bound is not None:
                if now_ns - h.t_mono_ns > self.max_age_ns and self._same_base(h.flags):
                    self.old_dropped += 1
                    continue
                if (h.sender_id, h.session_id) != bound and now_ns - self._last_accept_ns <= self.guard.rebind_after_ns:
                    self.foreign_dropped += 1
                    continue
            if verified >= max_verify:
                self.flood_dropped += i + 1
                return None, False
            verified += 1
            checked = h is not None and type(payload) is bytes
            if checked and not self.decoder.tag_verifies(payload):
                continue  # forged (counted): the tag alone, without decoding it
            rec = self.decoder.decode(payload, tag_checked=checked)
            if rec is None:
                continue
            verdict = self.guard.check(rec, now_ns)
            if not verdict.ok:
                continue
            self.superseded += i
            self._last_accept_ns = now_ns
            return rec, verdict.rebound
        return None, False

    def mark_read(self) -> None:
        """The consumer took the newest record (the next accepted one does not count as superseding)."""
        with self._lock:
            self._unread = False

    @property
    def rejected_total(self) -> int:
        return self.decoder.rejected_total + self.guard.rejected_total
