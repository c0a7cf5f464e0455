"""The viewer in a real browser: headless Chromium (software WebGL) watching a rehearsal, and the
``pcnl-twin view`` process.

The browser is driven over the DevTools protocol (a websocket, with the ``websockets`` package that
viser already needs): the panel's text is read from the page's DOM, and screenshots are taken
once the picture has settled (two in a row alike). What is drawn is checked by difference: the
pixels that change when a layer is hidden are that layer's, and their colour is checked against
the scene colour. Set ``$PCNL_VIEWER_PNG`` to a path to keep the screenshot (that is how
``docs/viewer.png`` is made).

Without a Chromium the browser tests are skipped, with a reason that says how to install one.
"""

from __future__ import annotations

import base64
import colorsys
import io
import json
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from hil_tests.conftest import PYTHON, NodeProcess, free_tcp_port, wait_until

pytestmark = pytest.mark.hil

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
WIDTH, HEIGHT = 1280, 800


def find_chromium() -> str | None:
    """``$PCNL_CHROMIUM``, else the first Chromium on the PATH."""
    configured = os.environ.get("PCNL_CHROMIUM")
    if configured:
        return configured
    return next((p for p in map(shutil.which, BROWSERS) if p), None)


CHROMIUM = find_chromium()
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no headless Chromium found (looked for " + ", ".join(BROWSERS) + " on the PATH and $PCNL_CHROMIUM): "
    "install one, e.g. `apt-get install -y chromium` on Debian, to test the viewer in a browser",
)


class Browser:
    """Headless Chromium with one page, driven over the DevTools protocol."""

    def __init__(self, executable: str, width: int = WIDTH, height: int = HEIGHT, timeout_s: float = 60.0):
        from websockets.sync.client import connect

        self.timeout_s = timeout_s
        self._profile = tempfile.mkdtemp(prefix="pcnl-chromium-")
        args = [
            executable,
            "--headless=new",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--remote-debugging-port=0",
            "--remote-debugging-address=127.0.0.1",
            f"--user-data-dir={self._profile}",
            f"--window-size={width},{height}",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--mute-audio",
        ]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            args.append("--no-sandbox")  # Chromium refuses to run its sandbox as root (CI containers)
        self.proc = subprocess.Popen(
            args + ["about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        self._devtools: list[str] = []
        self._stderr: list[str] = []
        threading.Thread(target=self._read_stderr, daemon=True).start()
        try:
            ws = wait_until(
                lambda: self._devtools[:1] or self.proc.poll() is not None,
                timeout_s,
                "Chromium's DevTools",
                poll_s=0.05,
                context=lambda: "".join(self._stderr[-20:]),
            )
            if not isinstance(ws, list):
                raise RuntimeError("Chromium exited at start:\n" + "".join(self._stderr[-20:]))
            host = ws[0].split("//", 1)[1].split("/", 1)[0]
            pages = json.load(urllib.request.urlopen(f"http://{host}/json/list", timeout=10))
            page = next(t for t in pages if t["type"] == "page")
            self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout_s)
            self._id = 0
            self.call(
                "Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False
            )
        except BaseException:
            self.close()
            raise

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self._stderr.append(line)
            if "DevTools listening on " in line:
                self._devtools.append(line.split("DevTools listening on ", 1)[1].strip())

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout_s
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def text(self) -> str:
        """The page's visible text (the viewer's panel)."""
        return self.evaluate("document.body ? document.body.innerText : ''") or ""

    def wait_text(self, *needles: str, timeout_s: float = 60.0) -> str:
        def found() -> str | None:
            t = self.text()
            return t if all(n in t for n in needles) else None

        return wait_until(
            found,
            timeout_s,
            f"the page showing {needles}",
            poll_s=0.2,
            context=lambda: "page text:\n" + self.text()[-1500:],
        )

    def hide_notifications(self) -> None:
        """Remove toasts (Chromium's software-WebGL warning) that would cover the scene."""
        self.evaluate(
            "document.querySelectorAll('.mantine-Notifications-root, [class*=Notification]').forEach(e => e.remove())"
        )

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.int16)

    def settled_screenshot(self, timeout_s: float = 60.0) -> np.ndarray:
        """A screenshot once the picture stopped changing (two in a row alike)."""
        last: list[np.ndarray] = []

        def settled() -> list[np.ndarray] | None:
            shot = self.screenshot()
            same = bool(last) and shot.shape == last[-1].shape and int(np.abs(shot - last[-1]).max()) <= 2
            last[:] = [shot]
            return [shot] if same else None

        return wait_until(settled, timeout_s, "the picture settling", poll_s=0.3)[0]

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def hue_deg(rgb) -> float:
    h, _, _ = colorsys.rgb_to_hsv(*(float(c) / 255.0 for c in rgb))
    return h * 360.0


def hue_distance_deg(a: float, b: float) -> float:
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def changed_pixels(a: np.ndarray, b: np.ndarray, threshold: int = 24) -> np.ndarray:
    """The mask of pixels that differ between two screenshots, outside the panel (the right third)."""
    mask = np.abs(a - b).sum(axis=2) > threshold
    mask[:, int(a.shape[1] * 0.66) :] = False
    return mask


def saturation(pixels: np.ndarray) -> np.ndarray:
    p = pixels.astype(float)
    hi, lo = p.max(axis=1), p.min(axis=1)
    return np.where(hi > 0, (hi - lo) / np.maximum(hi, 1.0), 0.0)


@pytest.fixture(scope="module")
def twin():
    from twin.gate import SafetyGate
    from twin.scene import load_scene
    from twin.world import TwinWorld

    scene = load_scene()
    with TwinWorld(scene) as world:
        yield scene, SafetyGate(scene), world


@needs_chromium
def test_a_rehearsal_in_a_real_browser_shows_the_robot_the_kidney_and_the_verdict(twin, tmp_path):
    from twin.rehearsal import run_rehearsal
    from twin.viewer import TwinViewer

    scene, gate, world = twin
    stone = "stone_lower"
    last: list = []
    with TwinViewer(scene, title="rehearsal", stone=stone) as viewer, Browser(CHROMIUM) as browser:
        browser.open(viewer.url)
        browser.wait_text("Stage", "Gate verdict")  # the page is up and connected before the trial starts
        viewer.start_trial(f"{stone}-nohaptics", stone)
        result = run_rehearsal(scene, gate, world, None, stone, haptics=False, observers=[viewer.observe, last.append])
        viewer.end_trial(f"{stone}-nohaptics", result.score)
        assert result.observer_errors == 0, result.observer_error
        final = last[-1]
        assert final.gate is not None and viewer.wait_rendered(final, 10.0)
        clearance = f"Minimum clearance {final.gate.min_clearance_m * 1e3:.1f} mm"
        verdict = "Gate verdict accepted" if final.gate.ok else "Gate verdict REJECTED"
        wanted = (
            verdict,
            clearance,
            f"t = {final.t_s:.2f} s",
            "Stage engaged",
            f"Trial {stone}-nohaptics",
            "targeting accuracy",
            f"{result.score.targeting_accuracy_m * 1e3:.2f} mm",
        )
        text = browser.wait_text(*wanted)
        assert "Approvals flowing" in text

        browser.hide_notifications()
        shot = browser.settled_screenshot()
        from PIL import Image

        Image.fromarray(shot.astype(np.uint8)).save(tmp_path / "viewer.png")
        if os.environ.get("PCNL_VIEWER_PNG"):
            Image.fromarray(shot.astype(np.uint8)).save(os.environ["PCNL_VIEWER_PNG"])

        # the kidney: the pixels that change when it is hidden have its scene colour's hue
        viewer.set_visible("kidney", False)
        without_kidney = browser.settled_screenshot()
        viewer.set_visible("kidney", True)
        kidney = changed_pixels(shot, without_kidney)
        assert kidney.sum() >= 400, f"hiding the kidney changed only {kidney.sum()} pixels"
        mean = shot[kidney].mean(axis=0)
        expected = hue_deg([255 * c for c in scene.kidney.color[:3]])
        assert hue_distance_deg(hue_deg(mean), expected) < 20.0, (mean, expected)
        redness = lambda img: float((img[kidney][:, 0] - img[kidney][:, 1]).mean())  # noqa: E731
        assert redness(shot) > redness(without_kidney) + 20.0

        # the robot: hiding it changes many pixels, and they were its grey links and black tool
        viewer.set_visible("robot", False)
        without_robot = browser.settled_screenshot()
        viewer.set_visible("robot", True)
        robot = changed_pixels(shot, without_robot)
        assert robot.sum() >= 3000, f"hiding the robot changed only {robot.sum()} pixels"
        assert float(np.mean(saturation(shot[robot]) < 0.2)) > 0.8

        # a browser that comes back gets the scene as it is now
        browser.open("about:blank")
        browser.open(viewer.url)
        browser.wait_text(*wanted)
        browser.hide_notifications()
        again = browser.settled_screenshot()
        differ = changed_pixels(again, shot)
        assert differ.sum() < 30, f"the reloaded page shows another scene ({differ.sum()} pixels differ)"

        # a camera preset moves this browser's camera (the view from above the port is another picture)
        browser.evaluate(
            "[...document.querySelectorAll('button')].find(b => b.innerText.trim() === 'above the port').click()"
        )
        wait_until(
            lambda: changed_pixels(browser.screenshot(), again).mean() > 0.1,
            60.0,
            "the camera preset applied",
            poll_s=0.3,
        )
        assert np.allclose(viewer._server.initial_camera.position, viewer.camera("overview").position_m)
        assert viewer.stats().render_errors == 0


@needs_chromium
def test_a_rejected_step_shows_its_codes_and_sentence_in_the_browser(twin):
    """A trainee aiming into the renal artery: the gate's codes and sentence reach the page."""
    from twin.rehearsal import run_rehearsal
    from twin.viewer import TwinViewer

    scene, gate, world = twin
    aim = scene.nogo["renal_artery"].mesh.centroid
    with TwinViewer(scene, title="rehearsal") as viewer, Browser(CHROMIUM) as browser:
        result = run_rehearsal(
            scene,
            gate,
            world,
            None,
            "stone_middle",
            haptics=False,
            aim_m=aim,
            max_time_s=15.0,
            observers=[viewer.observe],
        )
        assert result.rejected > 0
        rejection = viewer._latest_rejection
        assert rejection is not None and viewer.wait_rendered(viewer._latest, 10.0)
        browser.open(viewer.url)
        code = rejection.gate.codes[0]
        text = browser.wait_text("Last rejection", code)
        assert f"t = {rejection.t_s:.2f} s" in text


def test_the_view_command_serves_the_page_reads_the_bus_and_stops_on_sigterm(tmp_path, key_file):
    from drivers.bus import ZenohBus
    from drivers.wire import Encoder, Keys, TwinStatus

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    port = free_tcp_port()
    keys = Keys(f"viewtest{port}")
    with ZenohBus(listen=[endpoint]) as bus:
        node = NodeProcess(
            [
                PYTHON,
                "-m",
                "twin.cli",
                "view",
                "--connect",
                endpoint,
                "--prefix",
                keys.prefix,
                "--port",
                str(port),
                *key_file.args,
            ],
            tmp_path / "view.log",
        )
        try:
            wait_until(
                lambda: f"open http://127.0.0.1:{port}" in node.log() or not node.alive(),
                60.0,
                "the viewer's URL",
                poll_s=0.05,
                context=node.log,
            )
            assert node.alive(), node.log()
            page = urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=10).read().decode()
            assert "<html" in page.lower()
            enc = Encoder("twin-node/telemetry", key_file.key)

            def in_sight() -> bool:
                bus.publish(keys.twin_status, enc.encode(TwinStatus("homing", "", "", "free")))
                return "the twin is in sight (stage homing)" in node.log() or not node.alive()

            wait_until(in_sight, 60.0, "the viewer reading the twin's status", poll_s=0.05, context=node.log)
            os.kill(node.pid, signal.SIGTERM)
            assert node.stop(20.0) == 0, node.log()
            assert "states shown" in node.log()
        finally:
            node.stop()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["view", "--key-file", "nonexistent.key"], "at least one --connect"),
        (["view", "--connect", "tcp/127.0.0.1:1"], "no deployment key"),
        (["view", "--connect", "tcp/127.0.0.1:1", "--port", "70000"], "a port must be in [0, 65535]"),
        (["rehearse", "--view", "--gui", "--no-record"], "--gui needs a display"),
    ],
)
def test_the_commands_refuse_bad_viewer_settings_in_one_line(argv, message, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PCNL_KEY_FILE", "DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run(
        [PYTHON, "-m", "twin.cli", *argv], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path
    )
    assert done.returncode == 2, done.stdout + done.stderr
    assert message in done.stderr
    assert Path(tmp_path).is_dir()


@needs_chromium
def test_shadow_mode_live_in_the_browser_from_the_twin_node_and_from_pcnl_twin_view(tmp_path):
    """The four-process rig with ``twin-node --view``, and ``pcnl-twin view`` connected to the twin and
    the robot driver: both pages show the live stage, the flowing approvals and the measured arm."""
    from drivers.wire import RobotFlags
    from twin.console import ConsoleError
    from twin.rig import RearmError, ShadowRig

    node_port, view_port, driver_listen = free_tcp_port(), free_tcp_port(), f"tcp/127.0.0.1:{free_tcp_port()}"
    with ShadowRig(
        log_dir=tmp_path, twin_args=("--view", "--view-port", str(node_port)), driver_args=("--listen", driver_listen)
    ) as rig:
        rig.start()
        view = NodeProcess(
            [
                PYTHON,
                "-m",
                "twin.cli",
                "view",
                "--connect",
                rig.e1,
                "--connect",
                driver_listen,
                "--prefix",
                rig.keys.prefix,
                "--port",
                str(view_port),
            ],
            tmp_path / "view.log",
            env={"PCNL_KEY_FILE": str(rig.key_file)},
        )
        try:
            wait_until(
                lambda: "the twin is in sight" in view.log() or not view.alive(),
                60.0,
                "the viewer reading the bus",
                poll_s=0.1,
                context=view.log,
            )
            assert view.alive(), view.log()
            last_rearm = [-1e9]

            def rearm() -> None:
                last_rearm[0] = time.monotonic()
                try:
                    rig.arm(timeout_s=10.0)
                except (TimeoutError, RearmError, ConsoleError):
                    pass  # tried again on the next check: the page is what is under test

            def flowing(browser: Browser, title: str) -> str | None:
                """The page once it shows approvals flowing; re-arms a driver that stopped meanwhile (on
                this shared machine a node can be descheduled past a staleness limit)."""
                text = browser.text()
                if title in text and "Approvals flowing" in text and "shadow, t =" in text:
                    return text
                st = rig.last("state")
                if (st is None or not st.flags & RobotFlags.ARMED) and time.monotonic() - last_rearm[0] > 2.0:
                    rearm()
                return None

            with Browser(CHROMIUM) as browser:
                for port, title in ((node_port, "shadow mode"), (view_port, "shadow mode (read-only)")):
                    browser.open(f"http://127.0.0.1:{port}")
                    text = wait_until(
                        lambda title=title: flowing(browser, title),
                        120.0,
                        f"approvals flowing on the {title} page",
                        poll_s=0.3,
                        context=lambda: browser.text()[-800:] + rig.logs()[-2000:],
                    )
                    assert any(f"Stage {s}" in text for s in ("homing", "vertical")), text
                    assert "NO_TWIN_STATUS" not in text
        finally:
            view.stop(10.0)
        assert "Traceback" not in rig.nodes["twin-node"].log()
