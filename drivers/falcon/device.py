"""The Falcon device loop: lockstep I/O at 1 kHz on a dedicated thread.

Each cycle (:meth:`FalconDevice.step`):

1. build the command: the homing bit always, RED until all three arms are
   homed and GREEN after; motor commands from the latest force only when the
   device is homed, the force is fresh (younger than ``stale_force_s``,
   default 20 ms) and the grip position is known; zero torque otherwise
   (and always on the first cycles and at close); plus, when a ``guidance`` hook is set
   (:class:`drivers.falcon.haptics.LocalGuidance`), the guidance force it computes from the
   grip's position and velocity, every cycle; the sum is limited to ``max_force_n``;
2. write the 16-byte frame and wait (at most ``reply_timeout_s``) for the reply,
   reassembling split, merged or broken frames (:class:`~drivers.falcon.codec.FrameReader`);
3. decode encoders, buttons and homing bits; forward kinematics (warm-started,
   reset when homing completes, because the encoder reference jumps then);
   velocity by a filtered finite difference; button edges;
4. hand a :class:`GripSample` to the ``on_sample`` callback.

Faults never crash the loop: a missing reply, a USB read error, a malformed
frame or a failed kinematics solve are logged (rate-limited) and counted in
:class:`DeviceStats`; a vanished device (or too many consecutive errors) stops
the loop with an ERROR log line and ``on_fault``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import codec
from . import kinematics as kin
from .mapping import DEFAULT_MAPPING, WorkspaceMapping
from .transport import DeviceGone, Transport, TransportError

log = logging.getLogger("pcnl.falcon.device")


class ForceCommandError(ValueError):
    """A force command that is not three finite newtons."""


@dataclass(frozen=True)
class DeviceConfig:
    loop_hz: float = 1000.0
    stale_force_s: float = 0.020
    max_force_n: float = kin.DEFAULT_MAX_FORCE_N
    max_command: int = kin.MAX_MOTOR_COMMAND
    reply_timeout_s: float = 0.002
    velocity_cutoff_hz: float = 40.0
    spin_s: float = 0.0002  # busy-wait this long before each deadline (sleep overshoots)
    max_consecutive_errors: int = 200
    log_interval_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("loop_hz", "stale_force_s", "max_force_n", "reply_timeout_s", "velocity_cutoff_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"DeviceConfig.{name} must be a positive finite number, got {v!r}")
        if not 0 < self.max_command <= 32767:
            raise ValueError(f"DeviceConfig.max_command must be in 1..32767, got {self.max_command}")


@dataclass(frozen=True)
class GripSample:
    """One cycle's result. Positions are meaningful only when ``homed``."""

    t_mono_ns: int
    cycle: int
    encoders: tuple[int, int, int]
    position_device_m: np.ndarray
    velocity_device_m_s: np.ndarray
    buttons: int
    pressed: int
    released: int
    homing: int
    homed: bool
    commands: tuple[int, int, int]  # motor commands sent this cycle
    force_device_n: np.ndarray  # force those commands were computed for
    force_fresh: bool
    reply_ok: bool
    guidance_device_n: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the guidance part of the force


@dataclass
class DeviceStats:
    cycles: int = 0
    replies: int = 0
    missed_replies: int = 0
    read_errors: int = 0
    write_errors: int = 0
    malformed_frames: int = 0
    discarded_bytes: int = 0
    extra_replies: int = 0
    late_replies: int = 0
    fk_failures: int = 0
    force_failures: int = 0
    guidance_failures: int = 0
    stale_zeroings: int = 0
    overruns: int = 0
    counts: dict = field(default_factory=dict)


class _RateLimitedLog:
    """Logs the first occurrence of each kind at once, then at most once per interval with a count."""

    def __init__(self, logger: logging.Logger, interval_s: float):
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, level: int, kind: str, text: str) -> None:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        n = self._suppressed.pop(kind, 0)
        self._last[kind] = now
        self.logger.log(level, "%s%s", text, f" ({n} more since the last report)" if n else "")


class FalconDevice:
    """The device loop over a transport whose firmware is already running
    (see :func:`drivers.falcon.firmware.ensure_firmware`)."""

    def __init__(
        self,
        transport: Transport,
        config: DeviceConfig = DeviceConfig(),
        mapping: WorkspaceMapping = DEFAULT_MAPPING,
        on_sample: Callable[[GripSample], None] | None = None,
        on_fault: Callable[[str, str], None] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ):
        self.transport = transport
        self.config = config
        self.mapping = mapping
        self.on_sample = on_sample
        self.on_fault = on_fault
        self.clock_ns = clock_ns
        #: guidance(position_device_m, velocity_device_m_s, now_ns) -> force (N, device frame), called every
        #: cycle once homed (drivers.falcon.haptics.LocalGuidance.force_device); added to the force command
        self.guidance: Callable[[np.ndarray, np.ndarray, int], np.ndarray] | None = None
        self.stats = DeviceStats()
        self._log = _RateLimitedLog(log, config.log_interval_s)
        self._reader = codec.FrameReader()
        self._fk = kin.ForwardKinematics()
        self._lock = threading.Lock()
        self._force_dev = np.zeros(3)
        self._force_t_ns: int | None = None
        self._was_fresh = False
        self._homing = 0
        self._homed = False
        self._buttons = 0
        self._position: np.ndarray | None = None
        self._velocity = np.zeros(3)
        self._last_t_ns: int | None = None
        self._encoders = (0, 0, 0)
        self._consecutive_errors = 0
        self._drain = False  # after a missed reply, drop its late arrival before the next write
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.latest: GripSample | None = None
        self.failed: str | None = None  # why the loop stopped, if it did on its own
        self.period_log: list[int] | None = None  # set to [] to record cycle start times (bench)

    # ------------------------------------------------------------------ commands from outside

    def set_force_device(self, force_n, t_mono_ns: int | None = None) -> None:
        """Latest force command, newtons in the device frame. ``t_mono_ns`` is when
        it was made (the sender's monotonic clock); it goes stale ``stale_force_s`` later."""
        f = np.asarray(force_n, dtype=float).reshape(-1)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ForceCommandError(f"force command must be 3 finite newtons, got {force_n!r}")
        now = self.clock_ns()
        t = now if t_mono_ns is None else min(int(t_mono_ns), now)
        with self._lock:
            self._force_dev = f
            self._force_t_ns = t

    def set_force_workspace(self, force_workspace_n, t_mono_ns: int | None = None) -> None:
        """Latest force command in the robot workspace frame (mapped back to the device frame)."""
        f = np.asarray(force_workspace_n, dtype=float).reshape(-1)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ForceCommandError(f"force command must be 3 finite newtons, got {force_workspace_n!r}")
        self.set_force_device(self.mapping.force_to_device(f), t_mono_ns)

    @property
    def homed(self) -> bool:
        return self._homed

    # ------------------------------------------------------------------ one cycle

    def _fault(self, level: int, kind: str, text: str) -> None:
        self.stats.counts[kind] = self.stats.counts.get(kind, 0) + 1
        self._log(level, kind, text)

    def _command(self, now_ns: int):
        flags = codec.CommandFlags.HOMING | (codec.CommandFlags.GREEN if self._homed else codec.CommandFlags.RED)
        with self._lock:
            f = self._force_dev
            t = self._force_t_ns
        fresh = t is not None and (now_ns - t) <= self.config.stale_force_s * 1e9
        if self._was_fresh and not fresh:
            self.stats.stale_zeroings += 1
            self._fault(
                logging.WARNING,
                "stale_force",
                f"force command is older than {self.config.stale_force_s * 1e3:.0f} ms: torque zeroed",
            )
        self._was_fresh = fresh
        cmds, applied = (0, 0, 0), np.zeros(3)
        guide = np.zeros(3)
        if self.guidance is not None and self._homed and self._position is not None:
            try:
                g = np.asarray(self.guidance(self._position, self._velocity, now_ns), dtype=float).reshape(-1)
                if g.shape != (3,) or not np.all(np.isfinite(g)):
                    raise ForceCommandError(f"guidance force must be 3 finite newtons, got {g!r}")
                guide = g
            except Exception as exc:  # a broken guidance must not stop the haptic loop: no guidance force
                self.stats.guidance_failures += 1
                self._fault(logging.WARNING, "guidance", f"guidance force not applied: {exc!r}")
        total = f + guide if fresh else guide
        if self._homed and self._position is not None and np.any(total):
            try:
                mc = kin.motor_commands(self._position, total, self.config.max_force_n, self.config.max_command)
                cmds, applied = mc.commands, mc.force_n
            except kin.KinematicsError as exc:
                self.stats.force_failures += 1
                self._fault(logging.WARNING, "force_mapping", f"force not applied: {exc}")
        return cmds, int(flags), applied, fresh, guide

    def _exchange(self, frame: bytes):
        """Write one command, return the newest reply (or None)."""
        t = self.transport
        if self._drain:
            self._drain = False
            try:
                late = self._reader.feed(t.read(64, 0.0))
            except DeviceGone:
                raise
            except TransportError:
                late = []
            if late:
                self.stats.late_replies += len(late)
                self._fault(logging.INFO, "late_reply", f"dropped {len(late)} late reply(ies) to keep strict lockstep")
        try:
            t.write(frame)
        except DeviceGone:
            raise
        except TransportError as exc:
            self.stats.write_errors += 1
            self._fault(logging.WARNING, "write_error", f"USB write error: {exc}; retrying next cycle")
            return None
        deadline = time.monotonic() + self.config.reply_timeout_s
        replies: list[codec.Reply] = []
        while not replies:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                data = t.read(64, left)
            except DeviceGone:
                raise
            except TransportError as exc:
                self.stats.read_errors += 1
                self._fault(logging.WARNING, "read_error", f"USB read error: {exc}; retrying next cycle")
                return None
            if data:
                before_m, before_d = self._reader.malformed_frames, self._reader.discarded_bytes
                replies = self._reader.feed(data)
                if self._reader.discarded_bytes != before_d:
                    self.stats.malformed_frames = self._reader.malformed_frames
                    self.stats.discarded_bytes = self._reader.discarded_bytes
                    self._fault(
                        logging.WARNING,
                        "malformed",
                        f"broken reply stream: skipped {self._reader.discarded_bytes - before_d} bytes "
                        f"({self._reader.malformed_frames - before_m} malformed frames) to resynchronise",
                    )
        if not replies:
            self.stats.missed_replies += 1
            self._drain = True
            self._fault(
                logging.WARNING,
                "missed_reply",
                f"no reply within {self.config.reply_timeout_s * 1e3:.1f} ms; sending the next command",
            )
            return None
        if len(replies) > 1:
            self.stats.extra_replies += len(replies) - 1
            self._fault(logging.INFO, "extra_replies", f"{len(replies)} replies arrived together; using the newest")
        return replies[-1]

    def step(self) -> GripSample:
        """Run one lockstep cycle. Raises :class:`DeviceGone` when the device vanished."""
        now = self.clock_ns()
        cmds, flags, applied, fresh, guide = self._command(now)
        reply = self._exchange(codec.encode_command(cmds, flags))
        self.stats.cycles += 1
        pressed = released = 0
        if reply is None:
            self._consecutive_errors += 1
            if self._consecutive_errors >= self.config.max_consecutive_errors:
                raise DeviceGone(f"{self._consecutive_errors} cycles in a row without a reply")
        else:
            self._consecutive_errors = 0
            self.stats.replies += 1
            pressed = reply.buttons & ~self._buttons
            released = self._buttons & ~reply.buttons
            self._buttons = reply.buttons
            if reply.homing != self._homing:
                became = reply.homed and not self._homed
                lost = self._homed and not reply.homed
                self._homing = reply.homing
                self._homed = reply.homed
                if became:
                    log.info("all three Falcon arms homed; forces enabled, LED green")
                    self._fk.reset()
                    self._position, self._last_t_ns = None, None
                    self._velocity = np.zeros(3)
                    if self.on_fault:
                        self.on_fault("HOMED", "all three Falcon arms are homed")
                elif lost:
                    log.warning(
                        "Falcon lost its homing (bits 0x%x); forces disabled until it is homed again", reply.homing
                    )
                    if self.on_fault:
                        self.on_fault("HOMING_LOST", f"Falcon lost its homing (bits 0x{reply.homing:x})")
            self._encoders = reply.encoders
            r = self._fk.solve_encoders(reply.encoders)
            if r.converged:
                pos = r.position_m
                if self._position is not None and self._last_t_ns is not None and now > self._last_t_ns:
                    dt = (now - self._last_t_ns) * 1e-9
                    raw = (pos - self._position) / dt
                    a = 1.0 - math.exp(-2 * math.pi * self.config.velocity_cutoff_hz * dt)
                    self._velocity = self._velocity + a * (raw - self._velocity)
                self._position, self._last_t_ns = pos, now
            else:
                self.stats.fk_failures += 1
                self._fault(
                    logging.WARNING,
                    "fk",
                    f"forward kinematics did not converge for encoders {reply.encoders}; keeping the last position",
                )
        pos = self._position if self._position is not None else self._fk.last_position_m
        sample = GripSample(
            now,
            self.stats.cycles,
            self._encoders,
            pos,
            self._velocity.copy(),
            self._buttons,
            pressed,
            released,
            self._homing,
            self._homed,
            cmds,
            applied,
            fresh,
            reply is not None,
            guide,
        )
        self.latest = sample
        if self.on_sample is not None:
            try:
                self.on_sample(sample)
            except Exception as exc:  # a subscriber's bug must not stop the haptic loop
                self._fault(logging.ERROR, "on_sample", f"sample callback failed: {exc!r}")
        return sample

    # ------------------------------------------------------------------ the thread

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("device loop already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="falcon-loop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period_ns = int(1e9 / self.config.loop_hz)
        spin_ns = int(self.config.spin_s * 1e9)
        next_t = time.monotonic_ns()
        try:
            while not self._stop.is_set():
                if self.period_log is not None:
                    self.period_log.append(time.monotonic_ns())
                self.step()
                next_t += period_ns
                now = time.monotonic_ns()
                if now - next_t > 10 * period_ns:  # far behind: do not burst, restart the schedule
                    self.stats.overruns += 1
                    next_t = now
                    continue
                sleep_ns = next_t - now - spin_ns
                if sleep_ns > 0:
                    time.sleep(sleep_ns * 1e-9)
                while time.monotonic_ns() < next_t:
                    pass
        except DeviceGone as exc:
            self.failed = str(exc)
            log.error("Falcon device lost: %s; device loop stopped", exc)
            if self.on_fault:
                self.on_fault("DEVICE_LOST", f"Falcon device lost: {exc}")
        except Exception as exc:  # never die silently
            self.failed = repr(exc)
            log.exception("Falcon device loop crashed")
            if self.on_fault:
                self.on_fault("DEVICE_LOOP_CRASHED", f"Falcon device loop crashed: {exc!r}")

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the loop, then send zero torque (best effort) and close the transport."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        with self._lock:
            self._force_dev = np.zeros(3)
            self._force_t_ns = None
        zero = codec.encode_command((0, 0, 0), codec.CommandFlags.HOMING)
        try:
            for _ in range(3):
                self.transport.write(zero)
                self.transport.read(64, self.config.reply_timeout_s)
        except TransportError:
            pass
        try:
            self.transport.close()
        except Exception:
            pass
