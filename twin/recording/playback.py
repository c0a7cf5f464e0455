"""Play a recording's tick reports into the viewer on a timeline: pause, scrub, speed.

``pcnl-twin replay FILE --view`` uses it after the replay: the viewer's slider, play switch and
speed choice (:meth:`twin.viewer.TwinViewer.enable_timeline`) drive :class:`Playback`, which shows
the recorded tick at the timeline's time. What is shown is what was recorded (the node's own tick
reports); the replay's comparison has already run by then.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from drivers.stop_signal import StopRequest
from twin.observe import GateReport, TickReport


class PlaybackError(ValueError):
    """The recording has nothing to play."""


def _vec(v: Any) -> tuple[float, ...] | None:
    return None if v is None else tuple(float(x) for x in v)


def tick_from_json(obj: dict[str, Any]) -> TickReport:
    """The :class:`TickReport` of one ``pcnl-twin/tick`` record (the inverse of ``writer.tick_json``)."""
    g = obj.get("gate")
    gate = (
        None
        if g is None
        else GateReport(
            ok=bool(g["ok"]),
            codes=tuple(str(c) for c in g["codes"]),
            text=str(g["text"]),
            min_clearance_m=float("inf") if g["min_clearance_m"] is None else float(g["min_clearance_m"]),
            surface_angle_deg=None if g["surface_angle_deg"] is None else float(g["surface_angle_deg"]),
        )
    )
    return TickReport(
        t_s=float(obj["t_s"]),
        now_ns=int(obj["now_ns"]),
        mode=str(obj["mode"]),
        stage=str(obj["stage"]),
        q_rad=_vec(obj.get("q_rad")),
        tip_m=_vec(obj.get("tip_m")),
        tip_target_m=_vec(obj.get("tip_target_m")),
        rcm_m=_vec(obj.get("rcm_m")),
        force_n=_vec(obj.get("force_n")) or (0.0, 0.0, 0.0),
        blocked_code=obj.get("blocked_code"),
        blocked_text=obj.get("blocked_text"),
        approved=bool(obj.get("approved", False)),
        gate=gate,
    )


def recorded_ticks(json_records: Iterable[tuple[int, dict[str, Any]]]) -> list[TickReport]:
    """The tick reports of ``Recording.json(TOPIC_TICK)``, in time order."""
    ticks = [tick_from_json(obj) for _, obj in json_records]
    ticks.sort(key=lambda r: r.t_s)
    return ticks


class Playback:
    """Shows ``ticks`` (in time order) on ``viewer`` at the time of its timeline.

    Every ``1 / rate_hz`` s, while the viewer's play switch is on, the time advances by the
    elapsed wall time times the viewer's speed; a person's seek jumps to the chosen time. The
    tick shown is the last one at or before the time."""

    def __init__(
        self,
        ticks: Sequence[TickReport],
        viewer: Any,
        *,
        rate_hz: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        if not ticks:
            raise PlaybackError("the recording has no tick reports (pcnl-twin/tick) to play")
        self.ticks = list(ticks)
        self._times = [r.t_s for r in self.ticks]
        self.viewer = viewer
        self.rate_hz = rate_hz
        self.clock = clock
        self._lock = threading.Lock()
        self.t_s = self._times[0]
        self.shown: TickReport | None = None
        viewer.enable_timeline(self._times[0], self._times[-1], self.seek)

    def seek(self, t_s: float) -> None:
        """Jump to ``t_s`` (the viewer's slider calls it on its own thread)."""
        with self._lock:
            self.t_s = min(max(float(t_s), self._times[0]), self._times[-1])

    def tick_at(self, t_s: float) -> TickReport:
        i = bisect.bisect_right(self._times, t_s) - 1
        return self.ticks[max(i, 0)]

    def step(self, dt_s: float) -> TickReport:
        """Advance by ``dt_s`` of wall time (if playing) and show the tick at the new time."""
        with self._lock:
            if self.viewer.playing:
                self.t_s = min(self.t_s + dt_s * float(self.viewer.speed), self._times[-1])
            t = self.t_s
        report = self.tick_at(t)
        if report is not self.shown:
            self.viewer.observe(report)
            self.shown = report
        self.viewer.set_time(t)
        return report

    def run(self, stop: threading.Event | StopRequest) -> None:
        """Play until ``stop`` is set."""
        last = self.clock()
        while not stop.wait(1.0 / self.rate_hz):
            now = self.clock()
            self.step(now - last)
            last = now
