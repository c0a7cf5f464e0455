"""The training scene: robot tool, table and PCNL phantom, placed in the robot base frame.

``assets/scene.toml`` is the single source of truth (metres, radians); this
module loads and validates it completely at load time. A missing field, a
wrong type or an unusable mesh raises :class:`SceneError` naming the field or
the file; nothing is checked later.

Contract (``docs/TEAM-NOTES.md``, "Scene contract")::

    scene = load_scene(path=None)      # None = assets/scene.toml
    scene.tool_length_m, scene.tool_diameter_m, scene.limits
    scene.meshes                       # name -> SceneMesh, placed in the base frame
    scene.tissue, scene.kidney, scene.collecting_system, scene.table
    scene.nogo, scene.stones           # name -> SceneMesh
    scene.stone_centers                # name -> (3,) array
    scene.port                         # Port(center_m, axis, radius_m, length_m)
    load_port_in_phantom_frame(path)   # the same port in the phantom frame, no mesh loaded
    scene.table_top_z_m, scene.home_q

Meshes are loaded with trimesh and must be watertight with outward normals.
The phantom meshes are stored in the phantom frame (origin at the centre of
the skin, z out of the skin) and placed by ``[phantom].origin_m`` and
``rpy_rad``; the port is given in the phantom frame too.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh

import assets
from ik.params import DEFAULT_TOOL_DIAMETER_M, LIMIT_SETS, N_JOINTS, JointLimits

if TYPE_CHECKING:
    from ik import Meca500

DEFAULT_SCENE_PATH = assets.path("scene.toml")

ROLES = ("tissue", "kidney", "collecting_system", "stone", "nogo", "port", "table")
#: Roles that must appear exactly once among the phantom meshes.
SINGLE_ROLES = ("tissue", "kidney", "collecting_system", "port")


class SceneError(ValueError):
    """The scene file or one of its meshes is invalid; the message names the field or file."""


@dataclass(frozen=True, eq=False)
class SceneMesh:
    """A named mesh of the scene, placed in the robot base frame (metres)."""

    name: str
    role: str
    mesh: trimesh.Trimesh
    color: tuple[float, float, float, float]
    source: Path | None = None  # the file it was loaded from (None for generated ones)


@dataclass(frozen=True, eq=False)
class Port:
    """The entry port (sheath) on the skin: the RCM.

    ``center_m`` is the entry point on the skin (base frame), ``axis`` the unit
    vector pointing into the body, ``radius_m`` the sheath's inner radius and
    ``length_m`` how far the sheath collar stands out of the skin.
    """

    center_m: np.ndarray
    axis: np.ndarray
    radius_m: float
    length_m: float


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded, validated scene. See the module docstring for the contract."""

    path: Path
    name: str
    tool_length_m: float
    tool_diameter_m: float
    limits: JointLimits
    meshes: Mapping[str, SceneMesh]
    nogo: Mapping[str, SceneMesh]
    stones: Mapping[str, SceneMesh]
    stone_centers: Mapping[str, np.ndarray]
    port: Port
    table_top_z_m: float
    home_q: np.ndarray
    phantom_pose: np.ndarray  # 4x4: phantom frame in the base frame

    def _single(self, role: str) -> SceneMesh:
        return next(m for m in self.meshes.values() if m.role == role)

    @property
    def tissue(self) -> SceneMesh:
        return self._single("tissue")

    @property
    def kidney(self) -> SceneMesh:
        return self._single("kidney")

    @property
    def collecting_system(self) -> SceneMesh:
        return self._single("collecting_system")

    @property
    def table(self) -> SceneMesh:
        return self._single("table")

    @property
    def port_mesh(self) -> SceneMesh:
        return self._single("port")

    def robot(self) -> Meca500:
        """An ``ik.Meca500`` with this scene's tool length."""
        from ik import Meca500

        return Meca500(tool_length=self.tool_length_m)


# ------------------------------------------------------------------ parsing


def _get(table: Mapping[str, Any], key: str, where: str) -> Any:
    if not isinstance(table, Mapping):
        raise SceneError(f"{where}: expected a table")
    if key not in table:
        raise SceneError(f"{where}.{key}: missing field")
    return table[key]


def _only(table: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    """Reject unknown keys (a misspelt optional field must not silently fall back to a default)."""
    if not isinstance(table, Mapping):
        raise SceneError(f"{where}: expected a table")
    extra = sorted(set(table) - set(allowed))
    if extra:
        raise SceneError(f"{where}: unknown field(s) {extra}; expected only {list(allowed)}")


def _number(value: Any, field: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{field}: expected a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise SceneError(f"{field}: expected a finite number, got {value!r}")
    if positive and v <= 0.0:
        raise SceneError(f"{field}: expected a positive number, got {value!r}")
    return v


def _vector(value: Any, field: str, n: int = 3) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise SceneError(f"{field}: expected a list of {n} numbers, got {value!r}")
    arr = np.array([_number(v, f"{field}[{i}]") for i, v in enumerate(value)])
    arr.setflags(write=False)
    return arr


def _string(value: Any, field: str) -> str:
    if not isinstance(value, str) or not value:
        raise SceneError(f"{field}: expected a non-empty string, got {value!r}")
    return value


def _color(value: Any, field: str) -> tuple[float, float, float, float]:
    c = _vector(value, field, 4)
    if np.any(c < 0.0) or np.any(c > 1.0):
        raise SceneError(f"{field}: colour components must be within [0, 1], got {value!r}")
    r, g, b, a = (float(x) for x in c)  # _vector checked the length
    return r, g, b, a


def _unit(value: Any, field: str) -> np.ndarray:
    v = _vector(value, field)
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise SceneError(f"{field}: expected a non-zero direction, got {value!r}")
    out = v / n
    out.setflags(write=False)
    return out


def pose_matrix(origin_m: np.ndarray, rpy_rad: np.ndarray) -> np.ndarray:
    """4x4 from a translation and roll-pitch-yaw (fixed axes x, y, z; as in URDF)."""
    T = trimesh.transformations.euler_matrix(rpy_rad[0], rpy_rad[1], rpy_rad[2], "sxyz")
    T[:3, 3] = origin_m
    return T


def load_mesh(path: Path, what: str) -> trimesh.Trimesh:
    """Load one mesh file with trimesh; SceneError naming the file if it is missing, unreadable
    or not a closed, outward-facing (watertight, positive-volume) triangle mesh."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{what}: mesh file {path} does not exist")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds for a corrupt file
        raise SceneError(f"{what}: cannot read mesh file {path}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneError(f"{what}: mesh file {path} holds no triangles")
    if not mesh.is_watertight:
        raise SceneError(f"{what}: mesh file {path} is not watertight")
    if not mesh.is_winding_consistent or mesh.volume <= 0.0:
        raise SceneError(f"{what}: mesh file {path} does not have consistent outward normals")
    return mesh


def _readonly(d: dict) -> Mapping:
    return MappingProxyType(d)


def _parse_port(po: Mapping[str, Any], f: str) -> Port:
    """The ``[port]`` table as a :class:`Port` in the phantom frame (as the file gives it)."""
    _only(po, ("center_m", "axis", "radius_m", "length_m"), f"{f}: [port]")
    return Port(
        _vector(_get(po, "center_m", f"{f}: [port]"), f"{f}: [port].center_m"),
        _unit(_get(po, "axis", f"{f}: [port]"), f"{f}: [port].axis"),
        _number(_get(po, "radius_m", f"{f}: [port]"), f"{f}: [port].radius_m", positive=True),
        _number(_get(po, "length_m", f"{f}: [port]"), f"{f}: [port].length_m", positive=True),
    )


def _read_toml(path: Path) -> dict:
    if not path.is_file():
        raise SceneError(f"scene file {path} does not exist")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file {path} is not valid TOML: {exc}") from exc


def load_port_in_phantom_frame(path: str | Path | None = None) -> Port:
    """The scene's port (``[port]``) in the phantom frame, read without loading any mesh.

    For the phantom generator (``twin.assets_build.phantom``), which builds the sheath collar
    from it before the meshes :func:`load_scene` reads exist; :attr:`Scene.port` is the same
    port placed in the base frame."""
    path = DEFAULT_SCENE_PATH if path is None else Path(path)
    return _parse_port(_get(_read_toml(path), "port", path.name), path.name)


def load_scene(path: str | Path | None = None) -> Scene:
    """Load and validate a scene file (default ``assets/scene.toml``)."""
    path = DEFAULT_SCENE_PATH if path is None else Path(path)
    doc = _read_toml(path)
    f = path.name
    _only(doc, ("scene", "tool", "table", "phantom", "port", "home"), f)

    sc = _get(doc, "scene", f)
    _only(sc, ("name", "limits"), f"{f}: [scene]")
    name = _string(_get(sc, "name", f"{f}: [scene]"), f"{f}: [scene].name")
    limits_name = _string(_get(sc, "limits", f"{f}: [scene]"), f"{f}: [scene].limits")
    if limits_name not in LIMIT_SETS:
        raise SceneError(
            f"{f}: [scene].limits: unknown limit set {limits_name!r}, expected one of {sorted(LIMIT_SETS)}"
        )
    limits = LIMIT_SETS[limits_name]

    tool = _get(doc, "tool", f)
    _only(tool, ("length_m", "diameter_m"), f"{f}: [tool]")
    tool_length = _number(_get(tool, "length_m", f"{f}: [tool]"), f"{f}: [tool].length_m", positive=True)
    tool_diameter = _number(tool.get("diameter_m", DEFAULT_TOOL_DIAMETER_M), f"{f}: [tool].diameter_m", positive=True)
    from .robot_geometry import HOLDER_SIZE_M

    if tool_diameter >= HOLDER_SIZE_M[0]:
        raise SceneError(
            f"{f}: [tool].diameter_m: {tool_diameter} m does not fit the tool holder ({HOLDER_SIZE_M[0]} m)"
        )

    meshes: dict[str, SceneMesh] = {}

    # Table: a box, generated from its centre and size.
    tab = _get(doc, "table", f)
    _only(tab, ("center_m", "size_m", "color"), f"{f}: [table]")
    t_center = _vector(_get(tab, "center_m", f"{f}: [table]"), f"{f}: [table].center_m")
    t_size = _vector(_get(tab, "size_m", f"{f}: [table]"), f"{f}: [table].size_m")
    if np.any(t_size <= 0):
        raise SceneError(f"{f}: [table].size_m: every extent must be positive, got {t_size.tolist()}")
    t_color = _color(_get(tab, "color", f"{f}: [table]"), f"{f}: [table].color")
    table_mesh = trimesh.creation.box(extents=t_size)
    table_mesh.apply_translation(t_center)
    meshes["table"] = SceneMesh("table", "table", table_mesh, t_color)
    table_top = float(t_center[2] + t_size[2] / 2.0)

    # Phantom meshes, placed by the phantom pose.
    ph = _get(doc, "phantom", f)
    _only(ph, ("origin_m", "rpy_rad", "mesh_dir", "meshes"), f"{f}: [phantom]")
    origin = _vector(_get(ph, "origin_m", f"{f}: [phantom]"), f"{f}: [phantom].origin_m")
    rpy = _vector(_get(ph, "rpy_rad", f"{f}: [phantom]"), f"{f}: [phantom].rpy_rad")
    pose = pose_matrix(origin, rpy)
    pose.setflags(write=False)
    mesh_dir = path.parent / _string(_get(ph, "mesh_dir", f"{f}: [phantom]"), f"{f}: [phantom].mesh_dir")
    entries = _get(ph, "meshes", f"{f}: [phantom]")
    if not isinstance(entries, Mapping) or not entries:
        raise SceneError(f"{f}: [phantom.meshes]: expected one table per mesh")
    for mname, entry in entries.items():
        where = f"{f}: [phantom.meshes.{mname}]"
        _only(entry, ("file", "role", "color"), where)
        if mname in meshes:
            raise SceneError(f"{where}: the name {mname!r} is used twice")
        role = _string(_get(entry, "role", where), f"{where}.role")
        if role not in ROLES or role == "table":
            raise SceneError(
                f"{where}.role: unknown role {role!r}, expected one of {[r for r in ROLES if r != 'table']}"
            )
        mfile = _string(_get(entry, "file", where), f"{where}.file")
        color = _color(_get(entry, "color", where), f"{where}.color")
        mesh = load_mesh(mesh_dir / mfile, f"{where}.file")
        mesh.apply_transform(pose)
        meshes[mname] = SceneMesh(mname, role, mesh, color, mesh_dir / mfile)
    for role in SINGLE_ROLES:
        n = sum(1 for m in meshes.values() if m.role == role)
        if n != 1:
            raise SceneError(f"{f}: [phantom.meshes]: expected exactly one mesh with role {role!r}, found {n}")
    stones = {k: m for k, m in meshes.items() if m.role == "stone"}
    if not stones:
        raise SceneError(f"{f}: [phantom.meshes]: expected at least one mesh with role 'stone'")
    nogo = {k: m for k, m in meshes.items() if m.role == "nogo"}
    centers = {}
    for k, m in stones.items():
        c = np.array(m.mesh.center_mass, dtype=float)
        c.setflags(write=False)
        centers[k] = c

    # Port, given in the phantom frame.
    port_ph = _parse_port(_get(doc, "port", f), f)
    if port_ph.radius_m <= tool_diameter / 2.0:
        raise SceneError(f"{f}: [port].radius_m: {port_ph.radius_m} m is too narrow for the {tool_diameter} m tool")
    center_b = (pose @ np.append(port_ph.center_m, 1.0))[:3]
    axis_b = pose[:3, :3] @ port_ph.axis
    center_b.setflags(write=False)
    axis_b.setflags(write=False)
    port = Port(center_b, axis_b, port_ph.radius_m, port_ph.length_m)

    home = _get(doc, "home", f)
    _only(home, ("q_rad",), f"{f}: [home]")
    home_q = _vector(_get(home, "q_rad", f"{f}: [home]"), f"{f}: [home].q_rad", N_JOINTS)
    if not limits.contains(home_q, strict=True):
        raise SceneError(f"{f}: [home].q_rad: {home_q.tolist()} is not strictly inside the {limits.name} joint limits")

    return Scene(
        path=path,
        name=name,
        tool_length_m=tool_length,
        tool_diameter_m=tool_diameter,
        limits=limits,
        meshes=_readonly(meshes),
        nogo=_readonly(nogo),
        stones=_readonly(stones),
        stone_centers=_readonly(centers),
        port=port,
        table_top_z_m=table_top,
        home_q=home_q,
        phantom_pose=pose,
    )
