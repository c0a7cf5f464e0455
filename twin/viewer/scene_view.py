"""The viewer's 3-D scene in a viser server: the robot, the phantom, the demonstrations and the live marks.

Everything is in the robot's base frame (metres), as :func:`twin.scene.load_scene` gives it:

- ``/robot``: the Meca500 from the URDF generated for the scene's tool (the committed
  ``assets/meca500/meca500.urdf`` when it matches, as :class:`twin.world.TwinWorld` does), drawn by
  :class:`viser.extras.ViserUrdf` at the joints the viewer is given; the tool is part of it;
- ``/scene/<layer>/<mesh>``: every scene mesh in its scene colour, translucent where the colour's
  alpha is below 1 (the tissue, the kidney, the collecting system); the sheath is the ``port`` mesh;
- ``/demos``: the expert demonstrations' tip paths (:mod:`haptics.demos`) of the trial's stone;
- ``/live``: the tip's trail (:class:`Trail`), the trainee's tip target, the rcm once engaged and
  the haptic force as an arrow at the tip.

Nothing here touches the twin: the viewer only draws what it is given.
"""

from __future__ import annotations

import math
import tempfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ik import Meca500

if TYPE_CHECKING:  # viser is imported lazily: the rest of the product does not pay for it
    import viser

    from twin.scene import Scene

#: layer name -> the scene-mesh roles drawn in it ("robot", "demos" and "trail" are not meshes)
MESH_LAYERS: dict[str, tuple[str, ...]] = {
    "tissue": ("tissue",),
    "kidney": ("kidney",),
    "collecting system": ("collecting_system",),
    "stones": ("stone",),
    "no-go structures": ("nogo",),
    "sheath": ("port",),
    "table": ("table",),
}
LAYERS: tuple[str, ...] = ("robot", *MESH_LAYERS, "demonstrations", "trail")

TRAIL_RGB = (255, 130, 0)
DEMO_RGB = (0, 150, 230)
TARGET_RGB = (250, 210, 0)
RCM_RGB = (0, 200, 120)
FORCE_RGB = (230, 0, 200)
#: the force arrow's length per newton (8 N, the field's bound, draws 40 mm)
FORCE_M_PER_N = 0.005
#: below this the force arrow is hidden
FORCE_MIN_N = 0.05
#: the demonstrations are drawn resampled to this spacing
DEMO_SPACING_M = 0.001


@dataclass(frozen=True)
class CameraPose:
    """Where a camera is, what it looks at, and its up direction (base frame, metres)."""

    position_m: tuple[float, float, float]
    look_at_m: tuple[float, float, float]
    up: tuple[float, float, float]


#: the camera presets the panel offers, in order
CAMERA_PRESETS: tuple[str, ...] = ("overview", "along the tool", "above the port")


def _v3(a: Any) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _rgb255(rgba: tuple[float, ...]) -> tuple[int, int, int]:
    return (round(255 * float(rgba[0])), round(255 * float(rgba[1])), round(255 * float(rgba[2])))


def camera_pose(preset: str, scene: Scene, q_rad: Any | None = None) -> CameraPose:
    """The camera of a preset (:data:`CAMERA_PRESETS`); "along the tool" needs the joints (``q_rad``,
    the scene's home pose when None): it looks from inside the tool holder down the shaft."""
    port = np.asarray(scene.port.center_m, dtype=float)
    axis = np.asarray(scene.port.axis, dtype=float)
    if preset == "overview":
        # the arm and the phantom, from the front and the trainee's side, a little above
        target = port + 0.35 * (np.array([0.10, 0.0, 0.20]) - port) + np.array([0.0, 0.0, -0.02])
        return CameraPose(_v3(target + np.array([0.21, -0.25, 0.12])), _v3(target), (0.0, 0.0, 1.0))
    if preset == "above the port":
        # from above the skin, on the side away from the robot (the arm stands over the port itself)
        look = port + 0.05 * axis
        return CameraPose(_v3(port - 0.15 * axis + np.array([0.11, 0.0, 0.0])), _v3(look), (0.0, 0.0, 1.0))
    if preset == "along the tool":
        robot = Meca500(tool_length=scene.tool_length_m)
        q = np.asarray(scene.home_q if q_rad is None else q_rad, dtype=float)
        flange = robot.flange(q)[:3, 3]
        tip = robot.tip(q)
        direction = (tip - flange) / max(float(np.linalg.norm(tip - flange)), 1e-9)
        up = np.cross(direction, [0.0, 1.0, 0.0])
        if float(np.linalg.norm(up)) < 1e-6:
            up = np.cross(direction, [1.0, 0.0, 0.0])
        up /= float(np.linalg.norm(up))
        return CameraPose(_v3(flange + 0.045 * direction), _v3(tip + 0.05 * direction), _v3(up))
    raise ValueError(f"unknown camera preset {preset!r}; the presets are {list(CAMERA_PRESETS)}")


def urdf_source(scene: Scene) -> Path | str:
    """The committed URDF's path when it is the one for the scene's tool, else the URDF text for it."""
    import assets
    from twin.assets_build.urdf import build_urdf

    text = build_urdf(scene.tool_length_m, scene.tool_diameter_m, scene.limits)
    committed = assets.path("meca500", "meca500.urdf")
    if committed.is_file() and committed.read_text(encoding="utf-8") == text:
        return committed
    return text


def demonstration_paths(stone: str | None, demos_dir: Path | None = None) -> dict[str, np.ndarray]:
    """The tip paths (name -> (M, 3), resampled to :data:`DEMO_SPACING_M`) of the demonstrations of
    ``stone`` (named ``stone`` or ``stone-...``, as :func:`haptics.defaults.default_field` picks
    them), or of every demonstration when ``stone`` is None."""
    import assets
    from haptics.demos import load_demonstrations, resample_path, tip_path

    demos = load_demonstrations(Path(demos_dir) if demos_dir is not None else assets.path("demos"))
    if stone is not None:
        demos = [d for d in demos if d.name == stone or d.name.startswith(f"{stone}-")]
    return {d.name: resample_path(tip_path(d), DEMO_SPACING_M) for d in demos}


def translucent_mesh(mesh: Any, rgba: tuple[float, float, float, float]) -> Any:
    """A copy of ``mesh`` with a blended, double-sided material of colour ``rgba``.

    Sent as glTF, whose blended materials do not write depth in the browser: a translucent
    shell (the tissue) then never hides what it contains (the kidney) whatever the draw order;
    viser's simple meshes would write depth and hide it from some viewpoints."""
    import trimesh

    visual: Any = trimesh.visual  # trimesh has no type information
    out = mesh.copy()
    out.visual = visual.TextureVisuals(
        material=visual.material.PBRMaterial(
            baseColorFactor=[int(round(255 * float(c))) for c in rgba],
            alphaMode="BLEND",
            doubleSided=True,
            metallicFactor=0.0,
            roughnessFactor=0.8,
        )
    )
    return out


def drawing_order(scene: Scene) -> list[tuple[str, Any]]:
    """The scene meshes in the order they are sent: the opaque ones, then the translucent ones from
    the most to the least opaque (collecting system, kidney, tissue).

    The browser draws translucent meshes back to front by their origin, and every scene mesh has
    its origin at the robot base, so they are drawn in the order they were sent: an outer shell
    sent before what it contains would hide it."""
    items = list(scene.meshes.items())
    return sorted(items, key=lambda kv: (float(kv[1].color[3]) < 1.0, -float(kv[1].color[3])))


def _polyline_segments(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


class Trail:
    """The tip's trail as line segments, in chunks: a full chunk is sent once and kept (a browser
    that connects later gets it from the server), only the newest chunk is re-sent as it grows.

    A point closer than ``min_step_m`` to the last one is skipped; beyond ``max_points`` the
    oldest chunks are removed. Not thread-safe (the viewer calls it under its lock)."""

    def __init__(
        self,
        server: viser.ViserServer,
        name: str = "/live/trail",
        *,
        min_step_m: float = 5e-4,
        chunk_points: int = 64,
        max_points: int = 20_000,
        thickness_px: float = 3.0,
    ):
        self.server = server
        self.name = name
        self.min_step_m = float(min_step_m)
        self.chunk_points = int(chunk_points)
        self.max_chunks = max(1, int(max_points) // self.chunk_points)
        self.thickness_px = float(thickness_px)
        self._root = server.scene.add_frame(name, show_axes=False)
        self._chunks: deque[Any] = deque()  # handles of the full chunks, oldest first
        self._current: list[tuple[float, float, float]] = []
        self._current_handle: Any = None
        self._next_id = 0
        self._dirty = False
        self.points = 0

    @property
    def visible(self) -> bool:
        return bool(self._root.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self._root.visible = bool(value)

    def add(self, p: tuple[float, float, float]) -> bool:
        """Append a tip position; False when it is within ``min_step_m`` of the last one."""
        if self._current:
            last = self._current[-1]
            if math.dist(last, p) < self.min_step_m:
                return False
        self._current.append(p)
        self.points += 1
        self._dirty = True
        if len(self._current) >= self.chunk_points:
            self._send_current()
            self._chunks.append(self._current_handle)
            self._current_handle = None
            self._current = [self._current[-1]]  # the next chunk starts where this one ends
            while len(self._chunks) > self.max_chunks:
                self._chunks.popleft().remove()
        return True

    def _send_current(self) -> None:
        self._dirty = False
        if len(self._current) < 2:
            return
        segments = _polyline_segments(np.array(self._current))
        if self._current_handle is None:
            self._current_handle = self.server.scene.add_line_segments(
                f"{self.name}/chunk{self._next_id}",
                segments,
                TRAIL_RGB,
                thickness=self.thickness_px,
                thickness_units="screen",
            )
            self._next_id += 1
        else:
            self._current_handle.points = segments

    def flush(self) -> None:
        """Send the newest chunk if it grew since the last flush."""
        if self._dirty:
            self._send_current()

    def clear(self) -> None:
        while self._chunks:
            self._chunks.popleft().remove()
        if self._current_handle is not None:
            self._current_handle.remove()
            self._current_handle = None
        self._current = []
        self._dirty = False
        self.points = 0


class JointPoser:
    """Poses the robot drawn by a :class:`viser.extras.ViserUrdf` from six joint angles, fast.

    ``ViserUrdf.update_cfg`` re-runs yourdfpy's forward kinematics and resends every joint
    frame's pose (about 15 ms per frame here: at 30 Hz, a large share of a core taken from the
    loops through the GIL). A revolute joint only turns its child about its axis, so each frame
    only needs the rotation ``origin * rot(axis, q)`` of its six actuated joints (a quaternion
    product each); the translations and the fixed joints never change. It reads which viser frame
    belongs to which joint from ``ViserUrdf``'s own lists, so a viser that changes them fails its
    test (``unit_tests/test_viewer.py``) rather than drawing a wrong arm."""

    def __init__(self, viser_urdf: Any):
        from viser import transforms as vtf

        urdf = viser_urdf._urdf
        names = list(urdf.actuated_joint_names)
        self._items: list[tuple[Any, tuple[float, float, float, float], tuple[float, float, float], int]] = []
        for joint, frame in zip(viser_urdf._joint_map_values, viser_urdf._joint_frames, strict=True):
            if joint.name not in names:
                continue
            if joint.type not in ("revolute", "continuous") or joint.mimic is not None:
                raise ValueError(
                    f"joint {joint.name!r} is {joint.type} (mimic {joint.mimic}): only plain revolute "
                    "joints can be posed here"
                )
            origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)
            w, x, y, z = (float(c) for c in vtf.SO3.from_matrix(origin[:3, :3]).wxyz)
            axis = np.asarray(joint.axis, dtype=float)
            axis = axis / float(np.linalg.norm(axis))
            self._items.append((frame, (w, x, y, z), _v3(axis), names.index(joint.name)))
        if sorted(i for *_, i in self._items) != list(range(len(names))):
            raise ValueError(f"the URDF's actuated joints {names} do not all have a frame in the viewer")

    def pose(self, q: tuple[float, ...]) -> None:
        for frame, (w0, x0, y0, z0), (ax, ay, az), i in self._items:
            half = 0.5 * q[i]
            c, s = math.cos(half), math.sin(half)
            x1, y1, z1 = ax * s, ay * s, az * s
            frame.wxyz = (
                w0 * c - x0 * x1 - y0 * y1 - z0 * z1,
                w0 * x1 + x0 * c + y0 * z1 - z0 * y1,
                w0 * y1 - x0 * z1 + y0 * c + z0 * x1,
                w0 * z1 + x0 * y1 - y0 * x1 + z0 * c,
            )


class SceneView:
    """The static scene and the live marks of one viewer (module docstring). Not thread-safe."""

    def __init__(self, server: viser.ViserServer, scene: Scene, *, demos_dir: Path | None = None):
        from viser.extras import ViserUrdf

        self.server = server
        self.scene = scene
        self.demos_dir = demos_dir
        source = urdf_source(scene)
        if isinstance(source, Path):
            self.urdf = ViserUrdf(server, urdf_or_path=source, root_node_name="/robot")
        else:
            with tempfile.TemporaryDirectory(prefix="pcnl-twin-viewer-urdf-") as tmp:
                path = Path(tmp) / "meca500.urdf"
                path.write_text(source, encoding="utf-8")
                self.urdf = ViserUrdf(server, urdf_or_path=path, root_node_name="/robot")
        names = self.urdf.get_actuated_joint_names()
        if len(names) != 6:
            raise ValueError(f"the Meca500 URDF must have six actuated joints, it has {list(names)}")
        self.urdf.update_cfg(np.asarray(scene.home_q, dtype=float))  # every frame's pose once, fixed joints included
        self.poser = JointPoser(self.urdf)
        self._layers: dict[str, Any] = {
            layer: server.scene.add_frame(f"/scene/{layer.replace(' ', '_')}", show_axes=False) for layer in MESH_LAYERS
        }
        layer_of = {role: layer for layer, roles in MESH_LAYERS.items() for role in roles}
        for name, sm in drawing_order(scene):
            node = f"{self._layers[layer_of[sm.role]].name}/{name}"
            rgba = sm.color
            if float(rgba[3]) < 1.0:
                server.scene.add_mesh_trimesh(
                    node, translucent_mesh(sm.mesh, rgba), cast_shadow=False, receive_shadow=False
                )
            else:
                server.scene.add_mesh_simple(
                    node,
                    vertices=np.asarray(sm.mesh.vertices, dtype=np.float32),
                    faces=np.asarray(sm.mesh.faces, dtype=np.uint32),
                    color=_rgb255(rgba),
                    cast_shadow=False,
                    receive_shadow=False,
                )
        self._demos_root = server.scene.add_frame("/demos", show_axes=False)
        self._layers["demonstrations"] = self._demos_root
        self._demo_handles: list[Any] = []
        self.demo_names: tuple[str, ...] = ()
        self.trail = Trail(server)
        self.tip_target = server.scene.add_icosphere("/live/tip_target", radius=0.0015, color=TARGET_RGB, visible=False)
        self.rcm = server.scene.add_icosphere("/live/rcm", radius=0.0025, color=RCM_RGB, opacity=0.8, visible=False)
        self.force = server.scene.add_arrows(
            "/live/force",
            np.zeros((1, 2, 3), dtype=np.float32),
            FORCE_RGB,
            shaft_radius=0.0008,
            head_radius=0.002,
            head_length=0.004,
            visible=False,
        )
        self._q: tuple[float, ...] | None = None
        self.show_joints(scene.home_q)

    # ---------------------------------------------------------------- layers

    def set_visible(self, layer: str, visible: bool) -> None:
        """Show or hide a layer (:data:`LAYERS`)."""
        if layer == "robot":
            self.urdf.show_visual = bool(visible)
        elif layer == "trail":
            self.trail.visible = bool(visible)
        elif layer in self._layers:
            self._layers[layer].visible = bool(visible)
        else:
            raise ValueError(f"unknown layer {layer!r}; the layers are {list(LAYERS)}")

    def visible(self, layer: str) -> bool:
        if layer == "robot":
            return bool(self.urdf.show_visual)
        if layer == "trail":
            return self.trail.visible
        if layer in self._layers:
            return bool(self._layers[layer].visible)
        raise ValueError(f"unknown layer {layer!r}; the layers are {list(LAYERS)}")

    # ---------------------------------------------------------------- content

    def set_demonstrations(self, stone: str | None) -> tuple[str, ...]:
        """Draw the expert paths of ``stone`` (all of them when None); returns their names."""
        for h in self._demo_handles:
            h.remove()
        self._demo_handles = []
        paths = demonstration_paths(stone, self.demos_dir)
        for name, path in paths.items():
            self._demo_handles.append(
                self.server.scene.add_line_segments(
                    f"/demos/{name}", _polyline_segments(path), DEMO_RGB, thickness=2.0, thickness_units="screen"
                )
            )
        self.demo_names = tuple(paths)
        return self.demo_names

    def show_joints(self, q_rad: Any) -> None:
        """Pose the robot (six joint angles, rad); a pose equal to the last one sends nothing."""
        q = tuple(float(v) for v in q_rad)
        if q != self._q:
            self.poser.pose(q)
            self._q = q

    def show_marks(self, tip_m: Any | None, tip_target_m: Any | None, rcm_m: Any | None, force_n: Any) -> None:
        """The live marks: the tip target, the rcm (hidden when None) and the force arrow at the tip."""
        if tip_target_m is not None:
            self.tip_target.position = _v3(tip_target_m)
        self.tip_target.visible = tip_target_m is not None
        if rcm_m is not None:
            self.rcm.position = _v3(rcm_m)
        self.rcm.visible = rcm_m is not None
        f = np.asarray(force_n, dtype=float)
        magnitude = float(np.linalg.norm(f))
        show = tip_m is not None and magnitude >= FORCE_MIN_N
        if show:
            start = np.asarray(tip_m, dtype=float)
            self.force.points = np.array([[start, start + FORCE_M_PER_N * f]], dtype=np.float32)
        self.force.visible = show

    def camera(self, preset: str) -> CameraPose:
        """The preset's camera at the last joints shown."""
        return camera_pose(preset, self.scene, self._q)
