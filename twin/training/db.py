"""The trainee database: every trial of every trainee, in one SQLite file (standard library ``sqlite3``).

A trainee is only the id the trainer enters (1-64 characters of ``[A-Za-z0-9_.-]``): the database
holds no name or other personal data. A trial is one attempt at the access, with its scene, stone,
haptics on or off, the cohort group and phase (for a study), the six criteria of
:mod:`twin.assessment` and the path of its MCAP session recording (which must exist when the trial is
added; it is stored as an absolute path so a report run from another folder finds it).

Schema (version :data:`SCHEMA_VERSION`, also in ``docs/training.md``)::

    schema_version(version INTEGER NOT NULL)               -- one row: the schema's version
    trainees(id TEXT PRIMARY KEY, created_utc TEXT NOT NULL)
    trials(
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        trainee_id TEXT NOT NULL REFERENCES trainees(id),
        trial_index INTEGER NOT NULL CHECK (trial_index >= 1),   -- 1-based, per trainee
        scene TEXT NOT NULL, stone TEXT NOT NULL,
        haptics INTEGER NOT NULL CHECK (haptics IN (0, 1)),
        grp TEXT,                                                -- cohort group, NULL for ordinary training
        phase TEXT NOT NULL CHECK (phase IN ('train', 'test')),
        started_utc TEXT NOT NULL,                               -- ISO 8601, '' when not known
        t_tot_s REAL, path_length_m REAL, mean_velocity_m_s REAL,
        mean_acceleration_m_s2 REAL, mean_deviation_m REAL, targeting_accuracy_m REAL,
        reached_goal INTEGER NOT NULL CHECK (reached_goal IN (0, 1)),
        recording TEXT NOT NULL,                                 -- absolute path of the trial's .mcap
        UNIQUE (trainee_id, trial_index))

Migrations: the ``schema_version`` table says which version a file has; opening it runs the steps
from that version up to :data:`SCHEMA_VERSION` in one transaction (:data:`MIGRATIONS`). Version 1
(:data:`SCHEMA_V1`, the first release) had no ``trainees`` table and no ``grp``/``phase`` columns:
step 1 -> 2 creates the trainees from the trials and adds the columns (``grp`` NULL, ``phase``
``'train'``). A file of a newer version than this code is refused, never rewritten.

Bad input raises a :class:`TrainingDBError` subclass with a sentence, and nothing is written:
:class:`InvalidTrialError` (a field out of its domain), :class:`MissingRecordingError`,
:class:`DuplicateTrialError`, :class:`UnknownTraineeError`, :class:`EmptyDatabaseError`,
:class:`DatabaseFileError` (missing, not SQLite, newer schema).
"""

from __future__ import annotations

import math
import os
import re
import sqlite3
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from pathlib import Path

from twin.assessment import TrialScore

SCHEMA_VERSION = 2
TRAINEE_ID_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")
GROUP_RE = re.compile(r"[A-Za-z0-9_.-]{1,32}")
PHASES = ("train", "test")
#: The criteria columns, in TrialScore's order (``reached_goal`` is stored as 0/1).
CRITERIA = tuple(f.name for f in fields(TrialScore) if f.name != "reached_goal")

#: The first release's schema (version 1), kept for its migration and the migration's test.
SCHEMA_V1 = """
CREATE TABLE schema_version (version INTEGER NOT NULL);
INSERT INTO schema_version (version) VALUES (1);
CREATE TABLE trials (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trainee_id TEXT NOT NULL,
    trial_index INTEGER NOT NULL CHECK (trial_index >= 1),
    scene TEXT NOT NULL,
    stone TEXT NOT NULL,
    haptics INTEGER NOT NULL CHECK (haptics IN (0, 1)),
    started_utc TEXT NOT NULL,
    t_tot_s REAL, path_length_m REAL, mean_velocity_m_s REAL,
    mean_acceleration_m_s2 REAL, mean_deviation_m REAL, targeting_accuracy_m REAL,
    reached_goal INTEGER NOT NULL CHECK (reached_goal IN (0, 1)),
    recording TEXT NOT NULL,
    UNIQUE (trainee_id, trial_index)
);
"""

_SCHEMA_V2 = """
CREATE TABLE schema_version (version INTEGER NOT NULL);
INSERT INTO schema_version (version) VALUES (2);
CREATE TABLE trainees (id TEXT PRIMARY KEY, created_utc TEXT NOT NULL);
CREATE TABLE trials (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trainee_id TEXT NOT NULL REFERENCES trainees(id),
    trial_index INTEGER NOT NULL CHECK (trial_index >= 1),
    scene TEXT NOT NULL,
    stone TEXT NOT NULL,
    haptics INTEGER NOT NULL CHECK (haptics IN (0, 1)),
    grp TEXT,
    phase TEXT NOT NULL CHECK (phase IN ('train', 'test')),
    started_utc TEXT NOT NULL,
    t_tot_s REAL, path_length_m REAL, mean_velocity_m_s REAL,
    mean_acceleration_m_s2 REAL, mean_deviation_m REAL, targeting_accuracy_m REAL,
    reached_goal INTEGER NOT NULL CHECK (reached_goal IN (0, 1)),
    recording TEXT NOT NULL,
    UNIQUE (trainee_id, trial_index)
);
"""


def _migrate_1_to_2(con: sqlite3.Connection) -> None:
    now = _now_utc()
    con.execute("CREATE TABLE trainees (id TEXT PRIMARY KEY, created_utc TEXT NOT NULL)")
    con.execute("INSERT INTO trainees (id, created_utc) SELECT DISTINCT trainee_id, ? FROM trials", (now,))
    con.execute("ALTER TABLE trials ADD COLUMN grp TEXT")
    con.execute("ALTER TABLE trials ADD COLUMN phase TEXT NOT NULL DEFAULT 'train' CHECK (phase IN ('train', 'test'))")


#: from-version -> the step that brings a file from it to the next version.
MIGRATIONS: dict[int, Callable[[sqlite3.Connection], None]] = {1: _migrate_1_to_2}


class TrainingDBError(ValueError):
    """The database refused an operation (the message says why); nothing was written."""


class DatabaseFileError(TrainingDBError):
    """The file is missing, not a pcnl-twin training database, or of a newer schema."""


class InvalidTrialError(TrainingDBError):
    """A trial record with a field out of its domain."""


class MissingRecordingError(TrainingDBError):
    """A trial whose MCAP recording does not exist."""


class DuplicateTrialError(TrainingDBError):
    """A trial index that the trainee already has."""


class UnknownTraineeError(TrainingDBError):
    """A trainee id the database has no trial of."""


class EmptyDatabaseError(TrainingDBError):
    """A database that holds no trial yet."""


@dataclass(frozen=True)
class TrialRecord:
    trainee_id: str  # the id the trainer enters; 1-64 chars of [A-Za-z0-9_.-]; no personal data
    trial_index: int  # 1-based, per trainee
    scene: str  # scene name
    stone: str  # stone name
    haptics: bool
    score: TrialScore  # the six criteria
    recording: str  # path of the trial's MCAP recording (must exist when added; stored absolute)
    group: str | None = None  # cohort group label, e.g. "1", "2", "3" (None for ordinary training)
    phase: str = "train"  # "train" or "test" (group 3 is trained with haptics then tested without)
    started_utc: str = ""  # ISO 8601


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def check_trainee_id(trainee_id: object) -> str:
    """``trainee_id`` if it is a valid id, else :class:`InvalidTrialError` saying what an id may be."""
    if not isinstance(trainee_id, str) or not TRAINEE_ID_RE.fullmatch(trainee_id):
        raise InvalidTrialError(
            f"trainee id {trainee_id!r} is not valid: use 1-64 characters of letters, digits, '_', '.', '-' "
            "(an id the trainer chooses, no names or other personal data)"
        )
    return trainee_id


def _validate(rec: TrialRecord) -> None:
    if not isinstance(rec, TrialRecord):
        raise InvalidTrialError(f"add_trial takes a TrialRecord, got {type(rec).__name__}")
    check_trainee_id(rec.trainee_id)
    where = f"trial {rec.trial_index!r} of trainee {rec.trainee_id!r}"
    if isinstance(rec.trial_index, bool) or not isinstance(rec.trial_index, int) or rec.trial_index < 1:
        raise InvalidTrialError(f"{where}: trial_index must be an integer >= 1 (1-based, per trainee)")
    for name in ("scene", "stone"):
        value = getattr(rec, name)
        if not isinstance(value, str) or not value.strip() or "\n" in value or len(value) > 128:
            raise InvalidTrialError(f"{where}: {name} must be a non-empty single-line name, got {value!r}")
    if not isinstance(rec.haptics, bool):
        raise InvalidTrialError(f"{where}: haptics must be True or False, got {rec.haptics!r}")
    if rec.group is not None and (not isinstance(rec.group, str) or not GROUP_RE.fullmatch(rec.group)):
        raise InvalidTrialError(f"{where}: group must be None or 1-32 characters of [A-Za-z0-9_.-], got {rec.group!r}")
    if rec.phase not in PHASES:
        raise InvalidTrialError(f"{where}: phase must be one of {PHASES}, got {rec.phase!r}")
    if not isinstance(rec.started_utc, str):
        raise InvalidTrialError(f"{where}: started_utc must be an ISO 8601 string or '', got {rec.started_utc!r}")
    if rec.started_utc:
        try:
            datetime.fromisoformat(rec.started_utc)
        except ValueError:
            raise InvalidTrialError(f"{where}: started_utc {rec.started_utc!r} is not an ISO 8601 time") from None
    if not isinstance(rec.score, TrialScore):
        raise InvalidTrialError(f"{where}: score must be a twin.assessment.TrialScore, got {type(rec.score).__name__}")
    for name in CRITERIA:
        v = getattr(rec.score, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InvalidTrialError(f"{where}: criterion {name} must be a finite number >= 0, got {v!r}")
    if not isinstance(rec.recording, (str, os.PathLike)) or not str(rec.recording):
        raise InvalidTrialError(f"{where}: recording must be the path of the trial's MCAP file")
    if not Path(rec.recording).is_file():
        raise MissingRecordingError(
            f"{where}: its recording {str(rec.recording)!r} does not exist; every trial links to its MCAP "
            "recording, so the trial was not added"
        )


_COLUMNS = (
    "trainee_id, trial_index, scene, stone, haptics, grp, phase, started_utc, "
    + ", ".join(CRITERIA)
    + ", reached_goal, recording"
)


def _row_to_record(row: tuple) -> TrialRecord:
    trainee, index, scene, stone, haptics, grp, phase, started = row[:8]
    values = row[8 : 8 + len(CRITERIA)]
    reached, recording = row[8 + len(CRITERIA) :]
    score = TrialScore(**{n: float(v) for n, v in zip(CRITERIA, values, strict=True)}, reached_goal=bool(reached))
    return TrialRecord(
        trainee_id=trainee,
        trial_index=int(index),
        scene=scene,
        stone=stone,
        haptics=bool(haptics),
        score=score,
        recording=recording,
        group=grp,
        phase=phase,
        started_utc=started,
    )


class TrainingDB:
    """One training database file (module docstring). A context manager; not shared between threads."""

    def __init__(self, path: str | os.PathLike, *, create: bool = True):
        self.path = Path(path)
        if not self.path.exists() and not create:
            raise DatabaseFileError(f"{self.path}: no such training database (run a session or a study to make one)")
        if self.path.is_dir():
            raise DatabaseFileError(f"{self.path}: is a folder, not a training database file")
        if not self.path.parent.is_dir():
            raise DatabaseFileError(f"{self.path}: its folder {self.path.parent} does not exist")
        try:
            self._con = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        except sqlite3.Error as exc:
            raise DatabaseFileError(f"{self.path}: cannot open it as an SQLite database ({exc})") from None
        try:
            self._con.execute("PRAGMA foreign_keys = ON")
            self.schema_version = self._prepare()
        except sqlite3.DatabaseError as exc:
            self._con.close()
            raise DatabaseFileError(f"{self.path}: not an SQLite training database ({exc})") from None
        except BaseException:
            self._con.close()
            raise

    def _prepare(self) -> int:
        con = self._con
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not tables:
            con.executescript("BEGIN;" + _SCHEMA_V2 + "COMMIT;")
            return SCHEMA_VERSION
        if "schema_version" not in tables or "trials" not in tables:
            raise DatabaseFileError(
                f"{self.path}: an SQLite file without the training tables (schema_version, trials): "
                "not a pcnl-twin training database"
            )
        rows = con.execute("SELECT version FROM schema_version").fetchall()
        if len(rows) != 1 or not isinstance(rows[0][0], int):
            raise DatabaseFileError(f"{self.path}: the schema_version table must hold one integer, has {rows!r}")
        version = rows[0][0]
        if version > SCHEMA_VERSION:
            raise DatabaseFileError(
                f"{self.path}: training database schema version {version} is newer than this pcnl-twin reads "
                f"({SCHEMA_VERSION}); upgrade pcnl-twin (the file was not changed)"
            )
        if version < 1 or any(v not in MIGRATIONS for v in range(version, SCHEMA_VERSION)):
            raise DatabaseFileError(f"{self.path}: no migration from schema version {version}")
        if version < SCHEMA_VERSION:
            con.execute("BEGIN IMMEDIATE")
            try:
                for v in range(version, SCHEMA_VERSION):
                    MIGRATIONS[v](con)
                con.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION,))
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise
        return SCHEMA_VERSION

    # ------------------------------------------------------------------ writing

    def add_trial(self, rec: TrialRecord) -> int:
        """Store one trial (its trainee too, if new); returns the trial's row id. Nothing is written
        when the record is refused (:class:`InvalidTrialError`, :class:`MissingRecordingError`,
        :class:`DuplicateTrialError`)."""
        return self.add_trials([rec])[0]

    def add_trials(self, recs: Sequence[TrialRecord]) -> list[int]:
        """Store several trials in one transaction (a study's, say): all of them, or none when one is
        refused (the errors of :meth:`add_trial`). Returns their row ids in order."""
        recs = list(recs)
        for rec in recs:
            _validate(rec)
        con = self._con
        ids: list[int] = []
        con.execute("BEGIN IMMEDIATE")
        try:
            for rec in recs:
                con.execute(
                    "INSERT OR IGNORE INTO trainees (id, created_utc) VALUES (?, ?)", (rec.trainee_id, _now_utc())
                )
                values = (
                    rec.trainee_id,
                    rec.trial_index,
                    rec.scene,
                    rec.stone,
                    int(rec.haptics),
                    rec.group,
                    rec.phase,
                    rec.started_utc,
                    *(float(getattr(rec.score, n)) for n in CRITERIA),
                    int(bool(rec.score.reached_goal)),
                    os.path.abspath(os.fspath(rec.recording)),
                )
                marks = ", ".join("?" * len(values))
                try:
                    cur = con.execute(f"INSERT INTO trials ({_COLUMNS}) VALUES ({marks})", values)
                except sqlite3.IntegrityError:
                    raise DuplicateTrialError(
                        f"trainee {rec.trainee_id!r} already has a trial {rec.trial_index}"
                        + ("" if len(recs) == 1 else " (no trial of this batch was added)")
                    ) from None
                ids.append(int(cur.lastrowid or 0))
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
        return ids

    # ------------------------------------------------------------------ reading

    def trainees(self) -> list[str]:
        """The trainee ids, sorted."""
        return [r[0] for r in self._con.execute("SELECT id FROM trainees ORDER BY id")]

    def groups(self) -> list[str]:
        """The cohort group labels that trials carry, sorted."""
        return [r[0] for r in self._con.execute("SELECT DISTINCT grp FROM trials WHERE grp IS NOT NULL ORDER BY grp")]

    def next_trial_index(self, trainee_id: str) -> int:
        """The index the trainee's next trial takes (1 for a new trainee)."""
        row = self._con.execute("SELECT MAX(trial_index) FROM trials WHERE trainee_id = ?", (trainee_id,)).fetchone()
        return int(row[0] or 0) + 1

    def trials(self, trainee_id: str | None = None, group: str | None = None) -> list[TrialRecord]:
        """The trials (of one trainee, of one group), ordered by trainee and trial index.

        A named trainee the database does not know raises :class:`UnknownTraineeError`
        (:class:`EmptyDatabaseError` when it holds no trial at all); an empty selection otherwise
        is an empty list."""
        where, params = [], []
        if trainee_id is not None:
            check_trainee_id(trainee_id)
            known = self._con.execute("SELECT 1 FROM trainees WHERE id = ?", (trainee_id,)).fetchone()
            if known is None:
                self.require_trials()
                ids = self.trainees()
                shown = ", ".join(ids[:10]) + (f" and {len(ids) - 10} more" if len(ids) > 10 else "")
                raise UnknownTraineeError(f"{self.path}: no trainee {trainee_id!r}; the trainees are {shown}")
            where.append("trainee_id = ?")
            params.append(trainee_id)
        if group is not None:
            where.append("grp = ?")
            params.append(group)
        sql = f"SELECT {_COLUMNS} FROM trials" + (" WHERE " + " AND ".join(where) if where else "")
        rows = self._con.execute(sql + " ORDER BY trainee_id, trial_index", params).fetchall()
        return [_row_to_record(r) for r in rows]

    def count(self) -> int:
        return int(self._con.execute("SELECT COUNT(*) FROM trials").fetchone()[0])

    def require_trials(self) -> None:
        """:class:`EmptyDatabaseError` if the database holds no trial."""
        if self.count() == 0:
            raise EmptyDatabaseError(
                f"{self.path}: the training database holds no trial yet (record a session or run a study first)"
            )

    def close(self) -> None:
        self._con.close()

    def __enter__(self) -> TrainingDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
