"""``pcnl-twin study``: the paper's protocol on a tiny simulated cohort writes the table, the plots, the
recordings and the database; bad arguments are refused with a sentence and nothing is run."""

from __future__ import annotations

import json

import pytest

from twin.cli import main

TINY_STUDY = ["study", "--groups", "2", "--trainees", "1", "--trials", "2", "--seed", "3"]


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    """The tiny study, run in this process (``--jobs 1``)."""
    out = tmp_path_factory.mktemp("study")
    code = main([*TINY_STUDY, "--jobs", "1", "--out", str(out)])
    return code, out


def test_the_study_command_writes_the_table_with_the_papers_values_beside(tiny_study):
    code, out = tiny_study
    assert code == 0
    text = (out / "table3.txt").read_text()
    assert "52.07 +- 28.09" in text and "32.98 +- 10.89" in text  # the paper's t_tot, groups 1 and 2
    assert "group3" not in text
    doc = json.loads((out / "table3.json").read_text())
    assert set(doc["table3"]) == {"group1", "group2"}
    assert len(doc["trials"]) == 2 * 1 * 2


def test_the_study_command_writes_the_figures(tiny_study):
    _, out = tiny_study
    for name in ("fig9.png", "fig10.png", "criteria_per_trial.png"):
        assert (out / name).read_bytes().startswith(b"\x89PNG"), name


def test_the_study_stores_every_trial_in_the_database_with_its_recording(tiny_study):
    from twin.recording.reader import open_recording
    from twin.training.db import TrainingDB

    _, out = tiny_study
    with TrainingDB(out / "study.sqlite", create=False) as db:
        trials = db.trials()
        assert len(trials) == 4
        assert {t.group for t in trials} == {"1", "2"}  # the paper's group numbers, as the report expects
        assert all(t.haptics for t in db.trials(group="2"))
        assert not any(t.haptics for t in db.trials(group="1"))
        assert [t.phase for t in db.trials(trainee_id="group1-t01")] == ["test", "test"]
    rec = open_recording(trials[0].recording)
    scores = [obj for _, obj in rec.json("study/score")]
    assert len(scores) == 1
    assert scores[0]["score"]["t_tot_s"] == pytest.approx(trials[0].score.t_tot_s)
    assert scores[0]["trainee_id"] == trials[0].trainee_id


def test_a_study_never_writes_into_a_previous_one(tiny_study, capsys):
    _, out = tiny_study
    assert main(["study", "--trainees", "1", "--trials", "1", "--groups", "1", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--groups", "4"], "--groups"),
        (["--groups", "0"], "--groups"),
        (["--trainees", "0"], "--trainees"),
        (["--trials", "0"], "--trials"),
        (["--jobs", "0"], "--jobs"),
        (["--seed", "-1"], "--seed"),
        (["--stone", "stone_nowhere"], "unknown stone"),
    ],
)
def test_the_study_command_refuses_bad_arguments(tmp_path, capsys, argv, match):
    assert main(["study", "--out", str(tmp_path / "s"), "--trainees", "1", "--trials", "1", *argv]) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "s" / "study.sqlite").exists()


def test_the_study_gives_the_same_trials_in_parallel_as_in_one_process(tiny_study, tmp_path):
    """The tiny study again with two worker processes: its one-process run is the tiny study itself (no
    second run in one process), and its two trainees (one per group, the second with haptics) give each
    worker a task."""

    def trials(out) -> list[dict]:
        doc = json.loads((out / "table3.json").read_text())
        return [{k: t[k] for k in ("trainee_id", "trial_index", "score")} for t in doc["trials"]]

    code, one_process = tiny_study
    assert code == 0
    assert main([*TINY_STUDY, "--jobs", "2", "--out", str(tmp_path / "jobs2")]) == 0
    assert trials(tmp_path / "jobs2") == trials(one_process)
