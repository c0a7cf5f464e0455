"""The trainer's report in a real browser: headless Chromium opens the trainee and cohort pages from
the file system and every figure renders (no broken image). Chromium is found and driven as in
:mod:`hil_tests.test_viewer_browser` (skipped, with the reason, when there is none).
Set ``$PCNL_REPORT_PNG`` to a folder to keep the screenshots."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from hil_tests.conftest import wait_until
from hil_tests.test_viewer_browser import CHROMIUM, Browser, needs_chromium

pytestmark = [pytest.mark.hil, needs_chromium]


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    from twin.assessment import TrialScore
    from twin.cli import main
    from twin.gate import SafetyGate
    from twin.recording.writer import SessionRecorder
    from twin.rehearsal import run_rehearsal
    from twin.scene import load_scene
    from twin.training.db import TrainingDB, TrialRecord
    from twin.world import TwinWorld

    d = tmp_path_factory.mktemp("report")
    scene = load_scene()
    with TwinWorld(scene) as world:
        with SessionRecorder.open_session(
            d, "rehearsal", scene_path=scene.path, urdf_path=world.urdf_path, field_id=None
        ) as recorder:
            result = run_rehearsal(
                scene, SafetyGate(scene), world, None, "stone_lower", haptics=False, rate_hz=250.0, recorder=recorder
            )
    (mcap,) = d.glob("*-rehearsal/session.mcap")
    db_path = d / "training.sqlite"
    rng = np.random.default_rng(3)
    with TrainingDB(db_path) as db:
        for g in ("1", "2", "3"):
            for t in range(2):
                for i in range(1, 4):
                    k = [float(rng.uniform(0.8, 2.0)) for _ in range(6)]
                    s = result.score
                    score = TrialScore(s.t_tot_s * k[0], s.path_length_m * k[1], s.mean_velocity_m_s * k[2],
                                       s.mean_acceleration_m_s2 * k[3], s.mean_deviation_m * k[4],
                                       s.targeting_accuracy_m * k[5], True)  # fmt: skip
                    db.add_trial(TrialRecord(f"g{g}-{t}", i, "default", "stone_lower", g != "1", score, str(mcap), g))
        db.add_trial(TrialRecord("T01", 1, "default", "stone_lower", False, result.score, str(mcap)))
    trainee, cohort = d / "trainee.html", d / "cohort.html"
    assert main(["report", "--db", str(db_path), "--trainee", "T01", "--out", str(trainee)]) == 0
    assert main(["report", "--db", str(db_path), "--cohort", "--out", str(cohort)]) == 0
    return {"trainee": trainee, "cohort": cohort}


IMAGES_JS = "JSON.stringify(Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.naturalHeight]))"


@pytest.mark.parametrize("which, headings", [("trainee", ["Learning curves", "tip path"]), ("cohort", ["Table 3"])])
def test_the_report_renders_in_chromium_with_no_broken_image(pages, which, headings):
    import json

    assert CHROMIUM is not None
    with Browser(CHROMIUM, width=1280, height=2000) as browser:
        browser.open(Path(pages[which]).resolve().as_uri())
        browser.wait_text(*headings, timeout_s=60.0)

        def loaded():
            if browser.evaluate("document.readyState") != "complete":
                return None
            state = json.loads(browser.evaluate(IMAGES_JS) or "[]")
            return state if state and all(c for c, _, _ in state) else None

        state = wait_until(loaded, 60.0, "the report's images loading", poll_s=0.2)
        assert len(state) == 2
        assert all(w > 100 and h > 100 for _, w, h in state), f"a broken image: {state}"
        shot = browser.settled_screenshot()
        # the figures are drawn: the page is not blank, and not only the white background
        assert shot.shape[0] > 0 and float((shot.sum(axis=2) < 600).mean()) > 0.01
        keep = os.environ.get("PCNL_REPORT_PNG")
        if keep:
            from PIL import Image

            Image.fromarray(shot.astype(np.uint8)).save(Path(keep) / f"report-{which}.png")
