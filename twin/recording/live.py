"""A shadow-mode session's recording, set up as the twin node sets it up (one copy, for the node and the benchmarks).

:meth:`LiveRecording.open` opens a :class:`~twin.recording.writer.SessionRecorder` with the session's
metadata (what a replay rebuilds the loop from: :func:`twin.recording.replay.live_session_metadata`),
wraps the loop's bus in a :class:`~twin.recording.bus.RecordingBus`, and makes the live-trials
tracker; :meth:`LiveRecording.attach` records a built loop's ticks with the tracker following them
on the writer thread (:meth:`SessionRecorder.record_loop`); :meth:`LiveRecording.close` ends the trial
under way after the last tick and closes the file.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers import clock as _clock
from twin.recording.bus import RecordingBus, default_decode_keys
from twin.recording.replay import field_id, live_session_metadata
from twin.recording.trials import LiveTrials
from twin.recording.writer import RecorderStats, SessionRecorder


@dataclass(frozen=True)
class LiveRecording:
    """The recorder, the recording bus the loop must be built on, and the trials tracker."""

    recorder: SessionRecorder
    bus: RecordingBus
    trials: LiveTrials

    @classmethod
    def open(
        cls,
        sessions_dir: str | Path,
        bus: Any,
        *,
        scene: Any,
        urdf_path: Path,
        gate_config: Any,
        config: Any,
        keys: Any,
        field: Any = None,
        stone: str | None = None,
        argv: Sequence[str] = (),
        on_problem: Callable[[str, str], None] | None = None,
        clock_ns: Callable[[], int] = _clock.stamp_ns,
        writer_process: bool = False,
    ) -> LiveRecording:
        """A new session folder ``<UTC date-time>-shadow/`` under ``sessions_dir`` recording ``bus``
        (:class:`~twin.recording.writer.RecordingError` when it cannot be written)."""
        recorder = SessionRecorder.open_session(
            Path(sessions_dir),
            "shadow",
            scene_path=scene.path,
            urdf_path=urdf_path,
            field_id=field_id(field),
            extra_metadata=live_session_metadata(
                prefix=keys.prefix,
                stone=stone,
                config=config,
                gate_config=gate_config,
                haptics=field is not None,
                argv=tuple(argv),
            ),
            on_problem=on_problem,
            writer_process=writer_process,
        )
        recording_bus = RecordingBus(bus, recorder, clock_ns=clock_ns, decode_keys=default_decode_keys(keys))
        trials = LiveTrials(
            recorder, scene.stone_centers, stone=stone, haptics=field is not None, rate_hz=config.rate_hz
        )
        return cls(recorder, recording_bus, trials)

    @property
    def path(self) -> Path:
        return self.recorder.path

    def attach(self, loop: Any) -> None:
        """Record ``loop``'s ticks (a :class:`twin.live.TwinLoop` built on :attr:`bus`)."""
        self.recorder.record_loop(loop, self.trials)

    def close(self, timeout_s: float = 30.0) -> RecorderStats:
        """End the trial under way (after the last tick, on the writer thread), then close the file."""
        if not self.recorder.closed:
            self.recorder.on_writer(self.trials.finish)
        return self.recorder.close(timeout_s)
