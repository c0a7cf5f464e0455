"""Where the product's files are: the data it ships and the user cache it writes.

The data is this package: the scene (``scene.toml``), the phantom meshes
(``phantom/*.stl``), the Meca500 URDF (``meca500/meca500.urdf``) and the default
demonstrations (``demos/*.csv``), found through :mod:`importlib.resources` wherever
pcnl-twin is installed. In an editable install this is the source tree, which the
generators (``python -m twin.assets_build``, ``assets/demos/make_demos.py``) rewrite::

    assets.path("scene.toml")      # the shipped file
    assets.cache_dir("fields")     # a folder of the user cache (not created here)

The cache is ``$PCNL_CACHE_DIR`` when that is set, else ``$XDG_CACHE_HOME/pcnl-twin``
when that is an absolute path, else ``~/.cache/pcnl-twin`` (the XDG base directory rule).
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path

CACHE_DIR_ENV = "PCNL_CACHE_DIR"
CACHE_FOLDER_NAME = "pcnl-twin"


class AssetsNotOnDiskError(RuntimeError):
    """The assets package is not a folder on disk (e.g. imported from a zip file)."""


def path(*parts: str) -> Path:
    """The path of a shipped file or folder, ``parts`` relative to this package (no parts: the package folder)."""
    root = files(__name__)
    if not isinstance(root, Path):
        raise AssetsNotOnDiskError(
            f"the pcnl-twin assets are not files on disk ({root!r}); "
            "install pcnl-twin with pip so that they are unpacked"
        )
    return root.joinpath(*parts)


def cache_dir(*parts: str) -> Path:
    """A folder of the user cache (module docstring), ``parts`` below its root; read from the
    environment at each call and not created."""
    override = os.environ.get(CACHE_DIR_ENV)
    if override:
        root = Path(override).expanduser()
    else:
        xdg = os.environ.get("XDG_CACHE_HOME", "")
        root = (Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache") / CACHE_FOLDER_NAME
    return root.joinpath(*parts)
