"""Meca500 driver (mecademicpy <-> Zenoh) and the mock Meca500 robot.

- :mod:`drivers.meca500.controller`: pure P controller and motion supervisor (no I/O).
- :mod:`drivers.meca500.driver`: :class:`Meca500Driver`, the I/O shell.
- :mod:`drivers.meca500.mock`: :class:`MockMeca500`, the TCP mock robot
  (a package: server, commands, motion, pose, faults).
- :mod:`drivers.meca500.node` / :mod:`drivers.meca500.mock.node`: the CLI nodes.
"""
