"""The Falcon's Zenoh node: a thin shell around :class:`~drivers.falcon.device.FalconDevice`.

Publishes, every device cycle (1 kHz), a :class:`drivers.wire.FalconState` on
``Keys.falcon_state``: grip position in the device frame and mapped into the
robot workspace (:class:`~drivers.falcon.mapping.WorkspaceMapping`), workspace
velocity, buttons with pressed/released edges, per-arm homing bits and the
cycle counter. Subscribes to :class:`drivers.wire.FalconForce` on
``Keys.falcon_force`` (newtons, workspace frame; mapped back to the device
frame; stale after 20 ms by default) and to :class:`drivers.wire.HapticGuidance` on
``Keys.falcon_guidance``: the guidance force is computed here, every device cycle, from the
baked field named by its content hash (``--field FILE`` or ``--field-dir DIR``) at the point
the grip maps to (:mod:`drivers.falcon.haptics`), and added to the force record's (same
sender, same staleness rule). Publishes :class:`drivers.wire.Event` on ``Keys.falcon_event``
for homing, button edges, rejected force and guidance records, unknown or mismatched fields,
stale guidance and a lost device.

CLI: ``pcnl-twin falcon-driver --mock --listen tcp/127.0.0.1:7447`` (a
simulated Falcon with a hand model) or ``pcnl-twin falcon-driver --firmware
PATH --listen ...`` (the real device over pyftdi).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from drivers import wire
from drivers.auth import AuthKey, KeyFileError, resolve_key_file
from drivers.bus import Bus
from drivers.bus_config import add_bus_arguments, bus_from_args
from drivers.clock import stamp_ns
from drivers.guard import StreamGuard
from drivers.stop_signal import StopRequest
from drivers.throttle import Throttle

from . import firmware as fw
from .codec import Buttons
from .device import DeviceConfig, FalconDevice, ForceCommandError, GripSample
from .haptics import FieldStore, FieldStoreError, LocalGuidance
from .mapping import DEFAULT_MAPPING, MappingError, WorkspaceMapping, parse_axes

if TYPE_CHECKING:
    from .mock import MockFalcon
    from .transport import Transport

log = logging.getLogger("pcnl.falcon.node")

NODE_NAME = "falcon-driver"
#: the mock hand's ``--hand-path circle`` after homing: a circle of this radius in the device's x-y
#: plane, once every period (the fault matrix compares windows of the same phase of it)
CIRCLE_RADIUS_M = 0.02
CIRCLE_PERIOD_S = 5.0


class FalconNode:
    """Wires a device to a bus: decode force, call the device, encode state."""

    def __init__(
        self,
        bus: Bus,
        device: FalconDevice,
        key: AuthKey,
        keys: wire.Keys = wire.Keys(),
        name: str = NODE_NAME,
        force_sender: str = "twin-node/telemetry",
        fields: FieldStore | None = None,
    ) -> None:
        self.bus = bus
        self.device = device
        self.keys = keys
        self.mapping: WorkspaceMapping = device.mapping
        self.encoder = wire.Encoder(name, key)
        self.force_decoder = wire.Decoder(wire.FalconForce, key)
        # forces only from the twin, in order, not from the future; a restarted twin is followed
        # once the old one has gone quiet (a force is advisory and zeroed when stale anyway)
        self.force_guard = StreamGuard.following("Falcon force", force_sender, device.config.stale_force_s)
        self.rejected_forces = 0
        self._reject_throttle = Throttle(1.0)
        # guidance: the same sender and rules as the force records (it replaces the field's share of them)
        self.guidance_decoder = wire.Decoder(wire.HapticGuidance, key)
        self.guidance_guard = StreamGuard.following("haptic guidance", force_sender, device.config.stale_force_s)
        self.rejected_guidance = 0
        self._guidance_reject_throttle = Throttle(1.0)
        self.fields = fields if fields is not None else FieldStore()
        if self.fields.on_event is None:
            self.fields.on_event = lambda severity, kind, text: self.event(severity, kind, text)
        self.guidance = LocalGuidance(
            device.mapping, self.fields, device.config.stale_force_s, on_event=self._guidance_event
        )
        device.guidance = self.guidance.force_device
        device.on_sample = self._on_sample
        device.on_fault = self._on_fault
        bus.subscribe(keys.falcon_force, self._on_force)
        bus.subscribe(keys.falcon_guidance, self._on_guidance)

    def event(self, severity: wire.Severity, kind: str, text: str, code: int = 0) -> None:
        msg = wire.Event(int(severity), int(code), wire.clip_utf8(kind, 32), wire.clip_utf8(text, wire.TEXT_BYTES))
        try:
            self.bus.publish(self.keys.falcon_event, self.encoder.encode(msg))
        except Exception as exc:  # the bus going away must not take the haptic loop with it
            log.warning("could not publish event %s: %s", kind, exc)

    def _reject(self, text: str) -> None:
        """Count every rejection; say so (event and log line) at most once a second, with the count."""
        self.rejected_forces += 1
        n = self._reject_throttle.report(time.monotonic())
        if n is not None:
            log.warning("force command rejected (%d since the last report): %s", n, text)
            self.event(wire.Severity.WARNING, "BAD_FORCE_RECORD", f"{n} force commands rejected; last: {text}", n)

    def _guidance_event(self, severity: wire.Severity, kind: str, text: str, count: int) -> None:
        self.event(severity, kind, f"{text} ({count} since the last report)" if count > 1 else text, count)

    def _reject_guidance(self, text: str) -> None:
        self.rejected_guidance += 1
        n = self._guidance_reject_throttle.report(time.monotonic())
        if n is not None:
            log.warning("guidance record rejected (%d since the last report): %s", n, text)
            self.event(wire.Severity.WARNING, "BAD_GUIDANCE_RECORD", f"{n} guidance records rejected; last: {text}", n)

    def _on_guidance(self, payload: bytes) -> None:
        rec = self.guidance_decoder.decode(payload)
        if rec is None:
            self._reject_guidance(self.guidance_decoder.last_error or "undecodable record")
            return
        now = self.device.clock_ns()
        verdict = self.guidance_guard.check(rec, now)
        if not verdict.ok:
            self._reject_guidance(verdict.text)
            return
        self.guidance.offer(rec.message, rec.t_mono_ns, now)

    def _on_force(self, payload: bytes) -> None:
        rec = self.force_decoder.decode(payload)
        if rec is None:
            self._reject(self.force_decoder.last_error or "undecodable record")
            return
        verdict = self.force_guard.check(rec, self.device.clock_ns())
        if not verdict.ok:
            self._reject(verdict.text)
            return
        try:
            self.device.set_force_workspace(rec.message.force_workspace_n, rec.t_mono_ns)
        except ForceCommandError as exc:
            self._reject(str(exc))

    def _on_sample(self, s: GripSample) -> None:
        pos_dev = s.position_device_m
        msg = wire.FalconState(
            position_device_m=tuple(float(v) for v in pos_dev),
            position_workspace_m=tuple(float(v) for v in self.mapping.to_workspace(pos_dev)),
            velocity_workspace_m_s=tuple(float(v) for v in self.mapping.velocity_to_workspace(s.velocity_device_m_s)),
            buttons=s.buttons,
            pressed=s.pressed,
            released=s.released,
            homing=s.homing,
            cycle=s.cycle & 0xFFFFFFFF,
        )
        self.bus.publish(self.keys.falcon_state, self.encoder.encode(msg, s.t_mono_ns))
        if s.pressed:
            self.event(wire.Severity.INFO, "BUTTON_PRESSED", f"grip buttons pressed: 0x{s.pressed:x}", s.pressed)
        if s.released:
            self.event(wire.Severity.INFO, "BUTTON_RELEASED", f"grip buttons released: 0x{s.released:x}", s.released)

    def _on_fault(self, kind: str, text: str) -> None:
        sev = (
            wire.Severity.INFO
            if kind == "HOMED"
            else wire.Severity.ERROR
            if kind.startswith("DEVICE")
            else wire.Severity.WARNING
        )
        self.event(sev, kind, text)


# --------------------------------------------------------------------------- CLI

# the four buttons (iterating a flag skips NONE and ALL)
_BUTTONS: dict[str, Buttons] = {str(b.name): b for b in Buttons}


def _press_spec(spec: str) -> tuple[int, float, float]:
    """NAME@T[:DUR] -> (mask, t_s, duration_s)."""
    try:
        name, rest = spec.split("@", 1)
        t, _, dur = rest.partition(":")
        mask = _BUTTONS[name.strip().upper()]
        return mask, float(t), float(dur) if dur else 0.3
    except (ValueError, KeyError) as exc:
        raise argparse.ArgumentTypeError(
            f"button press {spec!r} must look like CENTER@2.0 or PLUS@1.5:0.2 (buttons: {', '.join(_BUTTONS)})"
        ) from exc


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_argument_group("device")
    src.add_argument("--mock", action="store_true", help="run against the simulated Falcon (no hardware)")
    src.add_argument(
        "--firmware",
        metavar="PATH",
        help="firmware boot table to upload (Novint's image; not shipped). With --mock, any well-formed boot table",
    )
    src.add_argument("--force-firmware", action="store_true", help="upload even if firmware already answers")
    src.add_argument("--serial", help="USB serial number of the Falcon to open (real device)")
    src.add_argument(
        "--grip",
        choices=("hand", "scripted"),
        default="hand",
        help="mock grip: hand model (forces move it) or a scripted path",
    )
    src.add_argument(
        "--hand-path",
        choices=("rest", "circle", "waypoints"),
        default="rest",
        help="mock: where the hand goes after the homing gesture",
    )
    src.add_argument(
        "--waypoint",
        type=float,
        nargs=4,
        action="append",
        default=[],
        metavar=("T", "X", "Y", "Z"),
        help="mock, --hand-path waypoints: grip at workspace point X Y Z (m, robot base frame) T s after the homing "
        "gesture; linear in between, held after the last; the first is also the rest point (repeatable)",
    )
    src.add_argument(
        "--homing-start-s",
        type=float,
        default=0.3,
        help="mock: when the hand starts the homing gesture, s of mock time (default %(default)s)",
    )
    src.add_argument(
        "--mock-unplug-after-s",
        type=float,
        default=None,
        metavar="T",
        help="mock: the device disappears (USB unplug) T s after the device loop starts (fault tests)",
    )
    src.add_argument(
        "--mock-press",
        type=_press_spec,
        action="append",
        default=[],
        metavar="BUTTON@T[:DUR]",
        help="mock: hold a button at T s (mock time) for DUR s (default 0.3)",
    )
    net = p.add_argument_group("bus")
    add_bus_arguments(net)
    net.add_argument("--prefix", default=wire.DEFAULT_PREFIX, help="key-expression prefix (default %(default)s)")
    m = p.add_argument_group("workspace mapping (device frame -> robot base frame)")
    d = DEFAULT_MAPPING
    m.add_argument(
        "--scale", type=float, default=d.scale, help="workspace metres per device metre (default %(default)s)"
    )
    m.add_argument(
        "--offset",
        type=float,
        nargs=3,
        default=list(d.offset_m),
        metavar=("X", "Y", "Z"),
        help="workspace point of the device centre, m (default %(default)s)",
    )
    m.add_argument(
        "--device-center",
        type=float,
        nargs=3,
        default=list(d.device_center_m),
        metavar=("X", "Y", "Z"),
        help="device-frame centre, m (default %(default)s)",
    )
    m.add_argument("--axes", default="-z,-x,+y", help="workspace x,y,z as signed device axes (default %(default)s)")
    m.add_argument(
        "--force-scale",
        type=float,
        default=d.force_scale,
        help="device newtons per workspace newton (default %(default)s)",
    )
    loop = p.add_argument_group("device loop")
    loop.add_argument("--loop-hz", type=float, default=1000.0)
    loop.add_argument(
        "--stale-force-ms",
        type=float,
        default=20.0,
        help="zero the torque when the force stream is older than this (default %(default)s)",
    )
    loop.add_argument("--max-force", type=float, default=8.0, help="force magnitude limit, N (default %(default)s)")
    hap = p.add_argument_group("haptic guidance (rendered here at the device rate)")
    hap.add_argument(
        "--field",
        action="append",
        default=[],
        metavar="FILE",
        help="a baked field file (pcnl-twin field build, or the twin's cache) the twin may name by its content "
        "hash (repeatable)",
    )
    hap.add_argument(
        "--field-dir",
        default=None,
        metavar="DIR",
        help="a folder of field files named field-<hash>.npz, searched for the field the twin names (default "
        "without --field: the user cache's fields folder, where the twin on this machine keeps its fields, if it "
        "exists); every file is checked against the hash it is asked for",
    )
    net.add_argument("--key-file", default=None, help="the deployment key (default $PCNL_KEY_FILE); required")
    p.add_argument(
        "--duration-s", type=float, default=0.0, help="stop after this many seconds (0: run until SIGINT/SIGTERM)"
    )


def build_mapping(args: argparse.Namespace) -> WorkspaceMapping:
    axes, signs = parse_axes(args.axes)
    return WorkspaceMapping(
        scale=args.scale,
        offset_m=tuple(args.offset),
        device_center_m=tuple(args.device_center),
        axes=axes,
        signs=signs,
        force_scale=args.force_scale,
    )


def build_mock(args: argparse.Namespace) -> MockFalcon:
    from . import grips, mock

    if args.hand_path == "circle":

        def after(t: float):
            w = 2 * math.pi / CIRCLE_PERIOD_S
            r = CIRCLE_RADIUS_M
            return np.array([r * math.sin(w * t), r * (1 - math.cos(w * t)), 0.125])
    elif args.hand_path == "waypoints":
        if not args.waypoint:
            raise ValueError("--hand-path waypoints needs at least one --waypoint T X Y Z")
        wps = sorted(args.waypoint)
        times = np.array([w[0] for w in wps])
        mapping = build_mapping(args)
        device_pts = np.array([mapping.to_device(w[1:]) for w in wps])

        def after(t: float):
            return np.array([np.interp(t, times, device_pts[:, i]) for i in range(3)])
    else:

        def after(t: float):
            return np.array(grips.REST_M)

    path = grips.homing_motion(then=after, start_s=args.homing_start_s)
    presses = list(args.mock_press)

    def buttons(t: float) -> int:
        return sum({mk for mk, t0, dur in presses if t0 <= t < t0 + dur})

    grip = grips.HandModel(target=path, buttons=buttons) if args.grip == "hand" else grips.ScriptedGrip(path, buttons)
    return mock.MockFalcon(grip=grip)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        key = resolve_key_file(args.key_file)
        mapping = build_mapping(args)
        config = DeviceConfig(
            loop_hz=args.loop_hz, stale_force_s=args.stale_force_ms * 1e-3, max_force_n=args.max_force
        )
        keys = wire.Keys(args.prefix)
        image = fw.read_firmware_file(args.firmware)[0] if args.firmware else None
        transport: Transport
        mock_falcon: MockFalcon | None = None  # set with --mock
        if args.mock:
            transport = mock_falcon = build_mock(args)
            if image is None:
                image = fw.synthetic_image()
        else:
            from .transport import PyFtdiTransport

            transport = PyFtdiTransport(serial=args.serial)
        report = fw.ensure_firmware(transport, image, force=args.force_firmware)
        log.info(
            "firmware: %s", "already running" if report.already_running else f"loaded in {report.attempts} attempt(s)"
        )
        field_dir, required = args.field_dir, True
        if field_dir is None and not args.field:
            import assets

            field_dir, required = assets.cache_dir("fields"), False  # filled by the twin on this machine
        fields = FieldStore(args.field, field_dir, require_directory=required)
        log.info(
            "haptic guidance: fields %s%s",
            ", ".join(h[:12] for h in fields.hashes) or "none loaded",
            f", more found by hash in {field_dir}" if field_dir is not None else "",
        )
        bus = bus_from_args(args, "falcon")
    except (fw.FirmwareError, MappingError, KeyFileError, FieldStoreError, ValueError, OSError) as exc:
        print(f"falcon-driver: error: {exc}", file=sys.stderr)
        return 2
    device = FalconDevice(transport, config, mapping, clock_ns=stamp_ns)
    node = FalconNode(bus, device, key, keys, fields=fields)
    stop = StopRequest().install()  # SIGTERM/SIGINT
    if mock_falcon is not None:
        mock_falcon.restart_clock()  # scripted gestures count from the loop's start
    device.start()
    if mock_falcon is not None and args.mock_unplug_after_s is not None:
        unplug = threading.Timer(max(0.0, args.mock_unplug_after_s), mock_falcon.unplug)
        unplug.daemon = True
        unplug.start()
    log.info("falcon-driver running (%s), publishing on %s", "mock" if args.mock else "device", keys.falcon_state)
    deadline = time.monotonic() + args.duration_s if args.duration_s > 0 else math.inf
    while not stop.is_set() and device.running and time.monotonic() < deadline:
        stop.wait(0.05)
    failed = device.failed
    device.close()
    log.info(
        "falcon-driver stopped: zero torque sent, transport closed "
        "(%d cycles, %d missed replies, %d rejected force records, %d rejected guidance records, "
        "%d cycles with guidance rendered)",
        device.stats.cycles,
        device.stats.missed_replies,
        node.rejected_forces,
        node.rejected_guidance,
        node.guidance.stats.rendered,
    )
    bus.close()
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="falcon-driver", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
