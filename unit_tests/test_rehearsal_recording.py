"""The rehearsal records its session as MCAP; its per-trial CSV logs are an export of the recording."""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from twin.recording.export import ExportError, export_csv
from twin.recording.reader import open_recording
from twin.recording.writer import TOPIC_TICK, SessionRecorder
from twin.rehearsal import SCHEMAS, TOPIC_SAMPLE, TOPIC_TRIAL_BEGIN, TOPIC_TRIAL_END, run_rehearsal

RATE_HZ = 250.0
FIELD_ID = "stone_lower=field-under-test.npz"


def reference_csv(r) -> str:
    """The per-trial log exactly as the rehearsal wrote it before it recorded (its old ``_write_log``)."""
    f = io.StringIO(newline="")
    w = csv.writer(f)
    w.writerow(["t_s", "tip_x_m", "tip_y_m", "tip_z_m", "grip_x_m", "grip_y_m", "grip_z_m",
                "force_x_n", "force_y_n", "force_z_n", "rcm_engaged"])  # fmt: skip
    for i in range(len(r.t_s)):
        w.writerow([f"{r.t_s[i]:.4f}", *(f"{v:.6f}" for v in r.tip_m[i]), *(f"{v:.6f}" for v in r.grip_m[i]),
                    *(f"{v:.4f}" for v in r.force_n[i]), int(r.phase_rcm[i])])  # fmt: skip
    return f.getvalue()


@pytest.fixture(scope="module")
def lower_field(default_scene):
    from haptics.defaults import default_field

    return default_field(default_scene, target="stone_lower")


@pytest.fixture(scope="module")
def recorded(default_scene, safety_gate, world, lower_field, tmp_path_factory):
    """Two trials (without and with haptics) recorded into one session, and their in-memory results."""
    sessions = tmp_path_factory.mktemp("sessions")
    results = []
    with SessionRecorder.open_session(
        sessions, "rehearsal", scene_path=default_scene.path, urdf_path=world.urdf_path, field_id=FIELD_ID
    ) as recorder:
        clock_s = 0.0
        for haptics in (False, True):
            r = run_rehearsal(
                default_scene,
                safety_gate,
                world,
                lower_field,
                "stone_lower",
                haptics=haptics,
                rate_hz=RATE_HZ,
                recorder=recorder,
                clock_start_s=clock_s,
            )
            clock_s += float(r.t_s[-1]) + 1.0
            results.append(r)
    stats = recorder.close()
    assert stats.lost == 0 and stats.error is None, stats
    (path,) = sessions.glob("*-rehearsal/session.mcap")
    return path, results


def test_the_recording_holds_every_sample_the_rehearsal_produced_bit_for_bit(recorded):
    path, results = recorded
    rec = open_recording(path)
    assert not rec.truncated
    samples = [s for _, s in rec.json(TOPIC_SAMPLE)]
    for r in results:
        mine = [s for s in samples if s["trial"] == r.trial]
        assert len(mine) == len(r.t_s) > 1000
        np.testing.assert_array_equal([s["t_s"] for s in mine], r.t_s)
        np.testing.assert_array_equal([s["tip_m"] for s in mine], r.tip_m)
        np.testing.assert_array_equal([s["grip_m"] for s in mine], r.grip_m)
        np.testing.assert_array_equal([s["force_n"] for s in mine], r.force_n)
        np.testing.assert_array_equal([s["rcm_engaged"] for s in mine], r.phase_rcm)
    assert {s["trial"] for s in samples} == {"stone_lower-nohaptics", "stone_lower-haptics"}


def test_the_csv_export_equals_the_logs_the_rehearsal_wrote(recorded, tmp_path):
    path, results = recorded
    done = export_csv(path, tmp_path)
    assert [f.name for f in done.files] == ["stone_lower-nohaptics.csv", "stone_lower-haptics.csv"]
    assert done.rows == sum(len(r.t_s) for r in results) and not done.incomplete and not done.truncated
    for r, file in zip(results, done.files, strict=True):
        assert file.read_bytes().decode() == reference_csv(r)


def test_the_trial_records_carry_the_six_criteria_and_the_gate_counters(recorded):
    path, results = recorded
    rec = open_recording(path)
    begins = [b for _, b in rec.json(TOPIC_TRIAL_BEGIN)]
    ends = [e for _, e in rec.json(TOPIC_TRIAL_END)]
    assert [(b["trial"], b["stone"], b["haptics"], b["source"]) for b in begins] == [
        (r.trial, "stone_lower", r.haptics, "rehearsal") for r in results
    ]
    for r, end in zip(results, ends, strict=True):
        assert end["trial"] == r.trial and end["samples"] == len(r.t_s)
        assert end["score"] == r.score.as_dict()
        assert (end["approved"], end["rejected"], end["held_ticks"]) == (r.approved, r.rejected, r.held_ticks)
        assert end["reject_codes"] == r.reject_codes and end["max_rcm_drift_m"] == r.max_rcm_drift_m
    # the second trial starts after the first on the session's clock
    assert begins[1]["t_s"] > ends[0]["t_s"]
    # every channel of the rehearsal carries its JSON schema
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    recorded_schemas = {
        ch.topic: json.loads(summary.schemas[ch.schema_id].data)
        for ch in summary.channels.values()
        if summary.schemas[ch.schema_id].encoding == "jsonschema"
    }
    for topic in (TOPIC_TRIAL_BEGIN, TOPIC_SAMPLE, TOPIC_TRIAL_END):
        assert recorded_schemas[topic] == SCHEMAS[topic]


def test_every_tick_is_recorded_as_a_tick_report_at_its_sample_s_log_time(recorded):
    path, results = recorded
    rec = open_recording(path)
    ticks = list(rec.json(TOPIC_TICK))
    samples = list(rec.json(TOPIC_SAMPLE))
    assert len(ticks) == len(samples) == sum(len(r.t_s) for r in results)
    assert [t for t, _ in ticks] == [t for t, _ in samples]
    assert all(np.diff([t for t, _ in ticks]) > 0), "the session's clock runs forward across trials"
    assert {tick["mode"] for _, tick in ticks} == {"rehearsal"}
    first = results[0]
    np.testing.assert_array_equal([tick["tip_m"] for _, tick in ticks[: len(first.t_s)]], first.tip_m)


def test_a_recording_cut_short_exports_what_it_holds_and_names_the_cut_trial(recorded, tmp_path):
    from mcap.reader import make_reader

    path, results = recorded
    # cut the file in the middle of a chunk after the one that holds the middle of the second trial
    middle_ns = round((results[0].t_s[-1] + 1.0 + results[1].t_s[len(results[1].t_s) // 2]) * 1e9)
    with path.open("rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    i = next(i for i, c in enumerate(chunks) if c.message_start_time <= middle_ns <= c.message_end_time)
    after = chunks[i + 1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: after.chunk_start_offset + after.chunk_length // 2])
    done = export_csv(cut, tmp_path / "csv")
    assert done.truncated and done.incomplete == ("stone_lower-haptics",)
    first, second = (f.read_bytes().decode() for f in done.files)
    assert first == reference_csv(results[0])
    reference = reference_csv(results[1])
    assert 1 < second.count("\n") < reference.count("\n") and reference.startswith(second)


def test_the_gate_s_interventions_and_the_events_are_recorded_as_they_happen(
    default_scene, safety_gate, world, tmp_path
):
    from collections import Counter

    from twin.rehearsal import TOPIC_EVENT, TOPIC_GATE

    artery = default_scene.nogo["renal_artery"].mesh.centroid
    with SessionRecorder(tmp_path / "s.mcap", "rehearsal") as recorder:
        r = run_rehearsal(
            default_scene, safety_gate, world, None, "stone_lower", haptics=False, rate_hz=RATE_HZ,
            aim_m=artery, max_time_s=40.0, recorder=recorder, trial="toward-the-artery",
        )  # fmt: skip
    assert r.rejected > 0, "the gate never had to step in: the test does not exercise it"
    rec = open_recording(tmp_path / "s.mcap")
    gate = [g for _, g in rec.json(TOPIC_GATE)]
    rejected = [g for g in gate if g["codes"]]
    assert len(rejected) == r.rejected and all(g["outcome"] in ("limited", "held", "hold_unsafe") for g in gate)
    assert Counter(c for g in rejected for c in g["codes"]) == Counter(r.reject_codes)
    assert sum(g["outcome"] in ("held", "hold_unsafe") for g in gate) == r.held_ticks
    assert all(g["trial"] == "toward-the-artery" and g["text"] for g in gate)
    events = [(e["t_s"], e["event"]) for _, e in rec.json(TOPIC_EVENT)]
    assert [f"{t:.3f}s {e}" for t, e in events] == list(r.events) and any("ENGAGED" in e for _, e in events)
    assert [e for _, e in rec.json(TOPIC_TRIAL_END)][0]["rejected"] == r.rejected


def test_tick_observers_see_every_tick_and_cannot_stop_or_change_the_trial(default_scene, safety_gate, world):
    seen = []

    def broken(report):
        raise RuntimeError("a viewer that crashed")

    kw = dict(haptics=False, rate_hz=RATE_HZ, max_time_s=2.0)
    plain = run_rehearsal(default_scene, safety_gate, world, None, "stone_lower", **kw)
    r = run_rehearsal(
        default_scene, safety_gate, world, None, "stone_lower", observers=(broken, seen.append), clock_start_s=5.0, **kw
    )
    assert len(seen) == len(r.t_s) and r.observer_errors == len(r.t_s)
    assert "a viewer that crashed" in r.observer_error
    np.testing.assert_array_equal(r.tip_m, plain.tip_m)
    assert {s.mode for s in seen} == {"rehearsal"} and {s.stage for s in seen} <= {"VERTICAL", "ENGAGED"}
    np.testing.assert_allclose([s.t_s for s in seen], 5.0 + r.t_s, rtol=0, atol=1e-9)
    assert [s.now_ns for s in seen] == [round((5.0 + t) * 1e9) for t in r.t_s]
    np.testing.assert_array_equal([s.tip_m for s in seen], r.tip_m)
    np.testing.assert_array_equal([s.tip_target_m for s in seen], r.grip_m)
    assert all(s.gate is not None and s.gate.ok and s.approved for s in seen)


def _run_cli(*argv: str) -> int:
    from twin.cli import main

    return main(list(argv))


def test_rehearse_records_by_default_and_prints_how_to_view_replay_and_export_it(
    tmp_path, capsys, monkeypatch, default_scene, lower_field
):
    import assets

    monkeypatch.chdir(tmp_path)
    assert _run_cli("rehearse", "--stone", "stone_lower", "--mode", "haptics", "--rate-hz", "250") == 0
    out = capsys.readouterr().out
    (session,) = (tmp_path / "sessions").iterdir()
    assert re.fullmatch(r"\d{8}T\d{6}Z-rehearsal", session.name)
    recording = session / "session.mcap"
    shown = Path("sessions") / session.name / "session.mcap"
    for command in (f"replay {shown} --view", f"replay {shown}\n", f"export {shown} --csv"):
        assert f"pcnl-twin {command}" in out
    assert sorted(p.name for p in (tmp_path / "out" / "rehearsal").iterdir()) == ["rehearsal.png", "summary.json"]

    rec = open_recording(recording)
    info = rec.info
    assert info["mode"] == "rehearsal" and info["software_version"]
    assert info["field_id"] == f"stone_lower={Path(lower_field.cache_path).name}"  # the field that guided the trial
    assert rec.attachments[info["scene_file"]] == Path(default_scene.path).read_bytes()
    assert rec.attachments[info["urdf_file"]] == assets.path("meca500/meca500.urdf").read_bytes()
    assert rec.session["stones"] == "stone_lower" and rec.session["trials"] == "haptics"

    assert _run_cli("export", str(recording), "--csv", str(tmp_path / "csv")) == 0
    assert "wrote 1 CSV log(s)" in capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "rehearsal" / "summary.json").read_text())
    log = (tmp_path / "csv" / "stone_lower-haptics.csv").read_text().splitlines()
    assert log[0].startswith("t_s,tip_x_m") and len(log) > 1000
    assert summary[0]["t_tot_s"] <= float(log[-1].split(",")[0])


def test_rehearse_no_record_says_so_and_writes_no_recording_and_no_logs(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = ["rehearse", "--stone", "stone_lower", "--mode", "none", "--rate-hz", "250", "--no-record"]
    assert _run_cli(*argv, "--sessions-dir", str(tmp_path / "elsewhere"), "--out", "o") == 0
    assert "not recorded (--no-record)" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["o", "rehearsal.png", "summary.json"]


def test_rehearse_refuses_a_sessions_folder_it_cannot_write(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    argv = ["rehearse", "--stone", "stone_lower", "--mode", "none", "--sessions-dir", str(blocker / "sessions")]
    assert _run_cli(*argv, "--out", str(tmp_path / "out")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(blocker / "sessions") in err


def _write_recording(path: Path, mode: str, records: list[tuple[str, dict]]) -> Path:
    with SessionRecorder(path, mode) as recorder:
        for i, (topic, obj) in enumerate(records):
            recorder.record_json(topic, obj, 1_000_000 * (i + 1))
    return path


GOOD_BEGIN = {"trial": "t1", "source": "rehearsal", "t_s": 0.0, "stone": "s", "haptics": False}
GOOD_SAMPLE = {"trial": "t1", "t_s": 0.004, "tip_m": [0.1, 0.2, 0.3], "grip_m": [0.1, 0.2, 0.3],
               "force_n": [0.0, 0.0, 0.0], "rcm_engaged": False}  # fmt: skip


def test_export_writes_a_well_formed_recording(tmp_path):
    f = _write_recording(
        tmp_path / "ok.mcap", "rehearsal", [(TOPIC_TRIAL_BEGIN, GOOD_BEGIN), (TOPIC_SAMPLE, GOOD_SAMPLE)]
    )
    done = export_csv(f, tmp_path / "csv")
    text = (tmp_path / "csv" / "t1.csv").read_text()
    assert text.splitlines()[1] == "0.0040,0.100000,0.200000,0.300000,0.100000,0.200000,0.300000,0.0000,0.0000,0.0000,0"
    assert done.incomplete == ("t1",)  # no trial/end: the recording stops inside the trial


@pytest.mark.parametrize(
    "name, make, match",
    [
        ("missing.mcap", None, "no such file"),
        ("foreign.mcap", lambda p: p.write_bytes(b"PK\x03\x04 a zip, not a recording" * 10), "not an MCAP file"),
        ("empty.mcap", lambda p: p.write_bytes(b""), "empty"),
        ("live.mcap", lambda p: _write_recording(p, "shadow", [(TOPIC_TRIAL_BEGIN, GOOD_BEGIN)]), "'shadow' session"),
        ("no-trial.mcap", lambda p: _write_recording(p, "rehearsal", []), "no trial"),
        (
            "escape.mcap",
            lambda p: _write_recording(p, "rehearsal", [(TOPIC_TRIAL_BEGIN, {**GOOD_BEGIN, "trial": "../../x"})]),
            "not a file name",
        ),
        (
            "twice.mcap",
            lambda p: _write_recording(p, "rehearsal", [(TOPIC_TRIAL_BEGIN, GOOD_BEGIN)] * 2),
            "begins twice",
        ),
        (
            "bad-tip.mcap",
            lambda p: _write_recording(
                p, "rehearsal", [(TOPIC_TRIAL_BEGIN, GOOD_BEGIN), (TOPIC_SAMPLE, {**GOOD_SAMPLE, "tip_m": [0.1, 0.2]})]
            ),
            "field tip_m",
        ),
        (
            "bad-flag.mcap",
            lambda p: _write_recording(
                p, "rehearsal", [(TOPIC_TRIAL_BEGIN, GOOD_BEGIN), (TOPIC_SAMPLE, {**GOOD_SAMPLE, "rcm_engaged": 1})]
            ),
            "field rcm_engaged",
        ),
        (
            "stranger.mcap",
            lambda p: _write_recording(
                p, "rehearsal", [(TOPIC_TRIAL_BEGIN, GOOD_BEGIN), (TOPIC_SAMPLE, {**GOOD_SAMPLE, "trial": "t2"})]
            ),
            "which no trial/begin",
        ),
    ],
)
def test_export_refuses_what_is_not_a_rehearsal_s_recording_in_one_line_naming_the_file(
    tmp_path, capsys, name, make, match
):
    f = tmp_path / name
    if make is not None:
        make(f)
    with pytest.raises(ExportError, match=match):
        export_csv(f, tmp_path / "csv")
    assert _run_cli("export", str(f), "--csv", str(tmp_path / "csv")) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(f) in err and match in err
    assert not (tmp_path / "csv").exists(), "nothing is written from a file that is refused"


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(haptics=True), "needs a baked field"),
        (dict(haptics=False, trial="../up"), "names a file"),
        (dict(haptics=False, clock_start_s=float("nan")), "clock_start_s"),
    ],
)
def test_a_trial_that_cannot_be_run_or_recorded_as_asked_is_refused(default_scene, safety_gate, world, kw, match):
    with pytest.raises(ValueError, match=match):
        run_rehearsal(default_scene, safety_gate, world, None, "stone_lower", **kw)
