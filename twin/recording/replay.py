"""Deterministic replay of a shadow-mode recording through a fresh twin loop, and its comparison.

The contract (``docs/TEAM-NOTES.md``, "Session recordings"). The twin node records at the bus seam
(:class:`twin.recording.bus.RecordingBus`) and queues each tick at the end of the tick, all on the
loop's thread (the writer thread builds the tick's report in that place: ``SessionRecorder.record_loop``),
so in the file (which keeps the order the recorder received things in)
the records between two tick reports are exactly what that tick drained from its mailboxes and
what it published. The replay builds a :class:`twin.live.TwinLoop` on a
:class:`drivers.bus.LocalBus` with the recording's scene (from the attachments), settings, gate
settings and haptic field (rebuilt, and checked against the recorded field id), with its clock
injected, and for each recorded tick:

1. delivers the operator commands the node received since the previous tick (the clock set to
   their receive time, through the bus, as the node got them);
2. puts the Falcon and robot records that tick drained into the loop's mailboxes;
3. calls ``loop.tick(now_ns, judge_ns=...)`` with the tick's recorded time, its inputs judged at
   their recorded drain time (as the node judged them: by its clock after the drain);
4. compares what the tick published with what was recorded: every ``ApprovedCommand`` (seq,
   request_seq, q bit for bit, valid_for_s, action), every ``GateVerdict`` (request_seq, ok, reason
   codes, clearance and angle bit for bit), and the tick's own gate verdict (ok and reason codes:
   every rejection) and blocking cause. The first difference ends the replay (:class:`Mismatch`).

Inputs are re-tagged with a key made for the replay: the deployment key is never in a recording.
Without ``verify_key`` the recorded inputs are trusted as genuine (the file is the user's own);
with it (``--key-file``) each is verified first and one that does not verify is fed unchanged, so
the fresh loop refuses it as the node did. An operator's reset changes the loop only while a latch
is set; its arrival races the tick on a bus thread, so the replay takes the tick it took effect
in from the recording (its ``OPERATOR_RESET`` event) rather than guess it.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers import clock as _clock
from drivers.auth import AuthKey
from drivers.wire import HEADER, Keys, peek_header
from twin.recording.bus import TAG_BYTES, unpack_unverified
from twin.recording.reader import Recording, RecordingFileError
from twin.recording.writer import TOPIC_RECORDER, TOPIC_TICK, WIRE_ENCODING


class ReplayError(ValueError):
    """A recording that cannot be replayed here (the message says why)."""


@dataclass(frozen=True)
class Mismatch:
    """The first difference between the replay and the recording."""

    tick: int  # 1-based index of the recorded tick
    t_s: float  # seconds after the first recorded tick
    what: str  # "approval", "verdict", "gate", "blocked"
    recorded: str
    replayed: str

    def sentence(self) -> str:
        return (
            f"tick {self.tick} (t = {self.t_s:.3f} s): {self.what} differs: "
            f"recorded {self.recorded}; replayed {self.replayed}"
        )


@dataclass(frozen=True)
class ReplayResult:
    path: str
    ticks: int  # ticks replayed
    approvals: int  # approvals compared (MOVE and STOP)
    verdicts: int  # published gate verdicts compared
    rejections: int  # ticks whose gate verdict was a rejection, compared
    mismatch: Mismatch | None
    truncated: bool
    lost_records: int  # records the recorder reported lost (the comparison stops at the first loss)
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.mismatch is None and self.lost_records == 0


class _Clock:
    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns


class _CaptureBus:
    """The replay loop's bus: a LocalBus whose publications are also kept, in order."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.sent: list[tuple[str, bytes]] = []

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def publish(self, key: str, payload: bytes) -> None:
        self.sent.append((key, bytes(payload)))
        self.inner.publish(key, payload)

    def subscribe(self, key: str, callback: Callable[[bytes], None]) -> Any:
        return self.inner.subscribe(key, callback)

    def mailbox(self, key: str, capacity: int) -> Any:
        return self.inner.mailbox(key, capacity)

    def close(self) -> None:
        self.inner.close()


def retag(payload: bytes, key: AuthKey, verify_key: AuthKey | None = None) -> bytes:
    """The record tagged with ``key`` (header and body unchanged); unchanged if it is no wire-2
    record, or if ``verify_key`` is given and its tag does not verify under it."""
    if peek_header(payload) is None:
        return payload
    body, tag = payload[:-TAG_BYTES], payload[-TAG_BYTES:]
    if verify_key is not None and not verify_key.verify(body, tag):
        return payload
    return body + key.tag(body)


def materialize_scene(rec: Recording, folder: Path) -> Path:
    """Write the recording's scene attachments under ``folder``; the scene file's path."""
    name = rec.info.get("scene_file", "")
    if not name or name not in rec.attachments:
        raise ReplayError(f"{rec.path}: the recording has no scene attached; it cannot be replayed")
    for att, data in rec.attachments.items():
        if not att.startswith("scene/"):
            continue
        rel = Path(att[len("scene/") :])
        if rel.is_absolute() or ".." in rel.parts:
            raise ReplayError(f"{rec.path}: attachment {att!r} names a file outside the scene folder")
        target = folder / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    return folder / name[len("scene/") :]


def _json_meta(rec: Recording, name: str) -> dict[str, Any]:
    text = rec.session.get(name)
    if text is None:
        raise ReplayError(
            f"{rec.path}: the recording has no {name!r} in its session metadata; "
            "only a twin-node recording can be replayed through the loop"
        )
    try:
        obj = json.loads(text)
    except ValueError as exc:
        raise RecordingFileError(f"{rec.path}: session metadata {name!r} is not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise RecordingFileError(f"{rec.path}: session metadata {name!r} is not a JSON object")
    return obj


def _approval_text(seq: int, msg: Any) -> str:
    action = {1: "MOVE", 2: "STOP"}.get(msg.action, str(msg.action))
    q = [float(v) for v in msg.q]
    return f"approval seq {seq} {action} request_seq {msg.request_seq} q {q!r} valid_for {msg.valid_for_s!r} s"


def _verdict_key(msg: Any) -> tuple:
    return (msg.request_seq, msg.ok, msg.reasons, msg.min_clearance_m, msg.surface_angle_deg)


def _verdict_text(msg: Any) -> str:
    return (
        f"verdict request_seq {msg.request_seq} {'ok' if msg.ok else 'REJECTED'} [{msg.reasons}] clearance "
        f"{msg.min_clearance_m!r} m angle {msg.surface_angle_deg!r} deg"
    )


class _Replayer:
    def __init__(
        self, rec: Recording, workdir: Path, *, verify_key: AuthKey | None, gate_overrides: Mapping[str, Any] | None
    ):
        from drivers.bus import LocalBus
        from twin.gate import GateConfig, GateConfigError, SafetyGate
        from twin.live import LiveConfig, LiveConfigError, TwinLoop
        from twin.scene import SceneError, load_scene
        from twin.world import TwinWorld

        self.rec = rec
        if rec.info.get("mode") != "shadow":
            raise ReplayError(
                f"{rec.path}: a {rec.info.get('mode')!r} recording; only a shadow-mode twin-node session is "
                "replayed through the loop (a rehearsal is deterministic: run it again)"
            )
        live = _json_meta(rec, "live_config")
        gate_cfg = _json_meta(rec, "gate_config")
        live["operators"] = tuple(live.get("operators", ()))
        try:
            self.config = LiveConfig(**live)
        except (TypeError, LiveConfigError) as exc:
            raise ReplayError(f"{rec.path}: the recorded loop settings do not fit this pcnl-twin: {exc}") from None
        unknown = sorted(set(gate_overrides or {}) - set(GateConfig.__dataclass_fields__))
        if unknown:
            raise ReplayError(f"unknown gate settings {unknown}")
        gate_cfg.update(gate_overrides or {})
        try:
            self.gate_config = GateConfig(**gate_cfg)
        except (TypeError, GateConfigError) as exc:
            raise ReplayError(f"{rec.path}: the gate settings do not fit this pcnl-twin: {exc}") from None
        self.keys = Keys(rec.session.get("prefix", "pcnl"))
        try:
            self.scene = load_scene(materialize_scene(rec, workdir))
        except SceneError as exc:
            raise ReplayError(f"{rec.path}: the attached scene does not load: {exc}") from None
        field = None
        recorded_field = rec.info.get("field_id", "")
        if rec.session.get("haptics") == "1" and self.config.haptics:
            from haptics.defaults import default_field

            field = default_field(self.scene, target=rec.session.get("stone") or None)
            got = field_id(field)
            if recorded_field and got != recorded_field:
                raise ReplayError(
                    f"{rec.path}: recorded with haptic field {recorded_field}, but this installation builds "
                    f"{got} for the same scene and stone (other demonstrations or field code): the forces "
                    "and so the replay would differ"
                )
        self.gate = SafetyGate(self.scene, self.gate_config)
        self.world = TwinWorld(self.scene)
        self.clock = _Clock()
        self.inner = LocalBus()
        self.bus = _CaptureBus(self.inner)
        self.key = AuthKey.generate()
        self.verify_key = verify_key
        self.loop = TwinLoop(
            self.bus,
            self.scene,
            self.config,
            key=self.key,
            keys=self.keys,
            gate=self.gate,
            world=self.world,
            field=field,
            clock_ns=self.clock,
        )
        self.reports: list = []
        self.loop.add_tick_observer(self.reports.append)

    def close(self) -> None:
        try:
            self.inner.close()
        finally:
            self.world.close()

    # ------------------------------------------------------------------ the pass

    def run(self, realtime: bool = False, on_tick: Callable[[int], None] | None = None) -> ReplayResult:
        k = self.keys
        inputs_keys = {k.falcon_state, k.robot_state}
        ticks = approvals = verdicts = rejections = lost = 0
        t0_ns: int | None = None
        wall0 = time.monotonic()
        seg_inputs: list[tuple[str, bytes]] = []
        seg_drained_ns: int | None = None  # when the node drained this tick's inputs (it judged them then)
        seg_ops: list[tuple[int, bytes]] = []
        seg_appr: list[bytes] = []
        seg_verd: list[bytes] = []
        seg_reset = False
        carried_reset = False
        notes: list[str] = []
        mismatch: Mismatch | None = None
        for m in self.rec.records():
            ch = m.channel
            if ch.message_encoding == WIRE_ENCODING:
                direction = ch.metadata.get("direction")
                if direction == "received":
                    if ch.topic in inputs_keys:
                        seg_inputs.append((ch.topic, m.data))
                        seg_drained_ns = max(seg_drained_ns or m.log_time_ns, m.log_time_ns)
                    elif ch.topic == k.robot_operator:
                        seg_ops.append((m.log_time_ns, m.data))
                elif direction == "sent":
                    if ch.topic == k.approved_command:
                        seg_appr.append(m.data)
                    elif ch.topic == k.gate_verdict:
                        seg_verd.append(m.data)
                    elif ch.topic == k.twin_event:
                        got = unpack_unverified(m.data)
                        seg_reset = seg_reset or (got is not None and got[1].kind == "OPERATOR_RESET")
                continue
            if ch.topic == TOPIC_RECORDER:
                try:
                    report = json.loads(m.data)
                except ValueError:
                    report = {}
                if report.get("kind") == "LOST":
                    lost = int(report.get("lost", 1))
                    notes.append(
                        f"the recorder lost {lost} records before t = "
                        f"{(m.log_time_ns - (t0_ns or m.log_time_ns)) * 1e-9:.3f} s: compared up to there only"
                    )
                    break
                continue
            if ch.topic != TOPIC_TICK:
                continue
            try:
                tick = json.loads(m.data)
                now_ns = int(tick["now_ns"])
            except (ValueError, KeyError, TypeError):
                raise RecordingFileError(f"{self.rec.path}: a tick record is not a tick report") from None
            ticks += 1
            if t0_ns is None:
                t0_ns = now_ns
            if realtime:
                delay = wall0 + (now_ns - t0_ns) * 1e-9 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            carried_reset = self._deliver_operator(seg_ops, seg_reset, carried_reset)
            for key, payload in seg_inputs:
                self.inner.publish(key, retag(payload, self.key, self.verify_key))
            self.bus.sent.clear()
            self.reports.clear()
            self.clock.now_ns = now_ns
            self.loop.tick(now_ns, judge_ns=seg_drained_ns)
            t_s = (now_ns - t0_ns) * 1e-9
            mismatch = self._compare(ticks, t_s, tick, seg_appr, seg_verd)
            approvals += len(seg_appr)
            verdicts += len(seg_verd)
            gate = tick.get("gate")
            rejections += int(gate is not None and not gate.get("ok", True))
            seg_inputs, seg_ops, seg_appr, seg_verd, seg_reset = [], [], [], [], False
            seg_drained_ns = None
            if on_tick is not None:
                on_tick(ticks)
            if mismatch is not None:
                break
        else:
            if seg_appr and not self.rec.truncated and ticks:
                # the node's shutdown: loop.stop() sends a last STOP after the last tick
                self.bus.sent.clear()
                self.loop.stop()
                mismatch = self._compare_approvals(ticks + 1, (self.clock.now_ns - (t0_ns or 0)) * 1e-9, seg_appr)
                approvals += len(seg_appr)
            elif seg_appr:
                notes.append(
                    f"{len(seg_appr)} approvals after the last complete tick were not compared (the file is cut short)"
                )
        if ticks == 0:
            raise ReplayError(f"{self.rec.path}: the recording holds no tick of the loop; nothing to replay")
        return ReplayResult(
            str(self.rec.path), ticks, approvals, verdicts, rejections, mismatch, self.rec.truncated, lost, tuple(notes)
        )

    def _deliver_operator(self, seg_ops: list[tuple[int, bytes]], seg_reset: bool, carried: bool) -> bool:
        loop = self.loop
        for t_ns, payload in seg_ops:
            self.clock.now_ns = t_ns
            self.inner.publish(self.keys.robot_operator, retag(payload, self.key, self.verify_key))
        if seg_ops:
            self.inner.flush()
        with loop._lock:  # the replay decides when the reset took effect (module docstring)
            want = carried or loop._reset_requested
            if loop._latched is not None:
                loop._reset_requested = want and seg_reset
                return want and not seg_reset
            loop._reset_requested = want
            return False

    def _compare(
        self, tick_no: int, t_s: float, tick: dict, seg_appr: list[bytes], seg_verd: list[bytes]
    ) -> Mismatch | None:
        mm = self._compare_approvals(tick_no, t_s, seg_appr)
        if mm is not None:
            return mm
        rep_verd = [unpack_unverified(p) for key, p in self.bus.sent if key == self.keys.gate_verdict]
        rec_verd = [unpack_unverified(p) for p in seg_verd]
        for i in range(max(len(rep_verd), len(rec_verd))):
            a = rec_verd[i] if i < len(rec_verd) else None
            b = rep_verd[i] if i < len(rep_verd) else None
            if a is None or b is None or _verdict_key(a[1]) != _verdict_key(b[1]):
                return Mismatch(
                    tick_no,
                    t_s,
                    "verdict",
                    "nothing" if a is None else _verdict_text(a[1]),
                    "nothing" if b is None else _verdict_text(b[1]),
                )
        report = self.reports[-1] if self.reports else None
        rg = tick.get("gate")
        pg = None if report is None else report.gate
        rec_gate = None if rg is None else (bool(rg.get("ok")), tuple(rg.get("codes", ())))
        rep_gate = None if pg is None else (bool(pg.ok), tuple(pg.codes))
        if rec_gate != rep_gate:
            return Mismatch(tick_no, t_s, "gate", _gate_text(rec_gate), _gate_text(rep_gate))
        rec_blocked = tick.get("blocked_code")
        rep_blocked = None if report is None else report.blocked_code
        if rec_blocked != rep_blocked:
            return Mismatch(tick_no, t_s, "blocked", f"blocked {rec_blocked}", f"blocked {rep_blocked}")
        return None

    def _compare_approvals(self, tick_no: int, t_s: float, seg_appr: list[bytes]) -> Mismatch | None:
        rep = [p for key, p in self.bus.sent if key == self.keys.approved_command]
        for i in range(max(len(rep), len(seg_appr))):
            a = seg_appr[i] if i < len(seg_appr) else None
            b = rep[i] if i < len(rep) else None
            if a is not None and b is not None:
                ha, hb = peek_header(a), peek_header(b)
                if (
                    ha is not None
                    and hb is not None
                    and ha.seq == hb.seq
                    and a[HEADER.size : -TAG_BYTES] == b[HEADER.size : -TAG_BYTES]
                ):
                    continue
            return Mismatch(tick_no, t_s, "approval", _describe_approval(a), _describe_approval(b))
        return None


def _gate_text(g: tuple | None) -> str:
    if g is None:
        return "no step checked"
    return "ok" if g[0] else "REJECTED [" + ",".join(g[1]) + "]"


def _describe_approval(payload: bytes | None) -> str:
    if payload is None:
        return "no approval"
    got = unpack_unverified(payload)
    return "an unreadable approval record" if got is None else _approval_text(*got)


def replay_recording(
    rec: Recording,
    *,
    verify_key: AuthKey | None = None,
    gate_overrides: Mapping[str, Any] | None = None,
    realtime: bool = False,
    on_tick: Callable[[int], None] | None = None,
) -> ReplayResult:
    """Replay ``rec`` through a fresh twin loop and compare (module docstring). :class:`ReplayError`
    if it cannot be replayed here; a difference is in :attr:`ReplayResult.mismatch`."""
    base = rec.info.get("time_base", "monotonic")  # the guards judge the records in the base they were stamped in
    with _clock.time_base_as(base), tempfile.TemporaryDirectory(prefix="pcnl-replay-") as tmp:
        r = _Replayer(rec, Path(tmp), verify_key=verify_key, gate_overrides=gate_overrides)
        try:
            return r.run(realtime=realtime, on_tick=on_tick)
        finally:
            r.close()


def field_id(field: Any) -> str | None:
    """A baked field's id: its cache file's name (``field-<content hash>``); None without haptics."""
    if field is None:
        return None
    path = getattr(field, "cache_path", None)
    return Path(path).stem if path is not None else "field-uncached"


def live_session_metadata(
    *, prefix: str, stone: str | None, config: Any, gate_config: Any, haptics: bool, argv: tuple[str, ...] = ()
) -> dict[str, str]:
    """The ``session`` metadata a twin-node recording carries: what the replay rebuilds the loop from."""
    import dataclasses

    return {
        "node": "twin-node",
        "prefix": prefix,
        "stone": stone or "",
        "haptics": "1" if haptics else "0",
        "live_config": json.dumps(dataclasses.asdict(config), sort_keys=True),
        "gate_config": json.dumps(dataclasses.asdict(gate_config), sort_keys=True),
        "argv": json.dumps(list(argv)),
    }
