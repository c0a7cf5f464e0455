"""A mock Meca500 R3 that the official ``mecademicpy`` client cannot tell from a robot.

A TCP server on 127.0.0.1 speaking the Meca500 text protocol as documented in
``shared/reference/meca500-protocol.md`` (verified against mecademicpy 3.0.3):
NUL-framed ASCII ``[code][payload]`` replies, the ``[3000]`` welcome advertising
firmware 10.3, the handshake replies, ``SyncCmdQueue``, ``[2007]`` status pushes on
every flag change, checkpoints (``[3030]``, ``[3040]`` for discarded ones), and the
real-time monitoring stream (2200/2201/2210/2212/2230) on the control port at the
configured interval.

Motion model: each joint moves toward its target under the Meca500 joint speed and
acceleration limits (``ik.params``), scaled by ``SetJointVel``/``SetJointAcc``, in
real time, ticked every ``tick_s``. Velocity mode (``MoveJointsVel``) holds the
commanded velocity for ``SetVelTimeout`` seconds and then decelerates to rest.
A target outside the joint limits (``ik.params.DEFAULT_LIMITS``, the one source of
truth) or an unreachable pose puts the mock in error exactly as the robot does:
the error code, ``[2007]`` with es=1 and pm=1, queue cleared with ``[3040]`` for
queued checkpoints, and every further motion command answered ``[1011]`` until
``ResetError``.

Timestamps are ``time.monotonic_ns() // 1000`` (microseconds since the machine
booted, like the robot's "since robot boot"), so a test on the same machine can
compare them with its own monotonic clock.

Fault injection at run time: :class:`Faults` (reply latency, dropped or frozen
monitoring), :meth:`MockMeca500.drop_connection`, :meth:`MockMeca500.inject_motion_error`,
:meth:`MockMeca500.inject_safety_stop`, ``refuse_connections``; a second control
connection while one is held is always refused with ``[3001]`` as on the robot. For a
mock in another process, :class:`FaultServer` exposes the same switches as one text
line per request on a loopback TCP port.

Layout:

- :mod:`.server`: :class:`MockMeca500`, the TCP server, its connection and threads.
- :mod:`.commands`: the command table (parsing, argument checks, replies).
- :mod:`.motion`: :class:`~.motion.SimulatedArm`, the robot's state, queue and motion.
- :mod:`.pose`: the flange pose of a joint configuration and the inverse (the mock's IK).
- :mod:`.faults`: :class:`Faults`, :class:`FaultServer`, :func:`fault_request` and
  :func:`fetch_motion_record`.
- :mod:`.node`: ``pcnl-twin mock-meca500``, the mock as a stand-alone process.
"""

from .faults import Faults, FaultServer, fault_request, fetch_motion_record
from .server import MockMeca500

__all__ = ["FaultServer", "Faults", "MockMeca500", "fault_request", "fetch_motion_record"]
