"""The replay timeline of the viewer: Timeline's state, and the widgets that drive it (on a real viser server)."""

from __future__ import annotations

import math

import pytest

from twin.viewer import TwinViewer
from twin.viewer.timeline import SPEEDS, Timeline, TimelineError


class Seeks:
    """A fake replay: records the seeks it is told about."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def __call__(self, t_s: float) -> None:
        self.times.append(t_s)


def test_a_persons_seek_reaches_the_replay_clamped_into_the_span():
    seeks = Seeks()
    tl = Timeline(10.0, 20.0, seeks)
    assert tl.t_s == 10.0 and not tl.playing and tl.speed == 1.0
    assert tl.user_seek(12.5) == 12.5
    assert tl.user_seek(99.0) == 20.0 and tl.user_seek(-5.0) == 10.0
    assert seeks.times == [12.5, 20.0, 10.0] and tl.seeks == 3


def test_the_replays_own_progress_never_calls_on_seek():
    seeks = Seeks()
    tl = Timeline(0.0, 5.0, seeks)
    assert tl.set_time(3.0) == 3.0 and tl.t_s == 3.0
    assert tl.set_time(7.0) == 5.0
    assert seeks.times == []


@pytest.mark.parametrize("span", [(5.0, 5.0), (6.0, 5.0), (0.0, math.inf), (math.nan, 1.0), ("0", 1.0)])
def test_an_empty_or_unusable_span_is_refused(span):
    with pytest.raises(TimelineError, match="t_start_s|span"):
        Timeline(span[0], span[1], Seeks())


def test_bad_speeds_and_nan_times_are_refused():
    tl = Timeline(0.0, 1.0, Seeks())
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(TimelineError, match="speed"):
            tl.speed = bad
    with pytest.raises(TimelineError, match="NaN"):
        tl.set_time(math.nan)
    with pytest.raises(TimelineError, match="callable"):
        Timeline(0.0, 1.0, None)  # type: ignore[arg-type]


@pytest.fixture
def viewer(default_scene):
    with TwinViewer(default_scene, title="replay") as v:
        yield v


def test_the_viewers_timeline_widgets_drive_playing_speed_and_seeks(viewer):
    seeks = Seeks()
    timeline = viewer.enable_timeline(0.0, 30.0, seeks)
    slider, play, speed = (viewer.panel.widget(n) for n in ("slider", "play", "speed"))
    assert slider.min == 0.0 and slider.max == 30.0 and not viewer.playing and viewer.speed == 1.0

    play.value = True  # what a click on the switch does on the server
    assert viewer.playing and timeline.playing
    speed.value = "2x"
    assert viewer.speed == 2.0
    assert speed.options == tuple(f"{s:g}x" for s in SPEEDS)

    viewer.panel.slider_moved(client_id=3, t_s=12.0)  # a browser moved the slider
    assert seeks.times == [12.0] and timeline.t_s == 12.0


def test_set_time_moves_the_slider_without_seeking(viewer):
    seeks = Seeks()
    viewer.enable_timeline(0.0, 30.0, seeks)
    viewer.set_time(7.5)
    assert viewer.panel.widget("slider").value == pytest.approx(7.5)
    viewer.set_time(99.0)
    assert viewer.panel.widget("slider").value == pytest.approx(30.0)
    assert seeks.times == []  # the slider's echo of the replay's own time is not a seek


def test_the_timeline_must_be_enabled_once_before_use(viewer):
    from twin.viewer import ViewerError

    with pytest.raises(ViewerError, match="enable_timeline"):
        _ = viewer.playing
    with pytest.raises(RuntimeError, match="enable_timeline"):
        viewer.set_time(1.0)
    viewer.enable_timeline(0.0, 1.0, Seeks())
    with pytest.raises(RuntimeError, match="already enabled"):
        viewer.enable_timeline(0.0, 1.0, Seeks())
