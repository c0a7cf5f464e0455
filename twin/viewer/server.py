"""``TwinViewer``: the twin, live in a browser, served by viser on 127.0.0.1.

::

    with TwinViewer(scene, port=0, title="rehearsal") as viewer:   # port 0: a free one
        print(viewer.url)                                           # http://127.0.0.1:PORT
        loop.add_tick_observer(viewer.observe)                      # or run_rehearsal(..., observers=[viewer.observe])

**Never slows the loop.** :meth:`TwinViewer.observe` is a tick observer (:mod:`twin.observe`): on
the loop's thread it only stores the newest report (and the newest rejected one) in a slot and
returns; no lock, no I/O. The viewer's own render thread wakes at ``rate_hz`` (30 Hz by default,
about what a browser follows), takes the newest report if there is a new one, and sends it to
the browsers (robot joints, trail, marks, panel texts). Reports that arrive between two frames
are dropped, never queued; no frame is sent when nothing new arrived. The slowest part of a
frame (serialising and sending) runs on viser's threads, not the loop's.

**Every browser sees the current scene.** viser keeps the newest state of every scene node and
widget and sends it to a browser when it connects, so one that disconnects and comes back (or
a second one) gets the scene as it is now, trail included.

**Read-only.** The viewer holds no encoder and no key for publishing; its widgets move only the
browser's camera, what is drawn, and (replay only) the replay's clock. viser's "share" tunnel
(a public URL through viser's server) is switched off: the viewer is served on loopback only.

**Replay.** :meth:`TwinViewer.enable_timeline` adds a slider, a play switch and a speed
choice (:mod:`twin.viewer.timeline`) for a replay that drives :meth:`observe` from a file.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from drivers.throttle import Throttle
from twin.observe import TickReport
from twin.viewer.scene_view import CAMERA_PRESETS, CameraPose, SceneView
from twin.viewer.timeline import Timeline

if TYPE_CHECKING:
    from twin.assessment import TrialScore
    from twin.scene import Scene

log = logging.getLogger("pcnl.twin.viewer")

HOST = "127.0.0.1"
DEFAULT_RATE_HZ = 30.0
#: the tips kept of one live trial (ten minutes at 500 Hz); a longer one is scored on its last part
MAX_TRIAL_SAMPLES = 300_000


class ViewerError(RuntimeError):
    """The viewer cannot be served (the message says why and what to do)."""


@dataclass(frozen=True)
class ViewerStats:
    """What the viewer did: reports seen on the loop's thread, frames sent, reports dropped between frames."""

    reports_seen: int
    frames_sent: int
    reports_dropped: int
    render_errors: int
    clients: int


def _quiet() -> contextlib.AbstractContextManager[Any]:
    """viser prints a banner and a "server stopped" line on stdout: the viewer prints its own URL."""
    return contextlib.redirect_stdout(io.StringIO())


class TwinViewer:
    """A viser server showing ``scene`` and the newest :class:`~twin.observe.TickReport` (module docstring).

    ``port`` 0 or None picks a free port; a port that is taken is an error (viser would silently
    use the next one). ``stone`` chooses the demonstrations drawn (None: all of them)."""

    def __init__(
        self,
        scene: Scene,
        *,
        port: int | None = 0,
        title: str = "PCNL twin",
        stone: str | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
    ):
        if port is not None and not (isinstance(port, int) and 0 <= port <= 65535):
            raise ViewerError(f"the viewer's port must be an integer in [0, 65535] (0: a free one), got {port!r}")
        if not (isinstance(rate_hz, (int, float)) and 0.5 <= rate_hz <= 120.0):
            raise ViewerError(f"the viewer's rate_hz must be in [0.5, 120], got {rate_hz!r}")
        if stone is not None and stone not in scene.stone_centers:
            raise ViewerError(f"stone {stone!r} is not a stone of the scene; it has {sorted(scene.stone_centers)}")
        try:
            import viser
        except ImportError as exc:
            raise ViewerError(f"the viewer needs viser ({exc}): pip install 'viser[urdf]'") from exc
        requested = 0 if port is None else port
        ws_log = logging.getLogger("websockets")
        if ws_log.level == logging.NOTSET:  # its per-connection INFO lines would flood a node's log
            ws_log.setLevel(logging.WARNING)
        with _quiet():
            self._server = viser.ViserServer(host=HOST, port=requested, label=title, verbose=False)
        self._closed = False
        if requested and self._server.get_port() != requested:
            got = self._server.get_port()
            self._stop_server()
            raise ViewerError(
                f"port {requested} on {HOST} is in use (it would have been {got}): "
                "choose another port, or 0 for a free one"
            )
        try:
            self._server.request_share_url = self._refuse_share_url  # type: ignore[method-assign]
            self._server.gui.configure_theme(show_share_button=False, control_width="large")
            self._server.scene.set_up_direction("+z")
            self.scene = scene
            self.rate_hz = float(rate_hz)
            self._lock = threading.RLock()  # the render thread and the API calls; never taken by observe()
            self.view = SceneView(self._server, scene)
            from twin.viewer.panel import Panel

            self.panel = Panel(
                self._server,
                title,
                on_camera=self._camera_clicked,
                on_layer=self.set_visible,
                on_clear_trail=self.clear_trail,
            )
            self.view.set_demonstrations(stone)
            self.set_camera("overview")
        except Exception:
            self._stop_server()
            raise
        self._latest: TickReport | None = None  # the slot observe() writes
        self._trial_samples: deque[tuple[float, tuple[float, ...]]] = deque(maxlen=MAX_TRIAL_SAMPLES)
        self._finished_trials: deque[deque[tuple[float, tuple[float, ...]]]] = deque(maxlen=4)
        self._live_trials = 0
        self._stone = stone
        self._latest_rejection: TickReport | None = None
        self._seen = 0
        self._pushed: TickReport | None = None
        self._last_t_s: float | None = None
        self._frames = 0
        self.wakeups = 0  # render periods elapsed (a frame is sent only in those with a new report)
        self._render_errors = 0
        self._error_throttle = Throttle(5.0)
        self._frame_cv = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="twin-viewer-render", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the loop's side

    def observe(self, report: TickReport) -> None:
        """A tick observer: keep the newest report (and the newest rejected one). Returns at once.

        In shadow mode it also keeps the tip of every engaged tick: a live trial is one engagement
        of the rcm (as :mod:`twin.recording.trials` defines it), scored on the render thread when
        it ends. A rehearsal's trials are given by :meth:`start_trial` / :meth:`end_trial`."""
        self._latest = report
        if report.gate is not None and not report.gate.ok:
            self._latest_rejection = report
        if report.mode == "shadow":
            if report.rcm_m is not None and report.tip_m is not None:
                self._trial_samples.append((report.t_s, report.tip_m))
            elif self._trial_samples:
                self._finished_trials.append(self._trial_samples)
                self._trial_samples = deque(maxlen=MAX_TRIAL_SAMPLES)
        self._seen += 1

    # ------------------------------------------------------------------ the API

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self._server.get_port()}"

    @property
    def port(self) -> int:
        return int(self._server.get_port())

    @property
    def closed(self) -> bool:
        return self._closed

    def stats(self) -> ViewerStats:
        frames = self._frames
        return ViewerStats(
            self._seen, frames, max(0, self._seen - frames), self._render_errors, len(self._server.get_clients())
        )

    def start_trial(self, label: str, stone: str | None) -> None:
        """A new trial: its stone's demonstrations, an empty trail, no criteria shown."""
        if stone is not None and stone not in self.scene.stone_centers:
            raise ViewerError(f"stone {stone!r} is not a stone of the scene; it has {sorted(self.scene.stone_centers)}")
        with self._lock:
            self._stone = stone
            self.view.set_demonstrations(stone)
            self.view.trail.clear()
            self.panel.show_criteria(None, None)
            self.panel.title.content = f"### {label}"

    def end_trial(self, label: str, score: TrialScore) -> None:
        """A trial ended: show its six criteria (until the next :meth:`start_trial`)."""
        with self._lock:
            self.panel.show_criteria(label, score)

    def clear_trail(self) -> None:
        with self._lock:
            self.view.trail.clear()

    def set_visible(self, layer: str, visible: bool) -> None:
        """Show or hide a layer (``twin.viewer.scene_view.LAYERS``) for every browser."""
        with self._lock:
            self.view.set_visible(layer, visible)
            box = self.panel.layers.get(layer)
            if box is not None and bool(box.value) != bool(visible):
                box.value = bool(visible)

    def camera(self, preset: str) -> CameraPose:
        with self._lock:
            return self.view.camera(preset)

    def set_camera(self, preset: str) -> CameraPose:
        """Point every browser's camera (and that of browsers that connect later) at a preset."""
        pose = self.camera(preset)
        init = self._server.initial_camera
        init.position, init.look_at, init.up = pose.position_m, pose.look_at_m, pose.up
        for client in self._server.get_clients().values():
            self._apply_camera(client, pose)
        return pose

    def _camera_clicked(self, preset: str, client: Any) -> None:
        if preset not in CAMERA_PRESETS or client is None:
            return
        self._apply_camera(client, self.camera(preset))

    @staticmethod
    def _apply_camera(client: Any, pose: CameraPose) -> None:
        with client.atomic():
            client.camera.up_direction = pose.up
            client.camera.position = pose.position_m
            client.camera.look_at = pose.look_at_m

    # ------------------------------------------------------------------ replay timeline

    def enable_timeline(self, t_start_s: float, t_end_s: float, on_seek: Callable[[float], None]) -> Timeline:
        """A slider over ``[t_start_s, t_end_s]``, a play switch and a speed choice. A person's seek
        calls ``on_seek(t_s)`` (on viser's thread: return quickly); :meth:`set_time` moves the slider
        without calling it; :attr:`playing` and :attr:`speed` follow the widgets."""
        timeline = Timeline(t_start_s, t_end_s, on_seek)
        with self._lock:
            self.panel.enable_timeline(timeline)
        return timeline

    def set_time(self, t_s: float) -> None:
        """The replay's time: moves the slider (no ``on_seek``)."""
        with self._lock:
            self.panel.set_time(t_s)

    @property
    def timeline(self) -> Timeline:
        if self.panel.timeline is None:
            raise ViewerError("the viewer has no timeline: call enable_timeline() first")
        return self.panel.timeline

    @property
    def playing(self) -> bool:
        return self.timeline.playing

    @property
    def speed(self) -> float:
        return self.timeline.speed

    # ------------------------------------------------------------------ the render thread

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        next_s = time.monotonic()
        while True:
            next_s += period_s
            now = time.monotonic()
            if next_s < now:
                next_s = now + period_s  # fell behind: skip frames, never burst
            if self._stop.wait(next_s - now):
                return
            self.wakeups += 1
            while self._finished_trials:
                self._score_live_trial(self._finished_trials.popleft())
            report = self._latest
            if report is None or report is self._pushed:
                continue
            try:
                with self._lock:
                    self._render(report)
                self._frames += 1
            except Exception as exc:  # noqa: BLE001 - the viewer must outlive a bad frame
                self._render_errors += 1
                n = self._error_throttle.report(time.monotonic())
                if n is not None:
                    log.warning("viewer frame failed (%d times since the last report): %s", n, exc)
            finally:
                with self._frame_cv:
                    self._pushed = report
                    self._frame_cv.notify_all()

    def _score_live_trial(self, samples: deque[tuple[float, tuple[float, ...]]]) -> None:
        import numpy as np

        from twin.assessment import AssessmentError
        from twin.recording.trials import nearest_stone, score_samples

        self._live_trials += 1
        times = [t for t, _ in samples]
        points = [p for _, p in samples]
        stone = self._stone or nearest_stone(np.array(points, dtype=float).reshape(-1, 3), self.scene.stone_centers)
        label = f"{stone or 'trial'}-live-{self._live_trials}"
        try:
            if stone is None:
                raise AssessmentError("no stone to score against")
            score = score_samples(times, points, self.scene.stone_centers[stone])
        except AssessmentError as exc:
            log.info("live trial %s not scored: %s", label, exc)
            return
        with self._lock:
            self.panel.show_criteria(label, score)

    def _render(self, report: TickReport) -> None:
        if self._last_t_s is not None and report.t_s < self._last_t_s:
            self.view.trail.clear()  # time went back (a replay's seek): a new trail
        self._last_t_s = report.t_s
        with self._server.atomic():
            if report.q_rad is not None:
                self.view.show_joints(report.q_rad)
            if report.tip_m is not None:
                self.view.trail.add((float(report.tip_m[0]), float(report.tip_m[1]), float(report.tip_m[2])))
                self.view.trail.flush()
            self.view.show_marks(report.tip_m, report.tip_target_m, report.rcm_m, report.force_n)
            self.panel.show(report, self._latest_rejection)

    def wait_rendered(self, report: TickReport, timeout_s: float = 5.0) -> bool:
        """Wait until ``report`` (one given to :meth:`observe`) has been sent; False on timeout."""
        with self._frame_cv:
            self._frame_cv.wait_for(lambda: self._pushed is report or self._closed, timeout_s)
            return self._pushed is report

    # ------------------------------------------------------------------ closing

    @staticmethod
    def _refuse_share_url(*_args: Any, **_kwargs: Any) -> None:
        log.warning("a browser asked for a public share URL: refused (the viewer is served on %s only)", HOST)
        return None

    def _stop_server(self) -> None:
        with _quiet():
            self._server.stop()

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the render thread and the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        with self._frame_cv:
            self._frame_cv.notify_all()
        self._thread.join(timeout=timeout_s)
        self._stop_server()

    def __enter__(self) -> TwinViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
