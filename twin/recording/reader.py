"""Read a session recording (:mod:`twin.recording.writer`), complete or cut short.

:func:`open_recording` checks that the file is a pcnl-twin session of a format and wire version
this code reads, and raises :class:`RecordingFileError` with one sentence naming the file and what
is wrong otherwise (missing, empty, not MCAP, another program's MCAP, a newer format, another
wire version, cut before its metadata). A file whose summary was never written (the recorder was
killed) is read by streaming its records up to the last complete chunk:
:attr:`Recording.truncated` says so and :attr:`Recording.truncation` says where it stopped.

Messages come in file order, which is the order the recorder received them in (per thread).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twin.recording.writer import FORMAT, FORMAT_VERSION, PROFILE

RECORD_SIZE_LIMIT = 512 * 1024 * 1024
SUPPORTED_WIRE_VERSIONS = ("2",)


class RecordingFileError(ValueError):
    """A file that is not a readable pcnl-twin recording (the message names it and says why)."""


@dataclass(frozen=True)
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]
    schema_name: str
    schema_encoding: str


@dataclass(frozen=True)
class RecordedMessage:
    """One message: its channel, log time (receive/send time), publish time (the record's stamp), bytes."""

    channel: ChannelInfo
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    @property
    def topic(self) -> str:
        return self.channel.topic


@dataclass
class Recording:
    """An opened recording (see :func:`open_recording`)."""

    path: Path
    profile: str
    library: str
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    truncated: bool
    truncation: str = ""  # where and why reading stopped, for people ("" when complete)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)

    @property
    def info(self) -> dict[str, str]:
        """The ``pcnl-twin`` metadata record."""
        return self.metadata.get("pcnl-twin", {})

    @property
    def session(self) -> dict[str, str]:
        """The ``session`` metadata record (what the recording program added)."""
        return self.metadata.get("session", {})

    def records(self, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        """Every message (of ``topics``, if given) in file order, up to the last complete chunk."""
        from mcap.records import Channel, Message, Schema

        wanted = None if topics is None else frozenset(topics)
        channels: dict[int, ChannelInfo] = {}
        schemas: dict[int, Schema] = {}
        with open(self.path, "rb") as fh:
            for rec in _Records(fh, self.path, tolerate=True):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    s = schemas.get(rec.schema_id)
                    channels[rec.id] = ChannelInfo(
                        rec.id,
                        rec.topic,
                        rec.message_encoding,
                        dict(rec.metadata),
                        s.name if s else "",
                        s.encoding if s else "",
                    )
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or (wanted is not None and ch.topic not in wanted):
                        continue
                    yield RecordedMessage(ch, rec.log_time, rec.publish_time, bytes(rec.data))

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, int, bytes]]:
        """``(topic, log_time_ns, publish_time_ns, data)`` of every message (of ``topics``), in file order."""
        for m in self.records(topics):
            yield m.topic, m.log_time_ns, m.publish_time_ns, m.data

    def json(self, topic: str) -> Iterator[tuple[int, Any]]:
        """``(log_time_ns, object)`` of a JSON channel, in file order."""
        for m in self.records((topic,)):
            if m.channel.message_encoding != "json":
                raise RecordingFileError(f"{self.path}: channel {topic!r} is {m.channel.message_encoding!r}, not JSON")
            try:
                yield m.log_time_ns, json.loads(m.data)
            except ValueError as exc:
                raise RecordingFileError(f"{self.path}: a {topic!r} message is not valid JSON ({exc})") from None

    def topics(self) -> set[str]:
        return {c.topic for c in self.channels.values()}


class _Records:
    """StreamReader records that stop quietly at a cut (``tolerate``) and note where."""

    def __init__(self, fh, path: Path, tolerate: bool):
        self.fh, self.path, self.tolerate = fh, path, tolerate
        self.complete = False
        self.stopped = ""

    def __iter__(self):
        from mcap.exceptions import EndOfFile, McapError
        from mcap.records import Footer
        from mcap.stream_reader import StreamReader

        reader = StreamReader(self.fh, record_size_limit=RECORD_SIZE_LIMIT)
        try:
            for rec in reader.records:
                if isinstance(rec, Footer):
                    self.complete = True
                yield rec
        except EndOfFile:
            self.stopped = "the file ends in the middle of a record (the recorder stopped before closing it)"
        except (McapError, ValueError, OSError, EOFError, MemoryError) as exc:
            # a damaged tail: zstd/lz4 errors, a cut record length, a bad opcode
            self.stopped = f"a damaged record ({type(exc).__name__}: {exc})"
        except Exception as exc:
            self.stopped = f"a damaged record ({type(exc).__name__}: {exc})"
        if self.stopped and self.complete:
            self.stopped = ""  # after the footer: nothing of the data is missing
        if self.stopped and not self.tolerate:
            raise RecordingFileError(f"{self.path}: {self.stopped}")


def _check_magic(path: Path) -> None:
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise RecordingFileError(f"{path}: no such file") from None
    except OSError as exc:
        raise RecordingFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if path.is_dir():
        raise RecordingFileError(f"{path}: is a folder, not a recording (a session folder holds session.mcap)")
    if size == 0:
        raise RecordingFileError(f"{path}: the file is empty (0 bytes), not a recording")
    MCAP0_MAGIC = b"\x89MCAP0\r\n"

    with open(path, "rb") as fh:
        head = fh.read(len(MCAP0_MAGIC))
    if head != MCAP0_MAGIC[: len(head)] or len(head) < len(MCAP0_MAGIC):
        raise RecordingFileError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")


def open_recording(path: str | Path) -> Recording:
    """Open and validate a recording; :class:`RecordingFileError` with one sentence if it cannot be used."""
    from mcap.records import Attachment, Channel, Header, Metadata, Schema

    path = Path(path)
    _check_magic(path)
    profile = library = ""
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    channels: dict[int, ChannelInfo] = {}
    schemas: dict[int, Any] = {}
    with open(path, "rb") as fh:
        records = _Records(fh, path, tolerate=True)
        for rec in records:
            if isinstance(rec, Header):
                profile, library = rec.profile, rec.library
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                attachments[rec.name] = bytes(rec.data)
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                s = schemas.get(rec.schema_id)
                channels[rec.id] = ChannelInfo(
                    rec.id,
                    rec.topic,
                    rec.message_encoding,
                    dict(rec.metadata),
                    s.name if s else "",
                    s.encoding if s else "",
                )
    if not profile and not library and not metadata:
        raise RecordingFileError(f"{path}: an MCAP file cut short before its header and metadata; nothing to read")
    if profile != PROFILE:
        raise RecordingFileError(
            f"{path}: an MCAP file of another program (profile {profile!r}, library {library!r}), "
            f"not a pcnl-twin session (profile {PROFILE!r})"
        )
    info = metadata.get("pcnl-twin")
    if info is None:
        raise RecordingFileError(
            f"{path}: a pcnl-twin MCAP file without its 'pcnl-twin' metadata "
            + ("(cut short before it)" if records.stopped else "(not written by pcnl-twin's recorder)")
        )
    if info.get("format") != FORMAT:
        raise RecordingFileError(f"{path}: format {info.get('format')!r} is not {FORMAT!r}")
    try:
        version = int(info.get("format_version", ""))
    except ValueError:
        raise RecordingFileError(f"{path}: unreadable format version {info.get('format_version')!r}") from None
    if version > FORMAT_VERSION:
        raise RecordingFileError(
            f"{path}: recording format version {version} is newer than this pcnl-twin reads "
            f"({FORMAT_VERSION}); upgrade pcnl-twin (the file was written by {info.get('software_version')})"
        )
    wire_version = info.get("wire_version", "")
    if wire_version not in SUPPORTED_WIRE_VERSIONS:
        raise RecordingFileError(
            f"{path}: recorded with wire format {wire_version or '?'}; this pcnl-twin speaks wire format "
            f"{', '.join(SUPPORTED_WIRE_VERSIONS)} only (it was written by pcnl-twin "
            f"{info.get('software_version', '?')})"
        )
    truncated = not records.complete
    note = ""
    if truncated:
        note = (
            records.stopped or "the file ends without its summary and footer (the recorder stopped before closing it)"
        )
    return Recording(path, profile, library, metadata, attachments, truncated, note, channels)
