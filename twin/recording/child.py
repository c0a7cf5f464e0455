"""The MCAP writer in a child process: the twin's process only hands bytes over a pipe.

:class:`ChildWriter` has the methods of :class:`mcap.writer.Writer` that
:class:`twin.recording.writer.SessionRecorder` uses (``start``, ``add_metadata``,
``add_attachment``, ``register_schema``, ``register_channel``, ``add_message``, ``flush``,
``finish``). Each call becomes a frame on a pipe to ``python -m twin.recording.child``, which makes
the same calls, in the same order, on a real ``mcap`` writer: the file is the one the thread writer
makes (same records, same ids, same chunking rules), and its readers do not change. What stays in
the twin's process is the recorder's writer thread encoding the JSON records and packing one small
header per message (no MCAP framing, CRCs, chunking or compression holding the GIL).

Frames: ``<B I Q Q I`` (op, id, log time, publish time, length) and ``length`` bytes. ``MSG``
carries a message (id = channel id) byte for byte; ``CALL`` carries one of the rare set-up calls
(pickled by the recorder's writer thread, never per message); ``FLUSH`` finishes the chunk in
progress and writes it to the file (id 1: also fsync and answer ``flushed``); ``FINISH`` writes the
summary and the footer, fsyncs and answers ``done``. The child answers on its stdout, one line each:
``ready``, ``flushed``, ``done`` or ``error <sentence>`` (then it exits).

**No silent loss.** A full pipe blocks the recorder's writer thread (never the loop: the loop only
appends to the recorder's bounded queue, whose overflow is counted and reported), for at most
``send_timeout_s``; past it, or when the child has died, the call raises :class:`ChildWriterError`
(an ``OSError``): the recorder stops, counts what it could not write and reports
``RECORDING_FAILED`` with the child's own sentence when it gave one. (``RecorderStats.records``
then counts what was handed to the child; the file holds it up to the child's last complete chunk.)

**No orphan.** The child reads until the pipe's end: when the twin's process dies (even by
SIGKILL) the pipe closes, the child writes the chunk it has (every message it was handed) and exits
without a summary, so the file reads as a crashed session, up to its last record, as a ``kill -9``
of the thread writer leaves it (up to its last chunk). The child ignores SIGINT and SIGTERM (a
Ctrl-C in the terminal reaches the whole process group): it ends when its parent closes the pipe.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

FRAME = struct.Struct("<BIQQI")
OP_MSG, OP_CALL, OP_FLUSH, OP_FINISH = 1, 2, 3, 4
#: frames are sent when this much is buffered (and at every flush)
SEND_BYTES = 256 * 1024
#: the pipe's buffer asked for (Linux F_SETPIPE_SZ; the default is 64 KiB)
PIPE_BYTES = 1024 * 1024
#: how long the recorder's writer thread waits for a full pipe to take more (then the recording stops)
SEND_TIMEOUT_S = 10.0
_F_SETPIPE_SZ = 1031


class ChildWriterError(OSError):
    """The writer process failed, died or stopped reading (the message says which and why)."""


class ChildWriter:
    """A :class:`mcap.writer.Writer` look-alike whose writing happens in a child process (module docstring)."""

    def __init__(
        self,
        path: Path,
        *,
        chunk_size: int,
        send_timeout_s: float | None = None,
        start_timeout_s: float = 60.0,
    ):
        self.path = Path(path)
        self.send_timeout_s = float(SEND_TIMEOUT_S if send_timeout_s is None else send_timeout_s)
        self._buf = bytearray()
        self._schemas = 0
        self._channels = 0
        self._status = b""
        self._error: str | None = None
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "twin.recording.child", str(self.path), str(int(chunk_size))],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                close_fds=True,
            )
        except OSError as exc:
            raise ChildWriterError(exc.errno, f"cannot start the recording's writer process: {exc}") from None
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._out = self._proc.stdin.fileno()
        self._in = self._proc.stdout.fileno()
        try:
            import fcntl

            fcntl.fcntl(self._out, _F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:
            pass  # a smaller pipe only means more, smaller writes
        os.set_blocking(self._out, False)
        self._expect(b"ready", start_timeout_s)

    @property
    def pid(self) -> int:
        return int(self._proc.pid)

    # ------------------------------------------------------------------ the mcap Writer's methods

    def _call(self, method: str, *args: Any, **kwargs: Any) -> None:
        data = pickle.dumps((method, args, kwargs), protocol=pickle.HIGHEST_PROTOCOL)
        self._buf += FRAME.pack(OP_CALL, 0, 0, 0, len(data))
        self._buf += data

    def start(self, profile: str = "", library: str = "") -> None:
        self._call("start", profile=profile, library=library)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._call("add_metadata", name, dict(data))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._call(
            "add_attachment", create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        )

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self._schemas += 1  # mcap numbers them 1, 2, ... in the order of the calls; the child checks it
        self._call("register_schema", name, encoding, data, _expect_id=self._schemas)
        return self._schemas

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None
    ) -> int:
        self._channels += 1
        self._call(
            "register_channel", topic, message_encoding, schema_id, dict(metadata or {}), _expect_id=self._channels
        )
        return self._channels

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        buf = self._buf
        buf += FRAME.pack(OP_MSG, channel_id, log_time, publish_time, len(data))
        buf += data
        if len(buf) >= SEND_BYTES:
            self._send()

    def flush(self) -> None:
        """Finish the chunk in progress and have it written to the file (not fsynced)."""
        self._buf += FRAME.pack(OP_FLUSH, 0, 0, 0, 0)
        self._send()

    def sync(self, timeout_s: float = 30.0) -> None:
        """Like :meth:`flush`, then fsync, and wait until the child says so."""
        self._buf += FRAME.pack(OP_FLUSH, 1, 0, 0, 0)
        self._send()
        self._expect(b"flushed", timeout_s)

    def finish(self, timeout_s: float = 30.0) -> None:
        """The summary and the footer, fsync; the child exits."""
        self._buf += FRAME.pack(OP_FINISH, 0, 0, 0, 0)
        self._send()
        self._expect(b"done", timeout_s)
        self.close(timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Close the pipe (the child writes what it has and exits) and reap the child; kill it if it hangs."""
        try:
            self._proc.stdin.close()  # type: ignore[union-attr]
        except OSError:
            pass  # a broken pipe: the child is gone already
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout_s)
        try:
            self._proc.stdout.close()  # type: ignore[union-attr]
        except OSError:
            pass

    # ------------------------------------------------------------------ the pipe

    def _dead(self, what: str) -> ChildWriterError:
        self._read_status(0.5)
        code = self._proc.poll()
        said = self._error or (f"it exited with status {code}" if code is not None else "it stopped reading")
        return ChildWriterError(f"{self.path}: the recording's writer process (pid {self._proc.pid}) {what}: {said}")

    def _send(self) -> None:
        data = memoryview(self._buf)
        at = 0
        deadline = time.monotonic() + self.send_timeout_s
        try:
            while at < len(data):
                try:
                    at += os.write(self._out, data[at:])
                    continue
                except BlockingIOError:
                    pass
                except BrokenPipeError:
                    raise self._dead("is gone") from None
                left = deadline - time.monotonic()
                if left <= 0:
                    raise self._dead(f"took nothing for {self.send_timeout_s:g} s")
                select.select([], [self._out], [], min(left, 0.5))
                if self._proc.poll() is not None:
                    raise self._dead("is gone")
        finally:
            data.release()
            self._buf.clear()

    def _read_status(self, timeout_s: float) -> list[bytes]:
        """The child's status lines that arrive within ``timeout_s`` (an ``error`` line is kept)."""
        lines: list[bytes] = []
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\n" in self._status:
                line, self._status = self._status.split(b"\n", 1)
                if line.startswith(b"error "):
                    self._error = line[6:].decode("utf-8", "replace")
                lines.append(line)
            if lines:
                return lines
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._in], [], [], left)[0]:
                return lines
            chunk = os.read(self._in, 4096)
            if not chunk:
                return lines
            self._status += chunk

    def _expect(self, word: bytes, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            lines = self._read_status(max(0.0, deadline - time.monotonic()))
            if word in lines:
                return
            if self._error is not None or (not lines and time.monotonic() >= deadline) or self._proc.poll() is not None:
                if word in self._read_status(0.1):
                    return
                if self._error is not None:
                    raise ChildWriterError(self._error)
                raise self._dead(f"did not answer {word.decode()!r} within {timeout_s:g} s")


# ---------------------------------------------------------------------- the child


def _say(line: str) -> None:
    os.write(1, line.encode("utf-8", "replace") + b"\n")


def _serve(path: Path, chunk_size: int) -> int:
    from mcap.writer import CompressionType, Writer

    try:
        fh = open(path, "wb")
    except OSError as exc:
        _say(f"error {path}: cannot create the recording: {exc.strerror or exc}")
        return 1
    writer = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    _say("ready")
    buf = bytearray()
    finished = False
    try:
        while not finished:
            chunk = os.read(0, 1 << 20)
            if not chunk:  # the parent closed the pipe or died: keep what was handed over, no summary
                writer.flush()
                fh.flush()
                os.fsync(fh.fileno())
                return 0
            buf += chunk
            at = 0
            while len(buf) - at >= FRAME.size:
                op, ident, log_ns, pub_ns, n = FRAME.unpack_from(buf, at)
                end = at + FRAME.size + n
                if end > len(buf):
                    break
                body = bytes(buf[at + FRAME.size : end])
                at = end
                if op == OP_MSG:
                    writer.add_message(ident, log_ns, body, pub_ns)
                elif op == OP_CALL:
                    name, args, kwargs = pickle.loads(body)
                    want = kwargs.pop("_expect_id", None)
                    got = getattr(writer, name)(*args, **kwargs)
                    if want is not None and got != want:
                        _say(f"error {path}: {name} gave id {got}, the recorder expected {want}")
                        return 1
                elif op == OP_FLUSH:
                    writer.flush()
                    if ident == 1:
                        os.fsync(fh.fileno())
                        _say("flushed")
                elif op == OP_FINISH:
                    writer.finish()
                    fh.flush()
                    os.fsync(fh.fileno())
                    finished = True
                    break
                else:
                    _say(f"error {path}: unknown frame {op} from the recorder")
                    return 1
            del buf[:at]
    except OSError as exc:
        _say(f"error {path}: recording stopped: {exc.strerror or exc}")
        return 1
    finally:
        try:
            fh.close()
        except OSError:
            pass  # the error that stopped the writing was said already
    _say("done")
    return 0


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # it ends when its parent closes the pipe
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return _serve(Path(argv[0]), int(argv[1]))


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
