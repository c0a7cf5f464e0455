"""The deployment secret and the record tags that authenticate the command path.

Every record on the bus carries an HMAC-SHA256 tag over its header and payload
(:mod:`drivers.wire`), keyed by one per-deployment secret that the twin, the
drivers and the operator console read from a key file (``pcnl-twin keygen``).
A record whose tag does not verify is dropped and counted; a node started
without a key refuses to run.

Why HMAC-SHA256 (standard library) and not Ed25519 signatures: the command
path runs at 0.5-1 kHz per stream and its latency budget is a fraction of a
millisecond. An HMAC tag costs about a microsecond to make and to check in
CPython; an Ed25519 verification through ``cryptography`` costs tens of
microseconds per record, at every hop, on every record. The price is that
every key holder can tag any record: the key authenticates the *deployment*
(who may speak at all), not the role inside it. Roles are kept apart by the
transport (mutual TLS and access control per certificate, the lab deployment)
and by each consumer's rules (the robot driver obeys one approver identity and
one session of it, re-armed only by the operator).

Key file format (text, one line)::

    pcnl-twin-key-v1 <64 hex digits>

written with mode 0600; a key file that others can read or write is refused.
The key is never logged: :class:`AuthKey` prints only its id (a fingerprint
that lets an engineer check that two nodes hold the same key).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

KEY_FILE_HEADER = "pcnl-twin-key-v1"
KEY_BYTES = 32
TAG_BYTES = 32
#: environment variable naming the key file, used when a node gets no --key-file
KEY_FILE_ENV = "PCNL_KEY_FILE"
_DOMAIN = b"pcnl-twin wire record tag v2"


class KeyFileError(ValueError):
    """A key file that is missing, malformed or not private (the message says which)."""


class AuthKey:
    """A deployment secret. ``tag(data)`` is the record tag; ``verify`` compares in constant time."""

    __slots__ = ("_mac_key", "_base", "key_id")

    def __init__(self, secret: bytes):
        if not isinstance(secret, (bytes, bytearray)) or len(secret) != KEY_BYTES:
            raise KeyFileError(f"a deployment key is {KEY_BYTES} bytes")
        # a derived key: the secret itself never touches a record
        self._init(hmac.digest(bytes(secret), _DOMAIN, "sha256"))
        self.key_id = hashlib.sha256(b"pcnl-twin key id" + bytes(secret)).hexdigest()[:12]

    def _init(self, mac_key: bytes) -> None:
        self._mac_key = mac_key
        # Each tag copies this keyed HMAC and feeds it the record. Not hmac.digest(): CPython's one-shot
        # HMAC releases the GIL around every call, and taking it back waits for whichever thread took it
        # (up to the 5 ms switch interval): with any other busy thread in the process a 1.6 us tag cost
        # about 2 ms (bench_session_overhead, unit_tests/test_auth.py). copy/update/digest of a short
        # record keep the GIL and cost the same 1.7 us alone.
        self._base = hmac.new(mac_key, digestmod="sha256")

    def __getstate__(self) -> tuple[bytes, str]:
        return (self._mac_key, self.key_id)

    def __setstate__(self, state: tuple[bytes, str]) -> None:
        self._init(state[0])
        self.key_id = state[1]

    @classmethod
    def generate(cls) -> AuthKey:
        """A fresh random key (for a run whose nodes are started together, e.g. tests, rehearsal)."""
        return cls(secrets.token_bytes(KEY_BYTES))

    def tag(self, data: bytes) -> bytes:
        h = self._base.copy()
        h.update(data)
        return h.digest()

    def verify(self, data: bytes, tag: bytes) -> bool:
        return hmac.compare_digest(self.tag(data), tag)

    def __repr__(self) -> str:
        return f"AuthKey(id={self.key_id})"

    __str__ = __repr__


def write_key_file(path: str | os.PathLike, *, overwrite: bool = False) -> AuthKey:
    """Generate a key and write it to ``path`` (mode 0600). Refuses to replace a file unless ``overwrite``."""
    path = Path(path)
    secret = secrets.token_bytes(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError as exc:
        raise KeyFileError(f"key file {path} exists already; keep it, or remove it first to make a new one") from exc
    except OSError as exc:
        raise KeyFileError(f"cannot write key file {path}: {exc.strerror}") from exc
    with os.fdopen(fd, "w") as fh:
        os.fchmod(fh.fileno(), 0o600)
        fh.write(f"{KEY_FILE_HEADER} {secret.hex()}\n")
    return AuthKey(secret)


def read_key_file(path: str | os.PathLike) -> AuthKey:
    """Load the key at ``path``; :class:`KeyFileError` names what is wrong (never the key)."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError as exc:
        raise KeyFileError(f"key file {path} does not exist; make one with 'pcnl-twin keygen --out {path}'") from exc
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {path} is not a regular file")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(
            f"key file {path} is accessible by other users (mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it"
        )
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"key file {path} is not a pcnl-twin key file") from exc
    parts = text.split()
    if len(parts) != 2 or parts[0] != KEY_FILE_HEADER:
        raise KeyFileError(f"key file {path} is not a pcnl-twin key file (expected '{KEY_FILE_HEADER} <hex>')")
    try:
        secret = bytes.fromhex(parts[1])
    except ValueError as exc:
        raise KeyFileError(f"key file {path}: the key is not hexadecimal") from exc
    if len(secret) != KEY_BYTES:
        raise KeyFileError(f"key file {path}: the key is {len(secret)} bytes, expected {KEY_BYTES}")
    return AuthKey(secret)


def resolve_key_file(path: str | os.PathLike | None) -> AuthKey:
    """The key of ``--key-file`` or, without one, of ``$PCNL_KEY_FILE``; refuses to run with neither."""
    if path is None:
        env = os.environ.get(KEY_FILE_ENV)
        if not env:
            raise KeyFileError(
                f"no deployment key: pass --key-file FILE or set {KEY_FILE_ENV} "
                "(make one with 'pcnl-twin keygen --out FILE'); "
                "a node without a key trusts no one and does not run"
            )
        path = env
    return read_key_file(path)
