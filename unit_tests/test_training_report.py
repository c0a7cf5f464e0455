"""The trainer's report: a self-contained HTML page per trainee and for the cohort; bad input is
named and writes nothing."""

from __future__ import annotations

import base64
import io
import re
from dataclasses import replace

import numpy as np
import pytest

from twin.assessment import TrialScore
from twin.cli import main
from twin.recording.writer import SessionRecorder
from twin.rehearsal import run_rehearsal
from twin.training.db import TrainingDB, TrialRecord
from twin.training.report import CRITERIA, last_two, table3_rows

IMG_RE = re.compile(r'<img [^>]*src="([^"]*)"')


@pytest.fixture(scope="module")
def recorded(default_scene, safety_gate, world, tmp_path_factory):
    sessions = tmp_path_factory.mktemp("sessions")
    with SessionRecorder.open_session(
        sessions, "rehearsal", scene_path=default_scene.path, urdf_path=world.urdf_path, field_id=None
    ) as recorder:
        result = run_rehearsal(
            default_scene, safety_gate, world, None, "stone_lower", haptics=False, rate_hz=250.0, recorder=recorder
        )
    assert recorder.close().error is None
    (path,) = sessions.glob("*-rehearsal/session.mcap")
    return path, result


def scaled(score: TrialScore, k: float) -> TrialScore:
    return TrialScore(*(getattr(score, a) * k for _, a, _ in CRITERIA), score.reached_goal)


@pytest.fixture
def database(recorded, tmp_path):
    """Trainee T01 (ordinary training, five trials, the last one the recorded trial) and a study
    of three groups of three trainees, five trials each (group 3 tested without haptics)."""
    path, result = recorded
    db_path = tmp_path / "training.sqlite"
    rng = np.random.default_rng(7)
    with TrainingDB(db_path) as db:
        for i in range(1, 6):
            s = result.score if i == 5 else scaled(result.score, 2.0 - 0.2 * i)
            db.add_trial(TrialRecord("T01", i, "default", "stone_lower", False, s, str(path)))
        for g in ("1", "2", "3"):
            for t in range(3):
                for i in range(1, 6):
                    haptics = g == "2" or (g == "3" and i <= 3)
                    s = scaled(result.score, float(rng.uniform(0.8, 2.5)))
                    db.add_trial(
                        TrialRecord(
                            f"g{g}-{t}",
                            i,
                            "default",
                            "stone_lower",
                            haptics,
                            s,
                            str(path),
                            group=g,
                            phase="test" if g == "3" and i > 3 else "train",
                        )
                    )
    return db_path


def images(page: str) -> list[bytes]:
    from PIL import Image

    out = []
    for src in IMG_RE.findall(page):
        assert src.startswith("data:image/png;base64,"), src[:40]
        data = base64.b64decode(src.split(",", 1)[1], validate=True)
        with Image.open(io.BytesIO(data)) as im:
            im.verify()
        out.append(data)
    return out


def self_contained(page: str) -> bool:
    return not re.search(r'(src|href)="(?!data:)', page) and "<script" not in page


def test_the_trainee_report_shows_learning_curves_the_latest_path_and_the_cohort(database, tmp_path, capsys):
    out = tmp_path / "T01.html"
    assert main(["report", "--db", str(database), "--trainee", "T01", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    page = out.read_text()
    assert page.startswith("<!DOCTYPE html>") and self_contained(page)
    assert len(images(page)) == 2  # the learning curves, the tip path against the experts
    for heading in ("Learning curves", "Trials", "tip path", "Compared with the cohort"):
        assert heading in page
    assert page.count("<tr>") >= 1 + 5 + 1 + len(CRITERIA)  # the trials' table and the cohort's


def test_the_cohort_report_has_the_box_plots_the_criteria_per_trial_and_table_3(database, tmp_path):
    out = tmp_path / "cohort.html"
    assert main(["report", "--db", str(database), "--cohort", "--out", str(out)]) == 0
    page = out.read_text()
    assert self_contained(page) and len(images(page)) == 2
    assert "Table 3" in page and "(paper 52.07 &plusmn; 28.09)" in page and "group 3" in page
    with TrainingDB(database, create=False) as db:
        groups = last_two(db.trials())
    # every trainee's last two trials, T01 grouped by its haptics (off)
    assert {g: len(rs) for g, rs in groups.items()} == {"1": 6, "2": 6, "3": 6, "no haptics": 2}
    assert all(r.trial_index in (4, 5) for rs in groups.values() for r in rs)
    v = np.array([r.score.path_length_m * 1e3 for r in groups["2"]])
    assert table3_rows(groups)[1][2].startswith(f"{v.mean():.2f} &plusmn; {v.std(ddof=1):.2f}")


def test_an_unknown_trainee_or_an_empty_database_is_named_and_nothing_is_written(database, tmp_path, capsys):
    out = tmp_path / "r.html"
    assert main(["report", "--db", str(database), "--trainee", "T99", "--out", str(out)]) == 2
    assert "no trainee 'T99'" in capsys.readouterr().err and not out.exists()
    empty = tmp_path / "empty.sqlite"
    TrainingDB(empty).close()
    for who in (["--trainee", "T01"], ["--cohort"]):
        assert main(["report", "--db", str(empty), *who, "--out", str(out)]) == 2
        assert "holds no trial yet" in capsys.readouterr().err and not out.exists()
    assert main(["report", "--db", str(tmp_path / "none.sqlite"), "--cohort", "--out", str(out)]) == 2
    assert "no such training database" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "none.sqlite").exists()


def test_a_latest_trial_whose_recording_is_gone_is_named_and_nothing_is_written(recorded, tmp_path, capsys):
    path, result = recorded
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(path.read_bytes())
    db_path = tmp_path / "t.sqlite"
    rec = TrialRecord("T02", 1, "default", "stone_lower", False, result.score, str(copy))
    with TrainingDB(db_path) as db:
        db.add_trial(rec)
        db.add_trial(replace(rec, trial_index=2))
    copy.unlink()
    out = tmp_path / "r.html"
    assert main(["report", "--db", str(db_path), "--trainee", "T02", "--out", str(out)]) == 2
    assert "its recording" in capsys.readouterr().err and not out.exists()


def test_the_reports_table_3_is_the_cohorts_in_the_papers_units():
    import pytest

    from twin.training import cohort, report

    assert [(a, label) for label, a, _ in report.CRITERIA] == [(a, label) for a, label, _ in cohort.CRITERIA]
    assert report.PAPER_TABLE3["1"]["path_length_m"] == pytest.approx((257.65, 64.92))
    assert report.PAPER_TABLE3["3"]["t_tot_s"] == (44.49, 16.83)
    assert set(report.PAPER_TABLE3) == {g.removeprefix("group") for g in cohort.PAPER_TABLE3}
