"""Can the arm do the paper's task in a scene? (section 4.2 workspace criterion).

For each stone: from ``home_q`` the tip is brought to the port with the tool
vertical (phase 1, ``RcmSolver.solve_free``), then, with the RCM at the port,
the constrained IK (``RcmSolver.solve``) drives the tip to the stone centre
(phase 3). The access is feasible when the solve converges and

- the shaft crosses the kidney surface at >= ``min_surface_angle_rad`` (20 deg, the safety
  gate's default ``GateConfig.surface_angle_min_deg``),
- the shaft (from the frame-6 origin to the tip, tool diameter) touches no no-go mesh,
- no robot link nor the tool holder touches the table, the tissue block or the port
  (link 0 stands on the table and is exempt from the table check).

Collisions use python-fcl on the scene's trimesh meshes and the primitives of
:mod:`twin.robot_geometry`; this module is independent of the safety gate (it shares only
the gate's surface-angle limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import meshtools
from .gate import GateConfig
from .robot_geometry import LINK_SHAPES, tool_shapes
from .scene import Scene

MIN_SURFACE_ANGLE_RAD = math.radians(GateConfig().surface_angle_min_deg)


@dataclass(frozen=True)
class StoneAccess:
    """The outcome for one stone."""

    stone: str
    q: np.ndarray
    converged: bool
    tip_error_m: float
    rcm_error_m: float
    depth_m: float  # insertion depth, port to tip
    surface_angles_rad: tuple[float, ...]  # at every kidney-surface crossing of the shaft
    nogo_clearance_m: float  # shaft to the nearest no-go mesh
    link_clearance_m: float  # robot links/holder to the nearest of table, tissue, port
    nearest_link: str
    flange_height_above_skin_m: float

    def feasible(self, min_surface_angle_rad: float = MIN_SURFACE_ANGLE_RAD) -> bool:
        return (
            self.converged
            and self.tip_error_m < 1e-4
            and self.rcm_error_m < 1e-4
            and len(self.surface_angles_rad) > 0
            and min(self.surface_angles_rad) >= min_surface_angle_rad
            and self.nogo_clearance_m > 0.0
            and self.link_clearance_m > 0.0
        )


class _Obstacles:
    def __init__(self, scene: Scene):
        import fcl

        self.fcl = fcl
        self.nogo = {k: fcl.CollisionObject(meshtools.fcl_bvh(m.mesh)) for k, m in scene.nogo.items()}
        self.env = {
            k: fcl.CollisionObject(meshtools.fcl_bvh(scene.meshes[k].mesh))
            for k in ("table", scene.tissue.name, scene.port_mesh.name)
        }
        self.table = "table"
        holder, shaft = tool_shapes(scene.tool_length_m, scene.tool_diameter_m)
        self.shaft = shaft
        self.robot_shapes = LINK_SHAPES + (holder,)

    def _distance(self, geom, T, target) -> float:
        fcl = self.fcl
        obj = fcl.CollisionObject(geom, fcl.Transform(T[:3, :3], T[:3, 3]))
        if fcl.collide(obj, target, fcl.CollisionRequest(), fcl.CollisionResult()):
            return 0.0
        return float(fcl.distance(obj, target, fcl.DistanceRequest(), fcl.DistanceResult()))

    def shaft_clearance(self, frames) -> float:
        T = frames[self.shaft.link] @ self.shaft.transform
        g = self.shaft.fcl_geometry()
        return min(self._distance(g, T, o) for o in self.nogo.values())

    def link_clearance(self, frames) -> tuple[float, str]:
        best = (math.inf, "")
        for s in self.robot_shapes:
            T = frames[s.link] @ s.transform
            g = s.fcl_geometry()
            for k, o in self.env.items():
                if s.link == 0 and k == self.table:
                    continue
                d = self._distance(g, T, o)
                if d < best[0]:
                    best = (d, f"{s.name}/{k}")
        return best


def check_stone_access(scene: Scene, solver=None) -> list[StoneAccess]:
    """Solve and check the access to every stone of ``scene`` (see the module docstring)."""
    from ik import RcmSolver

    robot = scene.robot()
    solver = solver if solver is not None else RcmSolver(robot, limits=scene.limits)
    obstacles = _Obstacles(scene)
    port = scene.port.center_m
    at_port = solver.solve_free(port, scene.home_q)
    if not at_port.converged:
        raise RuntimeError(f"cannot bring the tip to the port {port.tolist()} from home_q")
    skin_z = float(scene.tissue.mesh.bounds[1, 2])
    out = []
    for name, center in scene.stone_centers.items():
        r = solver.solve(center, port, at_port.q)
        frames = robot.frames(r.q)
        root = frames[6][:3, 3]
        tip = robot.tip(r.q)
        axis = robot.tool_axis(r.q)
        crossings = meshtools.segment_crossings(scene.kidney.mesh, root, tip)
        angles = tuple(meshtools.surface_angle_rad(axis, c.normal) for c in crossings)
        link_d, link_name = obstacles.link_clearance(frames)
        out.append(
            StoneAccess(
                stone=name,
                q=r.q,
                converged=r.converged,
                tip_error_m=r.tip_error,
                rcm_error_m=r.rcm_error,
                depth_m=float(np.linalg.norm(center - port)),
                surface_angles_rad=angles,
                nogo_clearance_m=obstacles.shaft_clearance(frames),
                link_clearance_m=link_d,
                nearest_link=link_name,
                flange_height_above_skin_m=float(root[2] - skin_z),
            )
        )
    return out
