"""The safety gate: no command reaches the arm unless the twin has checked it.

``SafetyGate(scene).check(q_from, q_to, rcm_point=None)`` judges one joint-space step and
returns a :class:`Verdict`. In shadow mode every command for the live Meca500 passes
through it, so it is **fail-closed**: bad input gives a ``BAD_INPUT`` verdict, any internal
error gives an ``INTERNAL_ERROR`` verdict with the error's text, and nothing ever raises
into the caller's loop or says ``ok`` by default.

Checks, on every sub-sample of the step (see "Swept motion" below):

1. ``JOINT_LIMIT``: every joint inside the scene's active limits (``ik.params``, Table 2);
   ``JOINT_SPEED``: every joint step within ``ik.params.JOINT_SPEED_LIMITS_RAD_S`` times
   the command period (default 1 ms).
2. ``COLLISION_TABLE``, ``COLLISION_PHANTOM``, ``COLLISION_SELF``: the link shapes of
   ``twin.robot_geometry`` and the tool holder clear of the table, the phantom (tissue block
   and the port collar's mesh) and each other (pairs not in ``robot_geometry.ADJACENT_PAIRS``; the
   shaft is also checked against the forearm and wrist) by ``link_margin_m`` /
   ``self_margin_m``. The tool shaft is checked against the table too. Links 0 and 1 are not
   checked against the table: link 0 is bolted to it and link 1 only turns about the
   vertical axis above it, so their distance to it never changes.
   ``COLLISION_PORT``: the tool shaft (a cylinder of the tool's radius with a flat tip) never
   enters the material of the port collar (``scene.port_mesh``): only the sheath bore of
   radius ``port.radius_m`` is free. This holds whether or not the rcm is engaged. The collar
   is judged as the round tube around ``port.axis`` it models (inner radius ``port.radius_m``,
   outer radius and height from its mesh; ``geometry.CollarTube``), exactly
   (``geometry.CollarCheck``: the shaft's largest distance from the port axis within the
   collar's height against the bore radius, from the two end rims and the two slab cuts of its
   side; and, where the shaft reaches beyond the outer radius, a boolean test against the
   collar's outer cylinder). No margin: touching the wall is not entering it.
3. ``COLLISION_NOGO:<name>``: the shaft (a cylinder, inflated by ``nogo_margin_m``) never
   touches a no-go structure.
4. ``TOOL_OUTSIDE_PORT``: the shaft may enter the phantom (cross the tissue surface, or
   touch it) only through the port's free bore (sheath inner radius minus the shaft
   radius). This holds whether or not the rcm is engaged.
5. ``SURFACE_ANGLE``: where the centre line enters the kidney surface, the angle between
   the tool axis and the surface plane (90 deg = perpendicular; from the normal of the
   crossed triangle) is at least ``surface_angle_min_deg`` (20 deg, paper section 4.2).
6. ``TIP_OUTSIDE_ALLOWED``: the tip stays in the allowed region: in air above the phantom,
   in the tissue block, in the kidney on the way in, or in the collecting system; never
   beyond a far wall. Walking the centre line from the frame-6 end (outside) to the tip,
   the crossings of the tissue, kidney and collecting-system surfaces may only *enter*;
   an exit means the tip has passed through that structure's far wall. (This is the
   inside/outside "contains" test by parity, made exact and cheap by reusing the crossings.)
7. ``RCM_DRIFT``: with ``rcm_point`` given, the rcm lies within ``rcm_tolerance_m`` (1 mm) of
   the shaft's centre-line segment.

Swept motion (no tunnelling). Between sub-samples every point of the robot moves at most
``D = sum_i R_i |dq_i| / N``, where ``R_i`` bounds the distance of any robot point from
joint ``i``'s axis (the sum of the MDH link spans after joint ``i`` plus the farthest shape
on the chain, the tool tip included): a point's velocity is ``sum_i dq_i z_i x (p - o_i)``.
The gate picks ``N = ceil(D_step / delta)`` with ``delta = (t_min / 2 + r_shaft) / 2``,
``t_min`` the thinnest structure the shaft is checked against (the no-go structures and the
table estimated from their meshes, e.g. the 4 mm pleura, and the port collar's height or wall,
3 mm in the default scene) and ``r_shaft`` the shaft radius. A shaft passing *through* a
structure must carry a centre-line point across its mid-surface, where it is ``t/2`` deep;
the next sub-sample is at most ``delta`` away, so that point is still ``t/2 - delta >= -r``
from inside, i.e. the shaft overlaps the structure by at least
``t/2 + r - delta = delta > 0`` there and the collision is caught. More generally, any
intermediate shaft penetration deeper than ``delta - nogo_margin_m`` (``delta`` for the port
collar, judged without a margin) is seen at the next sub-sample. The samples are at
s = k/N, k = 1..N: the start ``q_from`` is the state the robot is already in (the previous
accepted command), so a retreat out of a bad state is not blocked by that state. The same
bound covers the links (thicker than the shaft) against the table and the phantom (thicker
than ``t_min``).

``min_clearance_m``: the smallest distance between the shaft and any no-go structure over
the checked sub-samples, computed exactly (fcl distance on the shaft cylinder) only for
structures within ``clearance_horizon_m`` (found by one boolean collide with a shaft
inflated by the horizon, then per-structure AABB bounds); when nothing is that near the
value is ``clearance_horizon_m`` itself, meaning "at least this". 0.0 on contact.

Exact shortcuts (no verdict changes; ``SafetyGate(scene, reference=True)`` takes none of them and
is kept as the slower reference the differential tests ``unit_tests/test_gate_differential.py`` and
``bench/bench_gate.py`` compare with). A pair is handed to fcl only if no cheaper bound proves it
more than 1 um apart (fcl's own tolerances stay its business): beyond the bounding spheres and axis
capsules, ``parts.solid_segment_gap`` bounds the distance from a part's axis capsule (or the shaft)
to a box or a cylinder exactly; the no-go query is skipped when the shaft's horizon capsule misses
every structure's own box. And the robot's contact checks (table, phantom, self, shaft against the
links) depend on q alone: when every pair at a configuration q* was proved apart by at least m*, a
configuration q with ``2 sum_i R_i |q_i - q*_i| + 1 um < m*`` (the swept-motion bound below) needs
none of them (``SafetyGate._robot_contacts``).

Known limits (by design, say so to users): the gate is stateless, so ``q_from`` must be the
robot's real state or the last approved command; the region rule judges each sub-sample's
shaft line, so a *lateral* sweep of the tip through kidney tissue (e.g. from one calyx into
another through the septum) is not rejected as long as no wall is crossed behind the tip;
a gate instance is not thread-safe (it moves its fcl objects): use one per thread.

Layout: ``types`` (verdicts, reason codes, :class:`GateConfig`), ``core`` (:class:`SafetyGate`,
one method per check above), ``parts`` (the robot's shapes as inflated fcl objects with their
broad-phase bounds), ``geometry`` (surface crossings, the port collar, distances and gaps),
``kin`` (the cached scalar kinematics). Other code imports the names below from ``twin.gate``;
the modules are its internals.
"""

from .core import SafetyGate
from .types import CODES, GateConfig, GateConfigError, LimitResult, Reason, Verdict

__all__ = ["SafetyGate", "GateConfig", "GateConfigError", "Verdict", "Reason", "LimitResult", "CODES"]
