"""The pybullet digital twin: the Meca500 URDF with its tool in the training scene.

``TwinWorld(scene)`` connects pybullet in DIRECT mode (headless) by default,
loads ``assets/meca500/meca500.urdf`` (or a URDF generated for the scene's
tool, if it differs from the committed one) and the scene's meshes as visual
bodies, and runs a *kinematic follower*: :meth:`TwinWorld.step` moves the
joints toward the commanded target by at most ``joint speed limit x dt`` per
joint (the Meca500 R3 speeds of ``ik.params``), the pure-sim stand-in for the
real arm. Joint positions are written with ``resetJointState``; no dynamics
are simulated, so a step costs a handful of pybullet calls.

The tool tip read back from pybullet (:meth:`tip`) comes from the URDF's
``tool_tip`` link; ``unit_tests/test_world.py`` proves it equals ``ik``'s.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ik.params import JOINT_SPEED_LIMITS_RAD_S, N_JOINTS

from .assets_build.outputs import URDF_PATH
from .assets_build.urdf import JOINT_NAMES, TIP_LINK_NAME, build_urdf
from .scene import Scene, load_scene


class WorldError(RuntimeError):
    """The twin cannot be created or was used after close()."""


class JointCommandError(ValueError):
    """A joint command or state is malformed or outside the scene's joint limits."""


#: The fixed snapshot camera (base frame): in front of the phantom, to its caudal side, above it,
#: looking back at the robot so that the phantom is in the foreground.
SNAPSHOT_EYE_M = (0.56, -0.40, 0.44)
SNAPSHOT_TARGET_M = (0.12, 0.0, 0.16)
SNAPSHOT_FOV_DEG = 34.0
#: TinyRenderer ignores alpha, so in snapshots these roles are drawn cut away: only the faces
#: turned away from the camera (the far walls, both sides), which shows what lies inside them.
SNAPSHOT_CUTAWAY_ROLES = ("tissue", "kidney", "collecting_system")
_OFFSTAGE = (0.0, 0.0, -100.0)


class TwinWorld:
    """A pybullet twin of the robot in ``scene`` (default: ``assets/scene.toml``).

    ``gui=True`` opens the pybullet GUI (needs a display). Use as a context
    manager or call :meth:`close`.
    """

    def __init__(self, scene: Scene | None = None, *, gui: bool = False):
        import pybullet as p

        self._p = p
        self.scene = scene if scene is not None else load_scene()
        self._tmpdir: tempfile.TemporaryDirectory | None = None
        self._cid = p.connect(p.GUI if gui else p.DIRECT)
        # Joint writes reach pybullet when something reads it (tip, link poses, a render), or at
        # once with a GUI that shows every state: the live loop mirrors every measured sample
        # (six resetJointState calls, ~25 us) though nothing in its tick reads pybullet.
        self._eager_writes = gui
        self._written: np.ndarray | None = None
        if self._cid < 0:
            raise WorldError("pybullet could not connect" + (" to a GUI (is there a display?)" if gui else ""))
        try:
            self._load()
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------- set-up

    def _urdf_file(self) -> Path:
        s = self.scene
        text = build_urdf(s.tool_length_m, s.tool_diameter_m, s.limits)
        if URDF_PATH.is_file() and URDF_PATH.read_text(encoding="utf-8") == text:
            return URDF_PATH
        self._tmpdir = tempfile.TemporaryDirectory(prefix="pcnl-twin-urdf-")
        path = Path(self._tmpdir.name) / "meca500.urdf"
        path.write_text(text, encoding="utf-8")
        return path

    def _load(self) -> None:
        p, cid = self._p, self._cid
        self.urdf_path = self._urdf_file()
        self.robot_id = p.loadURDF(str(self.urdf_path), useFixedBase=True, physicsClientId=cid)
        names = {}
        for j in range(p.getNumJoints(self.robot_id, physicsClientId=cid)):
            info = p.getJointInfo(self.robot_id, j, physicsClientId=cid)
            names[info[1].decode()] = j
            names["link:" + info[12].decode()] = j
        self.joint_indices = tuple(names[n] for n in JOINT_NAMES)
        self.tip_link = names["link:" + TIP_LINK_NAME]
        self.mesh_bodies: dict[str, int] = {}
        for name, sm in self.scene.meshes.items():
            vis = p.createVisualShape(
                p.GEOM_MESH,
                vertices=sm.mesh.vertices.tolist(),
                indices=sm.mesh.faces.reshape(-1).tolist(),
                rgbaColor=list(sm.color),
                physicsClientId=cid,
            )
            self.mesh_bodies[name] = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, physicsClientId=cid)
        # Snapshot-only cut-away versions (kept off-stage until render()).
        self._cutaways: dict[str, int] = {}
        eye = np.array(SNAPSHOT_EYE_M)
        for name, sm in self.scene.meshes.items():
            if sm.role not in SNAPSHOT_CUTAWAY_ROLES:
                continue
            m = sm.mesh
            far = np.einsum("ij,ij->i", m.face_normals, m.triangles_center - eye) > 0.0
            far &= m.face_normals[:, 2] > -0.9  # no bottom faces (they would z-fight with the table)
            faces = m.faces[far]
            both = np.vstack([faces, faces[:, ::-1]])
            vis = p.createVisualShape(
                p.GEOM_MESH,
                vertices=m.vertices.tolist(),
                indices=both.reshape(-1).tolist(),
                rgbaColor=list(sm.color[:3]) + [1.0],
                physicsClientId=cid,
            )
            self._cutaways[name] = p.createMultiBody(
                baseMass=0, baseVisualShapeIndex=vis, basePosition=_OFFSTAGE, physicsClientId=cid
            )
        self._lo = self.scene.limits.lower_array
        self._hi = self.scene.limits.upper_array
        self._lo_list, self._hi_list = self._lo.tolist(), self._hi.tolist()
        self.speed_limits_rad_s = np.array(JOINT_SPEED_LIMITS_RAD_S, dtype=float)
        self._q = np.array(self.scene.home_q, dtype=float)
        self._target = self._q.copy()
        self._write_joints()

    # ------------------------------------------------------------- state

    def _check_q(self, q: npt.ArrayLike, what: str) -> np.ndarray:
        if type(q) is tuple and len(q) == N_JOINTS:  # a wire record's joints: checked without numpy
            lo, hi = self._lo_list, self._hi_list
            ok = True
            for i in range(N_JOINTS):
                v = q[i]
                if type(v) is not float or not lo[i] <= v <= hi[i]:  # NaN fails the comparison too
                    ok = False
                    break
            if ok:
                return np.array(q)
        arr = np.asarray(q, dtype=float)
        if arr.shape != (N_JOINTS,):
            raise JointCommandError(f"{what} must have {N_JOINTS} joint angles, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise JointCommandError(f"{what} must be finite, got {arr.tolist()}")
        bad = np.nonzero((arr < self._lo) | (arr > self._hi))[0]
        if bad.size:
            i = int(bad[0])
            raise JointCommandError(
                f"{what}: joint {i + 1} = {arr[i]:.6g} rad is outside the {self.scene.limits.name} limits "
                f"[{self._lo[i]:.6g}, {self._hi[i]:.6g}]"
            )
        return arr.copy()

    def _require_open(self) -> None:
        if self._cid is None:
            raise WorldError("the twin world is closed")

    def _write_joints(self) -> None:
        """Make the current joints the arm's pose in pybullet: now with a GUI, else at the next read (:meth:`_sync`)."""
        self._written = None
        if self._eager_writes:
            self._sync()

    def _sync(self) -> None:
        """Write the current joints into pybullet if they are not there yet (before every read)."""
        q = self._q
        if self._written is not None and np.array_equal(self._written, q):
            return
        reset = self._p.resetJointState
        rid, cid = self.robot_id, self._cid
        for j, v in zip(self.joint_indices, q.tolist(), strict=True):
            reset(rid, j, v, physicsClientId=cid)
        self._written = q.copy()

    @property
    def q(self) -> np.ndarray:
        """Current joint angles (rad), a copy."""
        return self._q.copy()

    @property
    def target(self) -> np.ndarray:
        """Commanded joint angles the follower moves toward (rad), a copy."""
        return self._target.copy()

    def set_joint_state(self, q: npt.ArrayLike) -> None:
        """Teleport the arm to ``q`` (and make it the target): no velocity limit."""
        self._require_open()
        q = self._check_q(q, "joint state")
        self._q = q
        self._target = q.copy()
        self._write_joints()

    def command(self, q: npt.ArrayLike) -> None:
        """Set the follower's target; the arm gets there through :meth:`step`."""
        self._require_open()
        self._target = self._check_q(q, "joint command")

    def step(self, dt: float) -> np.ndarray:
        """Advance the follower by ``dt`` seconds; each joint moves at most ``speed limit * dt``.

        Returns the new joint angles (a copy).
        """
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite time in seconds, got {dt!r}")
        self._require_open()
        err = self._target - self._q
        if not err.any():
            return self._q.copy()
        lim = self.speed_limits_rad_s * dt
        # joints within reach land exactly on the target (q + (t - q) may round off it)
        self._q = np.where(np.abs(err) <= lim, self._target, self._q + np.copysign(lim, err))
        self._write_joints()
        return self._q.copy()

    @property
    def at_target(self) -> bool:
        return bool(np.array_equal(self._q, self._target))

    # ------------------------------------------------------------- read-back

    def tip(self) -> np.ndarray:
        """The tool tip in the base frame, from pybullet's forward kinematics of the URDF."""
        self._require_open()
        self._sync()
        st = self._p.getLinkState(
            self.robot_id, self.tip_link, computeForwardKinematics=True, physicsClientId=self._cid
        )
        return np.array(st[4], dtype=float)

    def link_pose(self, link_index: int) -> np.ndarray:
        """4x4 pose of a URDF link frame (pybullet link index) in the base frame."""
        self._require_open()
        self._sync()
        st = self._p.getLinkState(self.robot_id, link_index, computeForwardKinematics=True, physicsClientId=self._cid)
        T = np.eye(4)
        T[:3, :3] = np.array(self._p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        T[:3, 3] = st[4]
        return T

    # ------------------------------------------------------------- snapshot

    def render(self, width: int = 960, height: int = 720) -> np.ndarray:
        """An RGB image (height, width, 3) uint8 from the fixed snapshot camera (TinyRenderer).

        The tissue block and the kidney are drawn cut away (far walls only)
        so that the collecting system, stones and no-go structures show.
        """
        self._require_open()
        if not (isinstance(width, int) and isinstance(height, int) and 16 <= width <= 4096 and 16 <= height <= 4096):
            raise ValueError(f"image size must be integers within 16..4096, got {width}x{height}")
        self._sync()
        p, cid = self._p, self._cid
        swap = [(self.mesh_bodies[n], self._cutaways[n]) for n in self._cutaways]
        for full, cut in swap:
            p.resetBasePositionAndOrientation(full, _OFFSTAGE, [0, 0, 0, 1], physicsClientId=cid)
            p.resetBasePositionAndOrientation(cut, [0, 0, 0], [0, 0, 0, 1], physicsClientId=cid)
        try:
            view = p.computeViewMatrix(SNAPSHOT_EYE_M, SNAPSHOT_TARGET_M, [0.0, 0.0, 1.0], physicsClientId=cid)
            proj = p.computeProjectionMatrixFOV(SNAPSHOT_FOV_DEG, width / height, 0.01, 5.0, physicsClientId=cid)
            _, _, rgba, _, seg = p.getCameraImage(
                width,
                height,
                viewMatrix=view,
                projectionMatrix=proj,
                renderer=p.ER_TINY_RENDERER,
                lightDirection=[0.3, -0.5, 1.0],
                shadow=0,
                physicsClientId=cid,
            )
        finally:
            for full, cut in swap:
                p.resetBasePositionAndOrientation(cut, _OFFSTAGE, [0, 0, 0, 1], physicsClientId=cid)
                p.resetBasePositionAndOrientation(full, [0, 0, 0], [0, 0, 0, 1], physicsClientId=cid)
        img = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        self._last_segmentation = np.asarray(seg, dtype=np.int64).reshape(height, width)
        return img[:, :, :3].copy()

    def visible_pixels(self) -> dict[str, int]:
        """Pixels each scene mesh (by name) and the robot (``"robot"``) covered in the last render."""
        if getattr(self, "_last_segmentation", None) is None:
            raise WorldError("nothing rendered yet")
        body = self._last_segmentation & ((1 << 24) - 1)  # pybullet packs (link + 1) << 24 | body id
        body = np.where(self._last_segmentation < 0, -1, body)
        ids, counts = np.unique(body, return_counts=True)
        by_id = dict(zip(ids.tolist(), counts.tolist(), strict=True))
        out = {"robot": by_id.get(self.robot_id, 0)}
        for name, b in self.mesh_bodies.items():
            out[name] = by_id.get(b, 0) + by_id.get(self._cutaways.get(name, -2), 0)
        return out

    def snapshot(self, out_path: str | os.PathLike, width: int = 960, height: int = 720) -> Path:
        """Render (see :meth:`render`) and write a PNG to ``out_path``."""
        from PIL import Image

        out = Path(out_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(self.render(width, height)).save(out, format="PNG")
        return out

    # ------------------------------------------------------------- lifetime

    def close(self) -> None:
        if self._cid is not None:
            try:
                self._p.disconnect(physicsClientId=self._cid)
            except Exception:
                pass
            self._cid = None
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> TwinWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
