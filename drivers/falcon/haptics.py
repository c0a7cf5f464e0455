"""Haptic guidance rendered beside the Falcon, every device cycle (1 kHz).

The twin no longer sends the field's force through the network: it sends a
:class:`drivers.wire.HapticGuidance` (which field by its content hash, whether guidance is on,
and the grip-to-tip mapping of the follow mode), and the driver evaluates the same baked field
(:class:`haptics.BakedField`, from the same field file, :mod:`haptics.field_file`) at the point
the grip maps to, each cycle, from the grip position it has just measured. The twin's
:class:`drivers.wire.FalconForce` (a constraint force, e.g. a wall when the gate rejects a step)
still travels as before and is added by :class:`drivers.falcon.device.FalconDevice`, which
limits the sum to the device's force.

The point where the field is evaluated (``FIELD`` mode)::

    grip_ws = mapping.to_workspace(p_dev)                    (the driver's absolute mapping)
    x       = anchor_tip_m + scale * (grip_ws - anchor_grip_m)
    v       = scale * mapping.velocity_to_workspace(v_dev)
    F_dev   = mapping.force_to_device(field.force_xyz(x, v))

(today's absolute mapping: anchors zero, scale 1). ``HOLD`` mode is a spring of
``hold_stiffness_n_per_m`` toward ``anchor_grip_m`` (the grip where the clutch was pressed), its
force at most ``hold_max_n`` (the twin's :func:`twin.teleop.clutch_hold_force`, rendered here);
``OFF`` renders nothing.

Fail closed: a guidance record older than the driver's force staleness limit, one naming a
field the driver does not hold, or whose file's content hash (recomputed from the file,
:func:`haptics.field_file.baked_content_hash`) is not the hash named, renders zero guidance,
and the last two are said in an event (rate-limited, with counts).

Pure parts: :class:`GuidanceMap` and :func:`guidance_force_device` (numpy in, numpy out).
:class:`FieldStore` reads field files (``--field FILE``, or ``--field-dir DIR`` where a field
is found by its hash as ``field-<first 24 hex digits>.npz``, the twin's cache names, and
loaded on a thread of its own, never on the device loop). :class:`LocalGuidance` holds the
latest accepted guidance and gives the device loop its force.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from drivers import wire
from drivers.throttle import Throttle

from .mapping import WorkspaceMapping

log = logging.getLogger("pcnl.falcon.haptics")

ZERO = np.zeros(3)
ZERO.setflags(write=False)

#: event kinds (the driver's events on ``Keys.falcon_event``)
FIELD_UNKNOWN = "GUIDANCE_FIELD_UNKNOWN"
FIELD_MISMATCH = "GUIDANCE_FIELD_MISMATCH"
FIELD_LOADED = "GUIDANCE_FIELD_LOADED"
GUIDANCE_STALE = "GUIDANCE_STALE"
GUIDANCE_FAILED = "GUIDANCE_FAILED"


class Field(Protocol):
    """What the renderer needs of a field: :meth:`haptics.BakedField.force_xyz`."""

    def force_xyz(
        self, x: float, y: float, z: float, vx: float = 0.0, vy: float = 0.0, vz: float = 0.0
    ) -> tuple[float, float, float]: ...


@dataclass(frozen=True)
class GuidanceMap:
    """The grip-to-field-point map of one :class:`drivers.wire.HapticGuidance` (module docstring)."""

    mode: wire.GuidanceMode = wire.GuidanceMode.OFF
    anchor_grip_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    anchor_tip_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    hold_stiffness_n_per_m: float = 0.0
    hold_max_n: float = 0.0

    @staticmethod
    def from_message(msg: wire.HapticGuidance) -> GuidanceMap:
        g, t = msg.anchor_grip_m, msg.anchor_tip_m
        return GuidanceMap(
            wire.GuidanceMode(msg.mode),
            (float(g[0]), float(g[1]), float(g[2])),
            (float(t[0]), float(t[1]), float(t[2])),
            float(msg.scale),
            float(msg.hold_stiffness_n_per_m),
            float(msg.hold_max_n),
        )

    def field_point(self, grip_workspace_m: np.ndarray) -> np.ndarray:
        """Where the field is evaluated for the grip at ``grip_workspace_m`` (mapped into the workspace)."""
        return np.asarray(self.anchor_tip_m) + self.scale * (
            np.asarray(grip_workspace_m, dtype=float) - np.asarray(self.anchor_grip_m)
        )


def guidance_force_device(
    field: Field | None,
    mapping: WorkspaceMapping,
    guide: GuidanceMap,
    position_device_m: np.ndarray,
    velocity_device_m_s: np.ndarray,
) -> np.ndarray:
    """The guidance force (N, device frame) for the grip at ``position_device_m`` moving at
    ``velocity_device_m_s`` (pure; module docstring). Zero in ``OFF`` mode, or in ``FIELD``
    mode without a field. Non-finite input raises ``ValueError`` (the caller renders zero)."""
    if guide.mode is wire.GuidanceMode.OFF:
        return ZERO
    grip = mapping.to_workspace(position_device_m)
    if guide.mode is wire.GuidanceMode.HOLD:
        f_ws = guide.hold_stiffness_n_per_m * (np.asarray(guide.anchor_grip_m) - grip)
        n = float(np.linalg.norm(f_ws))
        if n > guide.hold_max_n:
            f_ws = f_ws * (guide.hold_max_n / n)
        return mapping.force_to_device(f_ws)
    if field is None:
        return ZERO
    x = guide.field_point(grip)
    v = guide.scale * mapping.velocity_to_workspace(velocity_device_m_s)
    fx, fy, fz = field.force_xyz(float(x[0]), float(x[1]), float(x[2]), float(v[0]), float(v[1]), float(v[2]))
    return mapping.force_to_device((fx, fy, fz))


# --------------------------------------------------------------------------- the field files


class FieldStoreError(ValueError):
    """A field file given on the command line that cannot be used (named in the message)."""


@dataclass(frozen=True)
class Resolution:
    """What :meth:`FieldStore.resolve` found for a hash: the field, or why there is none."""

    field: Any | None
    problem: str | None = None  # an event kind (FIELD_UNKNOWN, FIELD_MISMATCH), None when found or loading
    text: str = ""


def _content_hash(baked: Any) -> str:
    from haptics.field_file import baked_content_hash

    return baked_content_hash(baked)


class FieldStore:
    """The baked fields this driver can render, keyed by their content hash (recomputed from each
    file's content when it is loaded, never taken from its name).

    ``files`` are loaded now (:class:`FieldStoreError` for one that cannot be read or hashed);
    ``directory`` is searched on demand for ``field-<hash[:24]>.npz`` and such a file is loaded
    on a thread of its own (``on_event(severity, kind, text)`` says it loaded; a failure is
    returned by the next :meth:`resolve` of that hash, for ``retry_after_s``). At most
    ``max_loaded`` fields from the directory are kept (the oldest is dropped)."""

    def __init__(
        self,
        files: Iterable[str | Path] = (),
        directory: str | Path | None = None,
        *,
        on_event: Callable[[wire.Severity, str, str], None] | None = None,
        max_loaded: int = 2,
        retry_after_s: float = 5.0,
        require_directory: bool = True,
    ) -> None:
        self.directory = Path(directory) if directory is not None else None
        # the default (the user cache's fields folder) may not exist until the twin bakes its first field
        if self.directory is not None and require_directory and not self.directory.is_dir():
            raise FieldStoreError(f"--field-dir {self.directory}: no such directory")
        self.on_event = on_event
        self.max_loaded = max_loaded
        self.retry_after_s = retry_after_s
        self._lock = threading.Lock()
        self._pinned: dict[str, Any] = {}  # hash -> field, from files given
        self._loaded: dict[str, Any] = {}  # hash -> field, from the directory (insertion order = age)
        self._names: dict[str, str] = {}  # hash -> where it came from
        self._loading: set[str] = set()
        self._failed: dict[str, tuple[float, str, str]] = {}  # hash -> (when, kind, text)
        self.loads = 0
        for f in files:
            self.add_file(f)

    def add_file(self, path: str | Path) -> str:
        """Load one field file now and keep it; its content hash."""
        from haptics.field_file import FieldFileError, load_field

        try:
            baked = load_field(path)
            h = _content_hash(baked)
        except (FieldFileError, ValueError) as exc:
            raise FieldStoreError(f"--field {path}: {exc}") from None
        with self._lock:
            self._pinned[h] = baked
            self._names[h] = str(path)
        return h

    def add(self, baked: Any, name: str = "in memory") -> str:
        """Keep an already loaded field (tests, the bench); its content hash."""
        h = _content_hash(baked)
        with self._lock:
            self._pinned[h] = baked
            self._names[h] = name
        return h

    @property
    def hashes(self) -> tuple[str, ...]:
        with self._lock:
            return (*self._pinned, *self._loaded)

    def _held(self) -> str:
        held = [h[:12] for h in (*self._pinned, *self._loaded)]
        return ", ".join(held) if held else "none"

    def resolve(self, field_hash: str, now_s: float | None = None) -> Resolution:
        """The field of ``field_hash``, or why there is none (a load from the directory may start)."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            f = self._pinned.get(field_hash)
            if f is None:
                f = self._loaded.get(field_hash)
            if f is not None:
                return Resolution(f)
            if not field_hash:
                return Resolution(None, FIELD_UNKNOWN, "guidance zero: the twin's guidance names no field")
            if field_hash in self._loading:
                return Resolution(None)
            failed = self._failed.get(field_hash)
            if failed is not None and now_s - failed[0] < self.retry_after_s:
                return Resolution(None, failed[1], failed[2])
            path = (
                self.directory / f"field-{field_hash[:24]}.npz"
                if self.directory is not None and all(c in "0123456789abcdef" for c in field_hash)
                else None
            )
            if path is None or not path.is_file():
                held = bool(self._pinned or self._loaded)
                where = " (none in --field-dir)" if self.directory is not None else ""
                text = f"guidance zero: the twin names field {field_hash[:12]}, this driver holds {self._held()}{where}"
                return Resolution(None, FIELD_MISMATCH if held else FIELD_UNKNOWN, text)
            self._loading.add(field_hash)
        threading.Thread(target=self._load, args=(field_hash, path), name="falcon-field-load", daemon=True).start()
        return Resolution(None)

    def _say(self, severity: wire.Severity, kind: str, text: str) -> None:
        (log.info if severity is wire.Severity.INFO else log.warning)("%s", text)
        if self.on_event is not None:
            try:
                self.on_event(severity, kind, text)
            except Exception as exc:  # a bus going away must not stop the loader
                log.warning("could not report %s: %s", kind, exc)

    def _load(self, field_hash: str, path: Path) -> None:
        from haptics.field_file import FieldFileError, load_field

        kind, text = FIELD_MISMATCH, ""
        try:
            baked = load_field(path)
            got = _content_hash(baked)
            if got == field_hash:
                with self._lock:
                    self._loaded[field_hash] = baked
                    self._names[field_hash] = str(path)
                    while len(self._loaded) > self.max_loaded:
                        del self._loaded[next(iter(self._loaded))]
                    self._failed.pop(field_hash, None)
                    self._loading.discard(field_hash)
                    self.loads += 1
                self._say(wire.Severity.INFO, FIELD_LOADED, f"field {field_hash[:12]} loaded from {path.name}")
                return
            text = f"guidance zero: {path.name} holds field {got[:12]}, not {field_hash[:12]}"
        except (FieldFileError, ValueError) as exc:
            text = f"guidance zero: field {field_hash[:12]} unusable: {exc}"
        except Exception as exc:  # never let the loader die silently
            text = f"guidance zero: field {field_hash[:12]} failed to load: {exc!r}"
        with self._lock:
            self._failed[field_hash] = (time.monotonic(), kind, text)
            self._loading.discard(field_hash)
        log.warning("%s", text)  # the event goes out, rate-limited, when the next guidance record names it

    def wait_idle(self, timeout_s: float) -> bool:
        """True once no load is under way (tests): polls with a deadline."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if not self._loading:
                    return True
            time.sleep(0.005)
        return False


# --------------------------------------------------------------------------- the renderer


@dataclass(frozen=True)
class _Active:
    guide: GuidanceMap
    field: Any | None
    field_hash: str
    t_ns: int


@dataclass
class GuidanceStats:
    accepted: int = 0
    rendered: int = 0  # cycles with a guidance force computed
    stale_cycles: int = 0
    no_field_cycles: int = 0
    failures: int = 0
    stale_events: int = 0


class LocalGuidance:
    """The latest accepted :class:`drivers.wire.HapticGuidance` and the force it asks for.

    :meth:`offer` is called from the node's bus thread with a record that passed the tag and the
    sender/order rules; :meth:`force_device` from the device loop, every cycle (it is the
    device's ``guidance`` hook). ``stale_s`` is the force record's staleness limit. Problems go to
    ``on_event(severity, kind, text, count)`` at most once per ``event_interval_s`` per kind."""

    def __init__(
        self,
        mapping: WorkspaceMapping,
        store: FieldStore,
        stale_s: float,
        *,
        on_event: Callable[[wire.Severity, str, str, int], None] | None = None,
        event_interval_s: float = 1.0,
        clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(stale_s) and stale_s > 0):
            raise ValueError(f"stale_s must be positive and finite, got {stale_s!r}")
        self.mapping = mapping
        self.store = store
        self.stale_ns = int(stale_s * 1e9)
        self.on_event = on_event
        self.clock_s = clock_s
        self.stats = GuidanceStats()
        self._active: _Active | None = None
        self._was_fresh = False
        self._throttles: dict[str, Throttle] = {}
        self._interval_s = event_interval_s
        self._tlock = threading.Lock()

    def report(self, severity: wire.Severity, kind: str, text: str) -> None:
        """Say ``text`` (event and log line) at most once per interval for ``kind``, with the count."""
        with self._tlock:
            th = self._throttles.get(kind)
            if th is None:
                th = self._throttles[kind] = Throttle(self._interval_s)
        n = th.report(self.clock_s())
        if n is None:
            return
        log.warning("%s (%d since the last report)", text, n)
        if self.on_event is not None:
            self.on_event(severity, kind, text, n)

    def offer(self, msg: wire.HapticGuidance, t_mono_ns: int, now_ns: int) -> None:
        """Take an accepted guidance record (stamped ``t_mono_ns``, received at ``now_ns``)."""
        guide = GuidanceMap.from_message(msg)
        field = None
        if guide.mode is wire.GuidanceMode.FIELD:
            r = self.store.resolve(msg.field_hash)
            field = r.field
            if r.problem is not None:
                self.report(wire.Severity.WARNING, r.problem, r.text)
        self.stats.accepted += 1
        self._active = _Active(guide, field, msg.field_hash, min(int(t_mono_ns), int(now_ns)))

    @property
    def active(self) -> GuidanceMap | None:
        a = self._active
        return None if a is None else a.guide

    def force_device(self, position_device_m: np.ndarray, velocity_device_m_s: np.ndarray, now_ns: int) -> np.ndarray:
        """The guidance force for this cycle (N, device frame): zero when off, stale or without its field."""
        a = self._active
        if a is None or a.guide.mode is wire.GuidanceMode.OFF:
            self._was_fresh = False
            return ZERO
        if now_ns - a.t_ns > self.stale_ns:
            self.stats.stale_cycles += 1
            if self._was_fresh:
                self._was_fresh = False
                self.stats.stale_events += 1
                self.report(
                    wire.Severity.WARNING,
                    GUIDANCE_STALE,
                    f"guidance zero: the twin's guidance is older than {self.stale_ns * 1e-6:.0f} ms",
                )
            return ZERO
        self._was_fresh = True
        if a.guide.mode is wire.GuidanceMode.FIELD and a.field is None:
            self.stats.no_field_cycles += 1
            return ZERO
        try:
            f = guidance_force_device(a.field, self.mapping, a.guide, position_device_m, velocity_device_m_s)
        except (ValueError, ArithmeticError) as exc:
            self.stats.failures += 1
            self.report(wire.Severity.WARNING, GUIDANCE_FAILED, f"guidance zero: not rendered: {exc}")
            return ZERO
        self.stats.rendered += 1
        return f
