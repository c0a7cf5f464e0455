"""The twin live in a browser, on viser: ``TwinViewer`` (:mod:`twin.viewer.server`).

- :mod:`twin.viewer.server`: :class:`TwinViewer`, the viser server on 127.0.0.1, a non-blocking
  tick observer and a 30 Hz render thread;
- :mod:`twin.viewer.scene_view`: the 3-D scene (URDF robot, phantom meshes, demonstrations,
  trail, marks) and the camera presets;
- :mod:`twin.viewer.panel`: the side panel (stage, approvals, gate verdict, criteria, timeline);
- :mod:`twin.viewer.timeline`: the replay timeline's state;
- :mod:`twin.viewer.bus_source`: tick reports from a running system's bus, read-only
  (``pcnl-twin view --connect``).

viser is imported only when a viewer is built: importing this package costs nothing.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from twin.viewer.server import TwinViewer, ViewerError, ViewerStats

__all__ = ["TwinViewer", "ViewerError", "ViewerStats"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from twin.viewer import server

        return getattr(server, name)
    raise AttributeError(f"module 'twin.viewer' has no attribute {name!r}")
