"""The trainee database: trials round-trip, an older schema migrates, bad input writes nothing."""

from __future__ import annotations

import sqlite3
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.assessment import TrialScore
from twin.training.db import (
    SCHEMA_V1,
    SCHEMA_VERSION,
    DatabaseFileError,
    DuplicateTrialError,
    EmptyDatabaseError,
    InvalidTrialError,
    MissingRecordingError,
    TrainingDB,
    TrialRecord,
    UnknownTraineeError,
)


def score(k: float = 1.0, reached: bool = True) -> TrialScore:
    return TrialScore(50.0 * k, 0.25 * k, 0.005 * k, 0.02 * k, 0.0015 * k, 0.001 * k, reached)


@pytest.fixture
def recording(tmp_path):
    path = tmp_path / "session.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    return str(path)


def trial(recording: str, trainee: str = "T01", index: int = 1, **kw) -> TrialRecord:
    base = TrialRecord(trainee, index, "default", "stone_lower", False, score(index), recording)
    return replace(base, **kw)


def test_trials_round_trip_with_every_field(tmp_path, recording):
    path = tmp_path / "training.sqlite"
    recs = [
        trial(recording, "T01", 1, started_utc="2026-12-16T10:00:00+00:00"),
        trial(recording, "T01", 2, haptics=True, score=score(0.5, reached=False)),
        trial(recording, "g3-007", 1, group="3", phase="test", stone="stone_upper"),
    ]
    with TrainingDB(path) as db:
        ids = [db.add_trial(r) for r in recs]
        assert len(set(ids)) == 3
    with TrainingDB(path, create=False) as db:
        assert db.trials() == sorted(recs, key=lambda r: (r.trainee_id, r.trial_index))
        assert db.trials("T01") == recs[:2]
        assert db.trials(group="3") == recs[2:]
        assert db.trainees() == ["T01", "g3-007"]
        assert db.groups() == ["3"]
        assert db.next_trial_index("T01") == 3 and db.next_trial_index("new") == 1


_finite = st.floats(min_value=0.0, max_value=1e6, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(
    values=st.tuples(_finite, _finite, _finite, _finite, _finite, _finite),
    reached=st.booleans(),
    haptics=st.booleans(),
    index=st.integers(min_value=1, max_value=10**6),
    trainee=st.from_regex(r"[A-Za-z0-9_.-]{1,64}", fullmatch=True),
)
def test_any_valid_trial_comes_back_bit_for_bit(tmp_path_factory, values, reached, haptics, index, trainee):
    d = tmp_path_factory.mktemp("db")
    rec_file = d / "r.mcap"
    rec_file.write_bytes(b"x")
    rec = TrialRecord(trainee, index, "scene", "stone", haptics, TrialScore(*values, reached), str(rec_file))
    with TrainingDB(d / "t.sqlite") as db:
        db.add_trial(rec)
        assert db.trials(trainee) == [rec]


def test_a_version_1_database_is_migrated_and_keeps_its_trials(tmp_path, recording):
    path = tmp_path / "old.sqlite"
    con = sqlite3.connect(path)
    con.executescript(SCHEMA_V1)
    con.execute(
        "INSERT INTO trials (trainee_id, trial_index, scene, stone, haptics, started_utc, t_tot_s, path_length_m, "
        "mean_velocity_m_s, mean_acceleration_m_s2, mean_deviation_m, targeting_accuracy_m, reached_goal, recording) "
        "VALUES ('A1', 1, 'default', 'stone_lower', 1, '2026-01-01T00:00:00+00:00', 40, 0.2, 0.005, 0.02, 0.0014, "
        "0.0009, 1, ?)",
        (recording,),
    )
    con.commit()
    con.close()
    with TrainingDB(path) as db:
        assert db.schema_version == SCHEMA_VERSION == 2
        (old,) = db.trials("A1")
        assert (old.group, old.phase, old.haptics, old.score.t_tot_s) == (None, "train", True, 40.0)
        assert db.trainees() == ["A1"]
        db.add_trial(trial(recording, "A1", 2, group="1"))
        assert [r.trial_index for r in db.trials("A1")] == [1, 2]
    con = sqlite3.connect(path)
    assert con.execute("SELECT version FROM schema_version").fetchall() == [(2,)]
    con.close()


def test_a_newer_schema_is_refused_and_left_unchanged(tmp_path):
    path = tmp_path / "new.sqlite"
    con = sqlite3.connect(path)
    con.executescript("CREATE TABLE schema_version (version INTEGER); INSERT INTO schema_version VALUES (99);"
                      "CREATE TABLE trials (id INTEGER);")  # fmt: skip
    con.close()
    before = path.read_bytes()
    with pytest.raises(DatabaseFileError, match="version 99 is newer"):
        TrainingDB(path)
    assert path.read_bytes() == before


def test_a_file_that_is_not_a_database_is_named(tmp_path):
    path = tmp_path / "notes.sqlite"
    path.write_text("just some notes, not a database\n" * 100)
    with pytest.raises(DatabaseFileError, match="not an SQLite training database"):
        TrainingDB(path)
    with pytest.raises(DatabaseFileError, match="no such training database"):
        TrainingDB(tmp_path / "missing.sqlite", create=False)
    assert not (tmp_path / "missing.sqlite").exists()


def test_a_trial_whose_recording_is_missing_is_refused_and_nothing_is_written(tmp_path, recording):
    with TrainingDB(tmp_path / "t.sqlite") as db:
        with pytest.raises(MissingRecordingError, match="does not exist"):
            db.add_trial(trial(str(tmp_path / "gone.mcap"), "T9"))
        assert db.trials() == [] and db.trainees() == []


def test_an_unknown_trainee_and_an_empty_database_have_their_own_errors(tmp_path, recording):
    with TrainingDB(tmp_path / "t.sqlite") as db:
        with pytest.raises(EmptyDatabaseError, match="holds no trial yet"):
            db.trials("T01")
        with pytest.raises(EmptyDatabaseError):
            db.require_trials()
        db.add_trial(trial(recording, "T01"))
        with pytest.raises(UnknownTraineeError, match="no trainee 'T02'; the trainees are T01"):
            db.trials("T02")


@pytest.mark.parametrize(
    "change, words",
    [
        ({"trainee_id": "Jane Doe"}, "trainee id 'Jane Doe' is not valid"),
        ({"trainee_id": "x" * 65}, "is not valid"),
        ({"trial_index": 0}, "trial_index must be an integer >= 1"),
        ({"phase": "exam"}, "phase must be one of"),
        ({"group": "a b"}, "group must be None"),
        ({"haptics": 1}, "haptics must be True or False"),
        ({"stone": ""}, "stone must be a non-empty"),
        ({"started_utc": "yesterday"}, "not an ISO 8601 time"),
        ({"score": TrialScore(float("nan"), 0, 0, 0, 0, 0, False)}, "criterion t_tot_s must be a finite"),
    ],
)
def test_a_bad_field_is_refused_with_a_sentence_and_nothing_is_written(tmp_path, recording, change, words):
    with TrainingDB(tmp_path / "t.sqlite") as db:
        with pytest.raises(InvalidTrialError, match=words):
            db.add_trial(trial(recording, **change))
        assert db.count() == 0 and db.trainees() == []


def test_a_duplicate_trial_index_is_refused_and_the_first_is_kept(tmp_path, recording):
    with TrainingDB(tmp_path / "t.sqlite") as db:
        db.add_trial(trial(recording, "T01", 1))
        with pytest.raises(DuplicateTrialError, match="already has a trial 1"):
            db.add_trial(trial(recording, "T01", 1, haptics=True))
        assert db.trials("T01") == [trial(recording, "T01", 1)]
        assert db.next_trial_index("T01") == 2


def test_a_batch_of_trials_is_written_whole_or_not_at_all(tmp_path, recording):
    with TrainingDB(tmp_path / "t.sqlite") as db:
        batch = [trial(recording, "S1", i) for i in (1, 2, 3)]
        assert len(db.add_trials(batch)) == 3
        with pytest.raises(DuplicateTrialError, match="no trial of this batch was added"):
            db.add_trials([trial(recording, "S2", 1), trial(recording, "S1", 2)])
        with pytest.raises(MissingRecordingError):
            db.add_trials([trial(recording, "S3", 1), trial(str(tmp_path / "gone.mcap"), "S3", 2)])
        assert db.trials() == batch and db.trainees() == ["S1"]
