"""Exports of a rehearsal's recording: the per-trial CSV logs.

The rehearsal records one session file (:mod:`twin.rehearsal`, module docstring); its per-trial
CSV logs are an export of that file, not a second logging path. :func:`export_csv` writes one
``<trial>.csv`` per trial (the trial names of the ``trial/begin`` channel) with the columns of
:data:`CSV_COLUMNS`, one row per ``rehearsal/sample`` record, in the format the rehearsal always
wrote: times to 0.1 ms, positions to the micrometre, forces to 0.1 mN, ``rcm_engaged`` 0 or 1
(``csv`` module's default dialect).

Fail closed: a file that is missing, not a recording, not a rehearsal's recording, or holds a
sample that is not what the rehearsal writes raises :class:`ExportError` with one sentence that
names the file, and nothing is written. A recording cut short (the rehearsal was killed) is
exported as far as it goes and :attr:`CsvExport.incomplete` names the trials it cut.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from twin.recording.writer import TOPIC_TRIAL_BEGIN, TOPIC_TRIAL_END
from twin.rehearsal import TOPIC_SAMPLE, TRIAL_NAME_RE

CSV_COLUMNS = (
    "t_s",
    "tip_x_m",
    "tip_y_m",
    "tip_z_m",
    "grip_x_m",
    "grip_y_m",
    "grip_z_m",
    "force_x_n",
    "force_y_n",
    "force_z_n",
    "rcm_engaged",
)


class ExportError(ValueError):
    """A recording that cannot be exported (missing, foreign, damaged); the message names the file."""


@dataclass(frozen=True)
class CsvExport:
    """What :func:`export_csv` wrote."""

    files: tuple[Path, ...]  # one per trial, in the order the trials were recorded
    rows: int  # sample rows over every file
    truncated: bool  # the recording ends without its summary (the writer did not close it)
    incomplete: tuple[str, ...]  # trials the recording cut short (no trial/end, or samples missing)


def csv_row(sample: Mapping[str, Any]) -> list[str]:
    """One CSV row of a ``rehearsal/sample`` record (columns :data:`CSV_COLUMNS`)."""
    return [
        f"{sample['t_s']:.4f}",
        *(f"{v:.6f}" for v in sample["tip_m"]),
        *(f"{v:.6f}" for v in sample["grip_m"]),
        *(f"{v:.4f}" for v in sample["force_n"]),
        str(int(sample["rcm_engaged"])),
    ]


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _sample_problem(sample: Any, trials: Mapping[str, Any]) -> str | None:
    """What is wrong with a ``rehearsal/sample`` record, or None."""
    if not isinstance(sample, dict):
        return f"is a {type(sample).__name__}, not a JSON object"
    if sample.get("trial") not in trials:
        return f"names trial {sample.get('trial')!r}, which no {TOPIC_TRIAL_BEGIN} record began"
    if not _is_number(sample.get("t_s")):
        return f"field t_s is {sample.get('t_s')!r}, not a finite number"
    for key in ("tip_m", "grip_m", "force_n"):
        v = sample.get(key)
        if not (isinstance(v, list) and len(v) == 3 and all(_is_number(x) for x in v)):
            return f"field {key} is {v!r}, not 3 finite numbers"
    if not isinstance(sample.get("rcm_engaged"), bool):
        return f"field rcm_engaged is {sample.get('rcm_engaged')!r}, not true or false"
    return None


def export_csv(recording_path: Path | str, out_dir: Path | str) -> CsvExport:
    """Write the per-trial CSV logs of the rehearsal recorded in ``recording_path`` into ``out_dir``.

    See the module docstring; :class:`ExportError` for a file that is not a rehearsal's recording."""
    from twin.recording.reader import RecordingFileError, open_recording

    path = Path(recording_path)
    try:
        recording = open_recording(path)
        mode = recording.info.get("mode")
        if mode != "rehearsal":
            raise ExportError(f"{path}: a {mode!r} session, not a rehearsal's recording (no per-trial logs to export)")
        trials: dict[str, Any] = {}
        for _, begin in recording.json(TOPIC_TRIAL_BEGIN):
            name = begin.get("trial") if isinstance(begin, dict) else None
            if not isinstance(name, str) or not TRIAL_NAME_RE.fullmatch(name):
                raise ExportError(f"{path}: a {TOPIC_TRIAL_BEGIN} record names the trial {name!r}, not a file name")
            if name in trials:
                raise ExportError(f"{path}: the trial {name!r} begins twice")
            trials[name] = begin
        if not trials:
            raise ExportError(f"{path}: the rehearsal's recording holds no trial (no {TOPIC_TRIAL_BEGIN} record)")
        rows: dict[str, list[list[str]]] = {name: [] for name in trials}
        for log_time_ns, sample in recording.json(TOPIC_SAMPLE):
            problem = _sample_problem(sample, trials)
            if problem is not None:
                raise ExportError(f"{path}: the {TOPIC_SAMPLE} record at log time {log_time_ns} ns {problem}")
            rows[sample["trial"]].append(csv_row(sample))
        ends = {end.get("trial"): end for _, end in recording.json(TOPIC_TRIAL_END) if isinstance(end, dict)}
        truncated = bool(recording.truncated)
    except RecordingFileError as exc:
        raise ExportError(str(exc)) from None
    incomplete = tuple(name for name in trials if name not in ends or ends[name].get("samples") != len(rows[name]))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, trial_rows in rows.items():
        buf = io.StringIO(newline="")
        writer = csv.writer(buf)
        writer.writerow(CSV_COLUMNS)
        writer.writerows(trial_rows)
        file = out / f"{name}.csv"
        file.write_text(buf.getvalue(), encoding="utf-8", newline="")
        files.append(file)
    return CsvExport(
        files=tuple(files), rows=sum(len(r) for r in rows.values()), truncated=truncated, incomplete=incomplete
    )
