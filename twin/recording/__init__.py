"""Session recordings: every live session (and rehearsal) kept as one MCAP file.

- :mod:`twin.recording.writer`: :class:`~twin.recording.writer.SessionRecorder` (thread-safe, never
  blocks its caller: a bounded queue and a writer thread; small chunks flushed about every second).
- :mod:`twin.recording.reader`: :func:`~twin.recording.reader.open_recording` (validates the file,
  recovers one whose summary was never written).
- :mod:`twin.recording.bus`: :class:`~twin.recording.bus.RecordingBus`, the bus seam the twin node records at.
- :mod:`twin.recording.replay`: the deterministic replay through a fresh twin loop and its comparison.
- :mod:`twin.recording.trials`: live trials (one engagement of the RCM) and the trials of a recording.
- :mod:`twin.recording.plots`: one PNG per trial.
- :mod:`twin.recording.foxglove`: Foxglove's well-known schemas (JSON) and the URDF's frames.
- :mod:`twin.recording.external`: ``pcnl-twin record``, a running system recorded from outside.
- :mod:`twin.recording.export`: a rehearsal recording's per-trial CSVs.

The channels and the replay contract are listed in ``docs/TEAM-NOTES.md`` ("Session recordings").
"""
