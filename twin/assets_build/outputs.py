"""The set of generated asset files and how to compare them with the committed ones."""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np

import assets

from . import phantom

#: The assets package folder: the source tree's ``assets/`` in an editable install.
ASSETS_DIR = assets.path()
PHANTOM_DIR = ASSETS_DIR / "phantom"
URDF_PATH = ASSETS_DIR / "meca500" / "meca500.urdf"


def phantom_files(scene_path=None) -> dict[Path, bytes]:
    """Binary STL bytes of every phantom mesh (the collar from the scene's port), by output path."""
    return {
        PHANTOM_DIR / f"{name}.stl": cast(bytes, mesh.export(file_type="stl"))  # binary STL: bytes
        for name, mesh in phantom.build_phantom(scene_path).items()
    }


def urdf_files(scene_path=None) -> dict[Path, bytes]:
    from . import urdf

    return {URDF_PATH: urdf.build_urdf_for_scene(scene_path).encode("utf-8")}


def generate(scene_path=None) -> dict[Path, bytes]:
    out = phantom_files(scene_path)
    out.update(urdf_files(scene_path))
    return out


def stl_triangles(data: bytes) -> np.ndarray:
    """(F, 12) float32 records (normal, 3 vertices) of a binary STL."""
    n = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
    rec = np.dtype([("v", "<f4", (12,)), ("attr", "<u2")])
    if len(data) != 84 + n * rec.itemsize:
        raise ValueError("not a binary STL of the expected size")
    return np.frombuffer(data, dtype=rec, count=n, offset=84)["v"]


def same_content(path: Path, data: bytes, atol: float = 1e-7) -> bool:
    """Equal files: byte-equal, or for STL the same triangles within ``atol`` (float rounding)."""
    old = path.read_bytes()
    if old == data:
        return True
    if path.suffix.lower() == ".stl":
        try:
            a, b = stl_triangles(old), stl_triangles(data)
        except ValueError:
            return False
        return a.shape == b.shape and bool(np.allclose(a, b, rtol=0.0, atol=atol))
    return False
