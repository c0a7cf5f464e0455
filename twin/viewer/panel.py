"""The viewer's side panel: what the twin is doing and why, in words.

The texts are made by pure functions of a :class:`twin.observe.TickReport` (tested without a
browser); :class:`Panel` puts them in viser widgets and sends a text only when it changed:

- the stage (waiting, homing, vertical, engaged), the follow mode's state (aligning, following,
  clutched, ...), the mode and the loop's clock;
- approvals: flowing, or blocked with the code and the loop's sentence;
- the last gate verdict: accepted, or rejected with its reason codes and sentence; the minimum
  clearance to the no-go structures and the kidney-surface angle; the last rejection seen;
- the haptic force;
- the six criteria of :mod:`twin.assessment` when a trial ends;
- camera presets, layer switches, and (for a replay) the timeline: slider, play, speed.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from twin.observe import GateReport, TickReport
from twin.viewer.scene_view import CAMERA_PRESETS, LAYERS
from twin.viewer.timeline import SPEEDS, Timeline

if TYPE_CHECKING:
    import viser

    from twin.assessment import TrialScore

_MD_SPECIAL = re.compile(r"([\\`*_\[\]<>|~#])")


def md_escape(text: str) -> str:
    """``text`` with markdown's special characters escaped (a sentence shown as it is)."""
    return _MD_SPECIAL.sub(r"\\\1", text)


def _code(code: str) -> str:
    return f"`{code.replace('`', '')}`"


def stage_text(report: TickReport | None) -> str:
    if report is None:
        return "**Stage** waiting for the twin's first tick"
    follow = f" &nbsp;·&nbsp; **Follow** {md_escape(report.follow.lower())}" if report.follow else ""
    stage = md_escape(report.stage.lower())
    return f"**Stage** {stage}{follow} &nbsp;·&nbsp; {md_escape(report.mode)}, t = {report.t_s:.2f} s"


def approval_text(report: TickReport | None) -> str:
    if report is None:
        return "**Approvals** none yet"
    if report.blocked_code:
        why = f": {md_escape(report.blocked_text)}" if report.blocked_text else ""
        return f"**Approvals blocked** {_code(report.blocked_code)}{why}"
    return "**Approvals** flowing" if report.approved else "**Approvals** none this tick"


def verdict_text(gate: GateReport | None) -> str:
    """The gate's verdict: accepted, or rejected with its codes and sentence; then clearance and angle."""
    if gate is None:
        return "**Gate verdict** no step checked yet"
    if gate.ok:
        head = "**Gate verdict** accepted"
    else:
        codes = ", ".join(_code(c) for c in gate.codes) or "(no code)"
        head = f"**Gate verdict** REJECTED {codes}"
        if gate.text:
            head += f"\n\n{md_escape(gate.text)}"
    angle = (
        "n/a (the tool is not in the kidney)" if gate.surface_angle_deg is None else f"{gate.surface_angle_deg:.1f} deg"
    )
    clearance = f"{gate.min_clearance_m * 1e3:.1f} mm" if math.isfinite(gate.min_clearance_m) else "n/a"
    return f"{head}\n\n**Minimum clearance** {clearance} &nbsp;·&nbsp; **Surface angle** {angle}"


def last_rejection_text(report: TickReport | None) -> str:
    if report is None or report.gate is None:
        return "**Last rejection** none"
    codes = ", ".join(_code(c) for c in report.gate.codes) or "(no code)"
    return f"**Last rejection** at t = {report.t_s:.2f} s: {codes}"


def force_text(report: TickReport | None) -> str:
    if report is None:
        return "**Haptic force** -"
    fx, fy, fz = report.force_n
    magnitude = (fx * fx + fy * fy + fz * fz) ** 0.5
    return f"**Haptic force** {magnitude:.2f} N"


#: the criteria as the panel shows them: (label, attribute, factor to the unit, unit)
CRITERIA: tuple[tuple[str, str, float, str], ...] = (
    ("total time", "t_tot_s", 1.0, "s"),
    ("path length", "path_length_m", 1e3, "mm"),
    ("mean velocity", "mean_velocity_m_s", 1e3, "mm/s"),
    ("mean acceleration", "mean_acceleration_m_s2", 1e3, "mm/s²"),
    ("mean deviation", "mean_deviation_m", 1e3, "mm"),
    ("targeting accuracy", "targeting_accuracy_m", 1e3, "mm"),
)


def criteria_text(label: str, score: TrialScore) -> str:
    """The six criteria of a finished trial as a markdown table."""
    rows = [
        f"**Trial {md_escape(label)}**: " + ("reached the stone" if score.reached_goal else "stone NOT reached"),
        "",
        "| criterion | value |",
        "|---|---:|",
    ]
    for name, attr, k, unit in CRITERIA:
        rows.append(f"| {name} | {getattr(score, attr) * k:.2f} {unit} |")
    return "\n".join(rows)


class Panel:
    """The GUI widgets of one viewer. ``on_camera(preset, client)`` and ``on_layer(layer, visible)``
    are called on viser's thread when a person uses them."""

    def __init__(
        self,
        server: viser.ViserServer,
        title: str,
        *,
        on_camera: Callable[[str, Any], None],
        on_layer: Callable[[str, bool], None],
        on_clear_trail: Callable[[], None],
    ):
        self.server = server
        gui = server.gui
        self._texts: dict[str, str] = {}
        self.title = gui.add_markdown(f"### {md_escape(title)}")
        self.stage = gui.add_markdown(stage_text(None))
        self.approvals = gui.add_markdown(approval_text(None))
        self.verdict = gui.add_markdown(verdict_text(None))
        self.rejection = gui.add_markdown(last_rejection_text(None))
        self.force = gui.add_markdown(force_text(None))
        self.criteria = gui.add_markdown("", visible=False)
        self.cameras = gui.add_button_group("Camera", CAMERA_PRESETS)

        @self.cameras.on_click
        def _(event: Any) -> None:
            on_camera(str(event.target.value), event.client)

        self.layers: dict[str, Any] = {}
        with gui.add_folder("Layers", expand_by_default=False):
            for layer in LAYERS:
                box = gui.add_checkbox(layer, initial_value=True)
                box.on_update(self._layer_switch(layer, box, on_layer))
                self.layers[layer] = box
            gui.add_button("Clear the trail").on_click(lambda _e: on_clear_trail())
        self.timeline: Timeline | None = None
        self._timeline_widgets: dict[str, Any] = {}

    @staticmethod
    def _layer_switch(layer: str, box: Any, on_layer: Callable[[str, bool], None]) -> Callable[[Any], None]:
        def switched(_event: Any) -> None:
            on_layer(layer, bool(box.value))

        return switched

    def _set(self, name: str, text: str) -> None:
        if self._texts.get(name) != text:
            self._texts[name] = text
            getattr(self, name).content = text

    def show(self, report: TickReport, last_rejection: TickReport | None) -> None:
        """The texts for the newest report (only the changed ones are sent)."""
        self._set("stage", stage_text(report))
        self._set("approvals", approval_text(report))
        if report.gate is not None:
            self._set("verdict", verdict_text(report.gate))
        self._set("rejection", last_rejection_text(last_rejection))
        self._set("force", force_text(report))

    def text(self, name: str) -> str:
        """The markdown last sent for a text widget (``stage``, ``approvals``, ``verdict``, ...)."""
        return self._texts.get(name, str(getattr(self, name).content))

    def show_criteria(self, label: str | None, score: TrialScore | None) -> None:
        """The criteria of a finished trial (None hides them)."""
        if score is None or label is None:
            self.criteria.visible = False
            return
        self._set("criteria", criteria_text(label, score))
        self.criteria.visible = True

    # ---------------------------------------------------------------- the timeline

    def enable_timeline(self, timeline: Timeline) -> None:
        """The slider, the play switch and the speed choice, driving ``timeline``."""
        if self.timeline is not None:
            raise RuntimeError("the timeline is already enabled")
        gui = self.server.gui
        self.timeline = timeline
        span = timeline.t_end_s - timeline.t_start_s
        with gui.add_folder("Timeline"):
            slider = gui.add_slider(
                "time (s)",
                min=timeline.t_start_s,
                max=timeline.t_end_s,
                step=max(span / 1000.0, 1e-3),
                initial_value=timeline.t_start_s,
            )
            play = gui.add_checkbox("play", initial_value=timeline.playing)
            speed = gui.add_dropdown("speed", tuple(f"{s:g}x" for s in SPEEDS), initial_value=f"{timeline.speed:g}x")
        self._timeline_widgets = {"slider": slider, "play": play, "speed": speed}

        @slider.on_update
        def _(event: Any) -> None:
            self.slider_moved(event.client_id, float(slider.value))

        @play.on_update
        def _(_event: Any) -> None:
            timeline.playing = bool(play.value)

        @speed.on_update
        def _(_event: Any) -> None:
            timeline.speed = float(str(speed.value).rstrip("x"))

    def slider_moved(self, client_id: int | None, t_s: float) -> None:
        """The slider's value changed: a person's seek when it came from a browser (``client_id``
        not None); the replay's own :meth:`set_time` echoes back with ``client_id`` None."""
        if self.timeline is not None and client_id is not None:
            self.timeline.user_seek(t_s)

    def set_time(self, t_s: float) -> None:
        if self.timeline is None:
            raise RuntimeError("enable_timeline() first")
        t = self.timeline.set_time(t_s)
        self._timeline_widgets["slider"].value = t

    def widget(self, name: str) -> Any:
        """A timeline widget (``slider``, ``play``, ``speed``), for tests and the replay."""
        return self._timeline_widgets[name]
