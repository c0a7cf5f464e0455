"""The session recorder: one MCAP file per session, written by a thread of its own.

:class:`SessionRecorder` is thread-safe and never blocks its caller: ``record_*`` put a small
tuple on a bounded queue and return; a writer thread turns the queue into MCAP records. If the
queue is full the record is lost, counted (:attr:`SessionRecorder.lost`) and reported through
``on_problem`` and on the recorder's own channel (``pcnl-twin/recorder``): no record is lost
silently. Chunks are small (``chunk_size_bytes``) and the file is flushed to the operating system
about every ``flush_interval_s``: a ``kill -9`` of the recording process loses at most the last
second; :func:`twin.recording.reader.open_recording` reads a file whose summary was never written.

``writer_process=True`` moves the MCAP writing (framing, chunking, compression, the file) into a
child process (:mod:`twin.recording.child`): the writer thread then only encodes the JSON records
and hands bytes over a pipe, so that the MCAP writer's pure-Python work no longer holds the GIL of
the twin's process. Same file, same readers; a child that dies or stops reading is
``RECORDING_FAILED``, never an exception in the caller; the child ends when the process dies.

What a session file holds (the channel list is in ``docs/TEAM-NOTES.md``, "Session recordings"):

- MCAP profile ``pcnl-twin``; metadata ``pcnl-twin`` (format, its version, the software version,
  the wire format version, the mode, the field id, the scene, the clock offset to UTC) and
  ``session`` (what the caller adds: the loop's settings, the key prefix...);
- attachments: the scene file and the meshes it names (``scene/...``) and the URDF
  (``urdf/<name>``), so that the recording is self-contained;
- one channel per bus key and direction (message encoding ``pcnl-wire-2``: the records byte for
  byte, log time = receive or send time, publish time = the record's own stamp);
- JSON channels (message encoding ``json``, a JSON schema each): the tick reports
  (``pcnl-twin/tick``), and whatever the caller records with :meth:`SessionRecorder.record_json`;
- Foxglove channels (JSON-encoded ``foxglove.FrameTransforms`` on ``/tf``, ``foxglove.PoseInFrame``
  on ``/tip`` and ``/tip_target``) at ``viz_rate_hz``, so the file opens in Foxglove or Lichtblick
  with the URDF.

Times are the loop's clock in nanoseconds (CLOCK_MONOTONIC live, simulated time in a rehearsal);
the metadata key ``monotonic_to_utc_ns`` converts live times to UTC.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import shutil
import socket
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers import clock as _clock
from twin.observe import TickReport

PROFILE = "pcnl-twin"
FORMAT = "pcnl-twin-session"
FORMAT_VERSION = 1
WIRE_ENCODING = "pcnl-wire-2"
WIRE_SCHEMA_NAME = "pcnl-twin/wire-2"
WIRE_SCHEMA_ENCODING = "pcnl-wire-layout+json"
SESSION_FILE = "session.mcap"

#: the recording's own channels (the bus channels are named by their key)
TOPIC_TICK = "pcnl-twin/tick"
TOPIC_VERDICT = "pcnl-twin/verdict"
TOPIC_EVENT = "pcnl-twin/event"
TOPIC_RECORDER = "pcnl-twin/recorder"
TOPIC_TRIAL_BEGIN = "trial/begin"
TOPIC_TRIAL_END = "trial/end"
TOPIC_TF = "/tf"
TOPIC_TIP = "/tip"
TOPIC_TIP_TARGET = "/tip_target"
TOPIC_ROBOT_DESCRIPTION = "/robot_description"
BASE_FRAME = "base_link"
TIP_FRAME = "tool_tip"

DEFAULT_QUEUE_CAPACITY = 200_000
#: what a failed queue item was, for the RECORDING_LOST sentence (the others name their topic or key)
_WHAT = {"later": "tick (its report could not be built)", "do": "writer-thread call's"}
_BATCHES = ("batch", "keyed")  # queue items that carry several records (item[3] is their list)
DEFAULT_MIN_FREE_BYTES = 64 * 1024 * 1024
DEFAULT_CHUNK_SIZE_BYTES = 256 * 1024
#: the writer thread holds the GIL for at most about this long before it sleeps briefly, so that the
#: loop thread, waking for its next tick, never waits for the writer (a ``time.sleep(0)`` does not hand
#: the GIL over: the releasing thread takes it back before the waiting one runs)
WRITER_SLICE_S = 200e-6
#: how long the writer sleeps between two slices (the kernel rounds it up to its timer slack)
WRITER_PAUSE_S = 20e-6

_MODE_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}")
_PERMISSIVE = {"type": "object"}
_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_VEC3_OR_NULL = {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3}
_STR_OR_NULL = {"type": ["string", "null"]}

TICK_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "pcnl-twin tick report (twin.observe.TickReport), one per loop tick",
    "type": "object",
    "properties": {
        "t_s": _NUM,
        "now_ns": {"type": "integer"},
        "mode": {"type": "string"},
        "stage": {"type": "string"},
        "q_rad": {"type": ["array", "null"], "items": _NUM, "minItems": 6, "maxItems": 6},
        "tip_m": _VEC3_OR_NULL,
        "tip_target_m": _VEC3_OR_NULL,
        "rcm_m": _VEC3_OR_NULL,
        "force_n": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3},
        "blocked_code": _STR_OR_NULL,
        "blocked_text": _STR_OR_NULL,
        "approved": {"type": "boolean"},
        "gate": {
            "type": ["object", "null"],
            "properties": {
                "ok": {"type": "boolean"},
                "codes": {"type": "array", "items": {"type": "string"}},
                "text": {"type": "string"},
                "min_clearance_m": _NUM_OR_NULL,
                "surface_angle_deg": _NUM_OR_NULL,
            },
        },
    },
    "required": ["t_s", "now_ns", "mode", "stage", "approved"],
}

RECORDER_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "pcnl-twin recorder report (records lost to a full queue, write errors)",
    "type": "object",
    "properties": {"kind": {"type": "string"}, "lost": {"type": "integer"}, "text": {"type": "string"}},
    "required": ["kind", "lost", "text"],
}


class RecordingError(RuntimeError):
    """A recording cannot be made or written (the message names the file and what is wrong)."""


@dataclass(frozen=True)
class RecorderStats:
    """What a recorder did so far."""

    path: str
    records: int  # records written to the file
    lost: int  # records lost (queue full, or after a write error)
    chunks_flushed: int
    error: str | None  # the write error that stopped the recording, None if none


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("pcnl-twin")
    except Exception:
        return "unknown"


def _utc_stamp() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")


def scene_files(scene_path: Path) -> list[tuple[str, Path]]:
    """The files a scene is made of: ``(attachment name, path)``, the scene file first, then the
    meshes its ``[phantom]`` table names (those that exist). The names keep the scene's relative
    layout under ``scene/`` so that a replay can rebuild the scene from the attachments."""
    scene_path = Path(scene_path)
    out = [(f"scene/{scene_path.name}", scene_path)]
    try:
        doc = tomllib.loads(scene_path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return out
    phantom = doc.get("phantom") if isinstance(doc, dict) else None
    if not isinstance(phantom, dict) or not isinstance(phantom.get("mesh_dir"), str):
        return out
    mesh_dir = phantom["mesh_dir"]
    meshes = phantom.get("meshes")
    if not isinstance(meshes, dict):
        return out
    for entry in meshes.values():
        f = entry.get("file") if isinstance(entry, dict) else None
        if not isinstance(f, str):
            continue
        rel = Path(mesh_dir) / f
        if rel.is_absolute() or ".." in rel.parts:
            continue  # outside the scene's folder: the replay could not rebuild it
        p = scene_path.parent / rel
        if p.is_file():
            out.append((f"scene/{rel.as_posix()}", p))
    return out


def _media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    return {
        ".toml": "application/toml",
        ".stl": "model/stl",
        ".urdf": "application/xml",
        ".json": "application/json",
    }.get(suffix, "application/octet-stream")


def _finite(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def tick_json(r: TickReport) -> dict[str, Any]:
    """The JSON object of a tick report (non-finite numbers become null)."""
    g = r.gate
    return {
        "t_s": r.t_s,
        "now_ns": int(r.now_ns),
        "mode": r.mode,
        "stage": r.stage,
        "q_rad": None if r.q_rad is None else list(r.q_rad),
        "tip_m": None if r.tip_m is None else list(r.tip_m),
        "tip_target_m": None if r.tip_target_m is None else list(r.tip_target_m),
        "rcm_m": None if r.rcm_m is None else list(r.rcm_m),
        "force_n": list(r.force_n),
        "blocked_code": r.blocked_code,
        "blocked_text": r.blocked_text,
        "approved": bool(r.approved),
        "gate": None
        if g is None
        else {
            "ok": bool(g.ok),
            "codes": list(g.codes),
            "text": g.text,
            "min_clearance_m": _finite(g.min_clearance_m),
            "surface_angle_deg": _finite(g.surface_angle_deg),
        },
    }


def _wire_schema_data() -> bytes:
    from drivers import wire

    doc = {
        "wire_version": wire.WIRE_VERSION,
        "magic": wire.MAGIC,
        "header": {
            "struct": wire.HEADER.format,
            "fields": [
                "magic",
                "schema_id",
                "version",
                "flags",
                "reserved",
                "sender_id",
                "session_id",
                "seq",
                "t_mono_ns",
            ],
        },
        "tag": "HMAC-SHA256 of header + payload under the deployment key, 32 bytes",
        "schemas": {
            str(sid): {
                "name": cls.__name__,
                "version": cls.VERSION,
                "struct": cls._struct.format,
                "layout": [list(f) for f in cls.LAYOUT],
            }
            for sid, cls in wire.SCHEMAS.items()
        },
    }
    return json.dumps(doc, sort_keys=True).encode()


class SessionRecorder:
    """One session's MCAP file (see the module docstring). Use :meth:`open_session` for a session
    folder, or the constructor for a given file. Context manager; :meth:`close` is idempotent.

    ``on_problem(code, text)`` is called from the writer thread when records are lost
    (``RECORDING_LOST``) or writing failed (``RECORDING_FAILED``; the recording stops, the caller
    goes on): it must not block (the twin node publishes an event)."""

    def __init__(
        self,
        path: Path,
        mode: str,
        *,
        scene_path: Path | None = None,
        urdf_path: Path | None = None,
        field_id: str | None = None,
        extra_metadata: Mapping[str, str] | None = None,
        queue_capacity: int = DEFAULT_QUEUE_CAPACITY,
        flush_interval_s: float = 1.0,
        chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
        min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
        viz_rate_hz: float = 50.0,
        on_problem: Callable[[str, str], None] | None = None,
        overwrite: bool = False,
        writer_process: bool = False,
    ):
        from mcap.writer import CompressionType, Writer

        if not (isinstance(mode, str) and _MODE_RE.fullmatch(mode)):
            raise RecordingError(f"recording mode {mode!r} must be 1-32 letters, digits, '-' or '_'")
        if not (isinstance(queue_capacity, int) and queue_capacity >= 1):
            raise RecordingError(f"queue_capacity must be a positive integer, got {queue_capacity!r}")
        if not (math.isfinite(flush_interval_s) and 0 < flush_interval_s <= 60):
            raise RecordingError(f"flush_interval_s must be in (0, 60] s, got {flush_interval_s!r}")
        if not (math.isfinite(viz_rate_hz) and viz_rate_hz >= 0):
            raise RecordingError(f"viz_rate_hz must be >= 0, got {viz_rate_hz!r}")
        self.path = Path(path)
        self.mode = mode
        self.on_problem = on_problem
        self._capacity = queue_capacity
        self._flush_interval_s = float(flush_interval_s)
        self._viz_period_ns = int(1e9 / viz_rate_hz) if viz_rate_hz > 0 else None
        self._queue: deque = deque()
        self._inline: deque = deque()  # records made on the writer thread (by a tick follower): written next
        self._tick_followers: list[Callable[[TickReport], None]] = []
        self._accepting = True  # False once closed or failed: every record offered then is refused or lost
        self._lost = 0
        self._lost_reported = 0
        self._lost_lock = threading.Lock()
        self._records = 0
        self._chunks = 0
        self._error: str | None = None
        self._closed = False
        self._wake = threading.Event()
        self._done = threading.Event()
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._next_viz_ns: int | None = None
        self._fox = None
        self._urdf_text: str | None = None

        check_writable(self.path.parent, min_free_bytes)
        if self.path.exists() and not overwrite:
            raise RecordingError(f"{self.path}: already exists; choose another file (or remove it)")
        attachments: list[tuple[str, bytes]] = []
        meta = {
            "format": FORMAT,
            "format_version": str(FORMAT_VERSION),
            "software_version": software_version(),
            "wire_version": "2",
            "mode": mode,
            "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "monotonic_to_utc_ns": str(time.time_ns() - _clock.stamp_ns()),
            "time_base": _clock.time_base().value,  # what the records' stamps and log times are (drivers.clock)
            "host": socket.gethostname(),
            "field_id": field_id or "",
        }
        try:
            if scene_path is not None:
                files = scene_files(Path(scene_path))
                for name, p in files:
                    attachments.append((name, p.read_bytes()))
                meta["scene_file"] = files[0][0]
                meta["scene_sha256"] = hashlib.sha256(attachments[0][1]).hexdigest()
            if urdf_path is not None:
                data = Path(urdf_path).read_bytes()
                name = f"urdf/{Path(urdf_path).name}"
                attachments.append((name, data))
                meta["urdf_file"] = name
                from twin.recording.foxglove import UrdfChain

                self._fox = UrdfChain.from_urdf(data)
                self._urdf_text = data.decode("utf-8", "replace")
        except OSError as exc:
            raise RecordingError(f"cannot read a file to attach to the recording: {exc}") from None
        self._fh: Any = None
        self._child: Any = None  # twin.recording.child.ChildWriter when writer_process
        self._writer: Any = None  # mcap.writer.Writer, or the ChildWriter that has its methods
        try:
            self._fh = open(self.path, "wb")
            if writer_process:  # the child opens it again: the file exists, it is ours, it is writable
                self._fh.close()
                self._fh = None
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create the recording: {exc.strerror or exc}") from None
        try:
            if writer_process:
                from twin.recording.child import ChildWriter

                self._child = ChildWriter(self.path, chunk_size=chunk_size_bytes)
                self._writer = self._child
            else:
                self._writer = Writer(self._fh, chunk_size=chunk_size_bytes, compression=CompressionType.ZSTD)
            self._writer.start(profile=PROFILE, library=f"pcnl-twin {meta['software_version']}")
            self._writer.add_metadata("pcnl-twin", meta)
            if extra_metadata:
                bad = [k for k, v in extra_metadata.items() if not (isinstance(k, str) and isinstance(v, str))]
                if bad:
                    raise RecordingError(f"extra_metadata must map str to str; bad entries {bad}")
                self._writer.add_metadata("session", dict(extra_metadata))
            now = time.time_ns()
            for name, data in attachments:
                self._writer.add_attachment(
                    create_time=now, log_time=now, name=name, media_type=_media_type(name), data=data
                )
            self._wire_schema = self._writer.register_schema(
                WIRE_SCHEMA_NAME, WIRE_SCHEMA_ENCODING, _wire_schema_data()
            )
            self._sync()
        except OSError as exc:
            self._close_quietly()
            raise RecordingError(f"{self.path}: cannot write the recording: {exc.strerror or exc}") from None
        except BaseException:
            self._close_quietly()
            raise
        self._thread = threading.Thread(target=self._run, name="session-recorder", daemon=True)
        self._thread.start()

    def _sync(self) -> None:
        """Everything written so far to the file, fsynced."""
        if self._child is not None:
            self._child.sync()
        else:
            self._writer.flush()
            os.fsync(self._fh.fileno())

    def _close_quietly(self) -> None:
        try:
            if self._child is not None:
                self._child.close()  # the child writes what it was handed and exits
            else:
                self._fh.close()
        except OSError:
            pass  # the buffered tail cannot be written either: the error being raised says why

    @property
    def writer_pid(self) -> int | None:
        """The writer process's pid (``writer_process=True``), None when the writer is a thread."""
        return None if self._child is None else self._child.pid

    @classmethod
    def open_session(
        cls,
        sessions_dir: Path,
        mode: str,
        *,
        scene_path: Path,
        urdf_path: Path | None,
        field_id: str | None,
        extra_metadata: dict[str, str] | None = None,
        **options: Any,
    ) -> SessionRecorder:
        """A new session folder ``sessions_dir/<UTC date-time>-<mode>/`` with ``session.mcap`` in it.
        :class:`RecordingError` at start if the folder cannot be made or written, or the disk is
        (nearly) full. ``options`` go to the constructor."""
        if not (isinstance(mode, str) and _MODE_RE.fullmatch(mode)):
            raise RecordingError(f"recording mode {mode!r} must be 1-32 letters, digits, '-' or '_'")
        sessions_dir = Path(sessions_dir)
        try:
            sessions_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"{sessions_dir}: cannot make the sessions folder: {exc.strerror or exc}") from None
        check_writable(sessions_dir, options.get("min_free_bytes", DEFAULT_MIN_FREE_BYTES))
        stamp = _utc_stamp()
        for n in range(1, 1000):
            folder = sessions_dir / (f"{stamp}-{mode}" if n == 1 else f"{stamp}-{mode}-{n}")
            try:
                folder.mkdir()
                break
            except FileExistsError:
                continue
            except OSError as exc:
                raise RecordingError(f"{folder}: cannot make the session folder: {exc.strerror or exc}") from None
        else:
            raise RecordingError(f"{sessions_dir}: too many sessions named {stamp}-{mode}")
        return cls(
            folder / SESSION_FILE,
            mode,
            scene_path=scene_path,
            urdf_path=urdf_path,
            field_id=field_id,
            extra_metadata=extra_metadata,
            **options,
        )

    # ------------------------------------------------------------------ the caller's side (never blocks)

    # The record_* methods run on the loop's thread, several times per tick: each is one test and one
    # deque append (a tuple the writer thread decodes); everything else happens on the writer thread.

    def _refuse(self, n: int) -> None:
        """A record that cannot be queued: an error after close(), else ``n`` records lost (counted)."""
        if self._closed:
            raise RecordingError(f"{self.path}: the recorder is closed")
        with self._lost_lock:
            self._lost += n

    def _put(self, item: tuple) -> None:
        if threading.current_thread() is self._thread:
            # a tick follower's record (on the writer thread): written right after the tick that made it
            self._inline.append(item)
            return
        if self._accepting and len(self._queue) < self._capacity:
            self._queue.append(item)
        else:
            self._refuse(1)

    def record_bus(
        self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None, direction: str = "received"
    ) -> None:
        """A bus record, byte for byte, on the channel of ``key`` (and ``direction``: ``received`` or ``sent``).
        ``publish_time_ns`` None: the record's own stamp (its header's ``t_mono_ns``, read on the writer
        thread; the log time for a payload without a wire-2 header)."""
        if self._accepting and len(self._queue) < self._capacity:
            self._queue.append(("bus", key, direction, payload, log_time_ns, publish_time_ns))
        else:
            self._refuse(1)

    def record_bus_batch(self, key: str, payloads: list[bytes], log_time_ns: int, direction: str = "received") -> None:
        """Several records of one key received at one time (a drained mailbox), each with its own stamp."""
        if self._accepting and len(self._queue) < self._capacity:
            self._queue.append(("batch", key, direction, payloads, log_time_ns))
        else:
            self._refuse(len(payloads))

    def record_bus_sent(self, items: list[tuple[str, bytes]], log_time_ns: int) -> None:
        """Several records of several keys sent at one time (a tick's telemetry), each with its own stamp."""
        if self._accepting and len(self._queue) < self._capacity:
            self._queue.append(("keyed", "sent telemetry", "sent", items, log_time_ns))
        else:
            self._refuse(len(items))

    def record_json(self, topic: str, obj: dict, log_time_ns: int, schema: dict | None = None) -> None:
        """``obj`` as JSON on ``topic``; the channel's JSON schema is the ``schema`` given with the
        topic's first record (a permissive ``{"type": "object"}`` if None). ``obj`` is encoded on the
        writer thread: do not change it after the call."""
        if not isinstance(obj, dict):
            raise TypeError(f"record_json needs a dict, got {type(obj).__name__}")
        self._put(("json", topic, obj, log_time_ns, schema))

    def record_computed(self, topic: str, fn: Callable[[], dict], log_time_ns: int, schema: dict | None = None) -> None:
        """Like :meth:`record_json` with the object ``fn()``, computed on the writer thread (for what is
        too slow for the caller's thread, such as a trial's criteria). If ``fn`` raises, the record is
        lost and reported."""
        self._put(("call", topic, fn, log_time_ns, schema))

    def record_tick(self, report: TickReport) -> None:
        """A tick report on ``pcnl-twin/tick`` (every tick), and the Foxglove channels at ``viz_rate_hz``."""
        if self._accepting and len(self._queue) < self._capacity:
            self._queue.append(("tick", report))
        else:
            self._refuse(1)

    def record_tick_later(self, build: Callable[..., TickReport], tick: tuple) -> None:
        """A tick whose report ``build(*tick)`` makes on the writer thread (``tick``: references to the
        tick's immutable state; :meth:`twin.live.TwinLoop.add_deferred_tick_observer`), written like
        :meth:`record_tick` in its place among the records queued around it, then handed to the
        tick followers. The loop's thread only queues it. A report that cannot be built is a lost
        record, counted and reported."""
        if self._accepting and len(self._queue) < self._capacity:
            self._queue.append(("later", build, tick))
        else:
            self._refuse(1)

    def add_tick_follower(self, fn: Callable[[TickReport], None]) -> None:
        """Call ``fn(report)`` on the writer thread after each tick report is written (in tick order):
        for what must see every tick and record in step with them (:class:`twin.recording.trials.LiveTrials`).
        The records it makes with :meth:`record_json`, :meth:`record_computed` or :meth:`on_writer`
        are written right after that tick's. One that raises loses nothing else: it is reported
        (``RECORDING_LOST``) and the writer goes on."""
        self._tick_followers.append(fn)

    def record_loop(self, loop: Any, *followers: Callable[[TickReport], None]) -> None:
        """Record a live loop's ticks (a :class:`twin.live.TwinLoop`): each queued in its place among
        the tick's bus records (a replay pairs them by the file's order), its report built on the
        writer thread and handed to ``followers`` there (:meth:`add_tick_follower`)."""
        for fn in followers:
            self.add_tick_follower(fn)
        loop.add_deferred_tick_observer(self.record_tick_later)

    def on_writer(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` on the writer thread after everything queued so far (e.g. ending the trial under
        way at the end of a session, after its last ticks). Its records are written at once."""
        self._put(("do", fn))

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def lost(self) -> int:
        return self._lost

    @property
    def error(self) -> str | None:
        return self._error

    def stats(self) -> RecorderStats:
        return RecorderStats(str(self.path), self._records, self._lost, self._chunks, self._error)

    def check(self) -> None:
        """Raise :class:`RecordingError` if writing failed or records were lost."""
        if self._error is not None:
            raise RecordingError(self._error)
        if self._lost:
            raise RecordingError(f"{self.path}: {self._lost} records were lost (the recorder's queue was full)")

    def close(self, timeout_s: float = 30.0) -> RecorderStats:
        """Write what is queued, the summary and the footer; close the file. Idempotent."""
        if not self._closed:
            self._closed = True
            self._accepting = False
            self._wake.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self._error = self._error or f"{self.path}: the writer did not finish within {timeout_s} s"
        return self.stats()

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the writer thread

    def _problem(self, code: str, text: str) -> None:
        if self.on_problem is not None:
            try:
                self.on_problem(code, text)
            except Exception:
                pass

    def _schema_id(self, name: str, schema: dict | None) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            data = json.dumps(schema if schema is not None else _PERMISSIVE, sort_keys=True).encode()
            sid = self._schemas[name] = self._writer.register_schema(name, "jsonschema", data)
        return sid

    def _json_channel(self, topic: str, schema: dict | None, schema_name: str | None = None) -> int:
        cid = self._channels.get((topic, "json"))
        if cid is None:
            sid = self._schema_id(schema_name or topic, schema)
            cid = self._channels[(topic, "json")] = self._writer.register_channel(topic, "json", sid)
        return cid

    def _bus_channel(self, key: str, direction: str) -> int:
        cid = self._channels.get((key, direction))
        if cid is None:
            cid = self._channels[(key, direction)] = self._writer.register_channel(
                key, WIRE_ENCODING, self._wire_schema, {"direction": direction, "wire_version": "2"}
            )
        return cid

    def _write_json(
        self, topic: str, obj: dict, log_ns: int, schema: dict | None, schema_name: str | None = None
    ) -> None:
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(self._json_channel(topic, schema, schema_name), log_ns, data, log_ns)
        self._records += 1

    def _write(self, item: tuple) -> None:
        kind = item[0]
        if kind == "bus":
            _, key, direction, payload, log_ns, pub_ns = item
            log_ns = int(log_ns)
            pub_ns = _stamp(payload, log_ns) if pub_ns is None else int(pub_ns)
            self._writer.add_message(self._bus_channel(key, direction), log_ns, bytes(payload), pub_ns)
            self._records += 1
        elif kind == "batch":
            _, key, direction, payloads, log_ns = item
            cid, log_ns = self._bus_channel(key, direction), int(log_ns)
            for payload in payloads:
                self._writer.add_message(cid, log_ns, bytes(payload), _stamp(payload, log_ns))
                self._records += 1
        elif kind == "keyed":
            _, _, direction, keyed, log_ns = item
            log_ns = int(log_ns)
            for key, payload in keyed:
                cid = self._bus_channel(key, direction)
                self._writer.add_message(cid, log_ns, bytes(payload), _stamp(payload, log_ns))
                self._records += 1
        elif kind == "json":
            _, topic, obj, log_ns, schema = item
            self._write_json(topic, obj, int(log_ns), schema)
        elif kind == "call":
            _, topic, fn, log_ns, schema = item
            try:
                obj = fn()
            except Exception as exc:
                with self._lost_lock:
                    self._lost += 1
                self._problem(
                    "RECORDING_LOST",
                    f"{self.path}: a {topic} record could not be computed: {type(exc).__name__}: {exc}",
                )
                return
            self._write_json(topic, obj, int(log_ns), schema)
        elif kind == "tick":
            self._write_tick(item[1])
        elif kind == "later":
            report = item[1](*item[2])
            self._write_tick(report)
            for fn in self._tick_followers:
                try:
                    fn(report)
                except Exception as exc:  # noqa: BLE001 - a failing follower loses its own records only
                    with self._lost_lock:
                        self._lost += 1
                    text = f"{self.path}: a tick follower failed: {type(exc).__name__}: {exc}"
                    self._problem("RECORDING_LOST", text)
        elif kind == "do":
            item[1]()

    def _write_tick(self, report: TickReport) -> None:
        self._write_json(TOPIC_TICK, tick_json(report), int(report.now_ns), TICK_SCHEMA)
        if self._viz_period_ns is not None and (self._next_viz_ns is None or report.now_ns >= self._next_viz_ns):
            self._next_viz_ns = report.now_ns + self._viz_period_ns
            self._write_viz(report)

    def _write_viz(self, r: TickReport) -> None:
        from twin.recording import foxglove as fx

        t = int(r.now_ns)
        if self._urdf_text is not None:  # once, at the first tick: the URDF for Foxglove's "topic" URDF source
            schema = {"title": "std_msgs/String", "type": "object", "properties": {"data": {"type": "string"}}}
            self._write_json(TOPIC_ROBOT_DESCRIPTION, {"data": self._urdf_text}, t, schema, "std_msgs/String")
            self._urdf_text = None
        if r.q_rad is not None and self._fox is not None:
            self._write_json(
                TOPIC_TF,
                self._fox.frame_transforms(r.q_rad, t, r.tip_m),
                t,
                fx.FRAME_TRANSFORMS_SCHEMA,
                "foxglove.FrameTransforms",
            )
        if r.tip_m is not None:
            self._write_json(
                TOPIC_TIP, fx.pose_in_frame(r.tip_m, t, BASE_FRAME), t, fx.POSE_IN_FRAME_SCHEMA, "foxglove.PoseInFrame"
            )
        if r.tip_target_m is not None:
            self._write_json(
                TOPIC_TIP_TARGET,
                fx.pose_in_frame(r.tip_target_m, t, BASE_FRAME),
                t,
                fx.POSE_IN_FRAME_SCHEMA,
                "foxglove.PoseInFrame",
            )

    def _report_lost(self, log_ns: int | None) -> None:
        lost = self._lost
        if lost == self._lost_reported:
            return
        text = f"{lost - self._lost_reported} records lost (the recorder's queue was full); {lost} in all"
        self._lost_reported = lost
        if self._error is None and log_ns is not None:
            self._write_json(TOPIC_RECORDER, {"kind": "LOST", "lost": lost, "text": text}, log_ns, RECORDER_SCHEMA)
        self._problem("RECORDING_LOST", f"{self.path}: {text}")

    def _fail(self, exc: BaseException) -> None:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        self._error = f"{self.path}: recording stopped: {reason}"
        self._accepting = False
        self._drop_queued()
        self._problem("RECORDING_FAILED", self._error)

    def _drop_queued(self) -> None:
        """Count what is still queued as lost (after a write error: it can no longer be written)."""
        n = 0
        for q in (self._inline, self._queue):  # a tick follower's records made before the error, then the queue
            while q:
                item = q.popleft()
                n += len(item[3]) if item[0] in _BATCHES else 0 if item[0] == "do" else 1
        if n:
            with self._lost_lock:
                self._lost += n

    def _write_counted(self, item: tuple) -> bool:
        """Write one queued item; a record that cannot be encoded is lost, counted and reported. False
        when the file failed (the recording has stopped)."""
        try:
            self._write(item)
        except OSError as exc:  # disk full, file gone: the recording stops
            self._fail(exc)
            return False
        except Exception as exc:  # noqa: BLE001 - one bad record (the caller's bug) never stops the writer
            with self._lost_lock:
                self._lost += len(item[3]) if item[0] in _BATCHES else 1
            what = item[1] if item[0] in ("json", "call", "bus", *_BATCHES) else _WHAT.get(item[0], item[0])
            text = f"{self.path}: a {what} record could not be encoded: {type(exc).__name__}: {exc}"
            self._problem("RECORDING_LOST", text)
        return True

    def _run(self) -> None:
        last_flush = time.monotonic()
        last_log_ns: int | None = None
        while True:
            closing = self._closed
            n = 0
            slice_end = time.perf_counter() + WRITER_SLICE_S
            while self._queue and self._error is None:
                item = self._queue.popleft()
                if not self._write_counted(item):
                    break
                while self._inline and self._error is None:  # what a tick follower recorded: right after its tick
                    self._write_counted(self._inline.popleft())
                last_log_ns = _log_ns(item, last_log_ns)
                n += 1
                if n % 4 == 0 and time.perf_counter() >= slice_end:
                    time.sleep(WRITER_PAUSE_S)  # a real sleep: the GIL goes to the loop thread if it waits
                    slice_end = time.perf_counter() + WRITER_SLICE_S
                    if time.monotonic() - last_flush >= self._flush_interval_s:
                        break
            if self._error is None and (closing or time.monotonic() - last_flush >= self._flush_interval_s):
                try:
                    self._report_lost(last_log_ns)
                    self._writer.flush()
                    self._chunks += 1
                except OSError as exc:
                    self._fail(exc)
                last_flush = time.monotonic()
            elif self._error is not None:
                self._drop_queued()  # offered between the error and the refusal: lost, counted
                self._report_lost(None)
            if closing and not self._queue:
                break
            if not self._queue:
                self._wake.wait(0.05)
                self._wake.clear() if not self._closed else None
        try:
            if self._error is None:
                self._writer.finish()
                if self._child is None:
                    self._fh.flush()
                    os.fsync(self._fh.fileno())
        except OSError as exc:
            self._fail(exc)
        finally:
            self._close_quietly()
            self._done.set()


def _log_ns(item: tuple, previous: int | None) -> int | None:
    """The log time of a queue item (the last one written is what a LOST record is stamped with)."""
    kind = item[0]
    if kind in ("bus", *_BATCHES):
        return item[4]
    if kind == "tick":
        return item[1].now_ns
    if kind == "later":
        return item[2][0]
    if kind in ("json", "call"):
        return item[3]
    return previous


def _stamp(payload: bytes, default_ns: int) -> int:
    from drivers.wire import peek_header

    h = peek_header(payload)
    return default_ns if h is None else h.t_mono_ns


def check_writable(folder: Path, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> None:
    """:class:`RecordingError` unless ``folder`` exists, is writable and has ``min_free_bytes`` free."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError(f"{folder}: no such folder to record into")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RecordingError(f"{folder}: the folder is not writable")
    try:
        free = shutil.disk_usage(folder).free
    except OSError as exc:
        raise RecordingError(f"{folder}: cannot read the free disk space: {exc.strerror or exc}") from None
    if free < min_free_bytes:
        raise RecordingError(
            f"{folder}: only {free / 1e6:.1f} MB free on the disk, a recording needs at least "
            f"{min_free_bytes / 1e6:.0f} MB"
        )
