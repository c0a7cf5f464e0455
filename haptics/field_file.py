"""The baked field file: one ``.npz`` with a format name and version, and its content hash.

File format (read with ``allow_pickle=False``): ``format`` = ``"pcnl-twin-field"``,
``version`` = :data:`FIELD_FORMAT_VERSION`, the grid (``origin_m``, ``spacing_m``,
``shape``, ``values`` float32 (nx, ny, nz, C), C = 3 force channels plus a ``Dbar``
channel when the damping is not uniform, ``damping_uniform`` = Dbar or NaN),
``max_force_n``, ``truncation_ratio``, the field's per-point parameters (``points``,
``stiffness``, ``sigma``, ``phi0``, ``damping``), the demonstration names and sha256
checksums, and ``params_json`` (the build parameters).

:func:`content_hash` names what a file holds before it is baked: a sha256 over the
demonstration checksums, the build and bake parameters, the grid, the format version and
:data:`haptics.bake.BAKE_ALGORITHM_VERSION`, so that a cache keyed by it
(:func:`haptics.defaults.default_field`) rebakes whenever any of them changes.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .bake import BAKE_ALGORITHM_VERSION, truncation_log_cutoff
from .baked import BakedField, GridSpec
from .demos import StrPath
from .field import FieldInputError, PotentialField

FIELD_FORMAT_NAME = "pcnl-twin-field"
FIELD_FORMAT_VERSION = 1


class FieldFileError(ValueError):
    """A field file is missing, unreadable, of another format/version, or inconsistent."""


def _hash(
    demo_checksums: Sequence[str], params: Mapping[str, Any], points: npt.ArrayLike, grid: GridSpec, ratio: float
) -> str:
    doc = {
        "format_version": FIELD_FORMAT_VERSION,
        "bake_algorithm": BAKE_ALGORITHM_VERSION,
        "demo_checksums": list(demo_checksums),
        "params": dict(params),
        "grid": [list(grid.origin_m), grid.spacing_m, list(grid.shape)],
        "truncation_ratio": ratio,
        "points_sha256": hashlib.sha256(np.ascontiguousarray(points, dtype="<f8").tobytes()).hexdigest(),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def content_hash(field: PotentialField, grid: GridSpec, truncation_ratio: float) -> str:
    """sha256 (hex) over what determines the baked file of ``field`` on ``grid`` (module docstring)."""
    prov = field.provenance
    return _hash(prov.get("demo_checksums", ()), prov.get("params", {}), field.points, grid, truncation_ratio)


def baked_content_hash(baked: BakedField) -> str:
    """The :func:`content_hash` of a baked field, from what the field itself holds (pure, no I/O).

    The same value whether ``baked`` was just baked or read back with :func:`load_field` (which
    keeps the demonstration checksums, the parameters, the points and the grid): how the twin
    names its field to the Falcon driver and how the driver checks the file it loaded. It covers
    what the values were baked from, not the baked values themselves. Raises
    :class:`FieldInputError` for a field without its :class:`PotentialField`."""
    if baked.field is None:
        raise FieldInputError("a baked field without its PotentialField (points, parameters) has no content hash")
    return _hash(baked.demo_checksums, baked.params, baked.field.points, baked.grid, baked.truncation_ratio)


_REQUIRED = (
    "format",
    "version",
    "origin_m",
    "spacing_m",
    "shape",
    "values",
    "damping_uniform",
    "max_force_n",
    "truncation_ratio",
    "points",
    "stiffness",
    "sigma",
    "phi0",
    "damping",
    "demo_names",
    "demo_checksums",
    "params_json",
)


def save_field(path: StrPath, baked: BakedField) -> Path:
    """Write ``baked`` as one ``.npz`` (format in the module docstring); returns the path.

    The file is written to a temporary name and renamed, so a reader never sees half a file.
    """
    out = Path(path)
    if baked.field is None:
        raise FieldInputError("only a field baked from a PotentialField (with its parameters) can be saved")
    f = baked.field
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(
            fh,
            format=np.array(FIELD_FORMAT_NAME),
            version=np.array(FIELD_FORMAT_VERSION),
            origin_m=np.asarray(baked.grid.origin_m, dtype=float),
            spacing_m=np.array(baked.grid.spacing_m),
            shape=np.asarray(baked.grid.shape, dtype=np.int64),
            values=baked.values,
            damping_uniform=np.array(baked.damping_uniform),
            max_force_n=np.array(baked.max_force_n),
            truncation_ratio=np.array(baked.truncation_ratio),
            points=f.points,
            stiffness=f.stiffness,
            sigma=f.sigma,
            phi0=f.phi0,
            damping=f.damping,
            demo_names=np.asarray(baked.demo_names, dtype=str).reshape(-1),
            demo_checksums=np.asarray(baked.demo_checksums, dtype=str).reshape(-1),
            params_json=np.array(json.dumps(baked.params, sort_keys=True)),
        )
    os.replace(tmp, out)
    return out


def load_field(path: StrPath) -> BakedField:
    """Read a field file written by :func:`save_field`; :class:`FieldFileError` names the
    file and what is wrong (missing, not an npz, damaged, other format or version, bad
    contents). Nothing else escapes: a damaged file is never half-loaded."""
    path = Path(path)
    if not path.exists():
        raise FieldFileError(f"{path}: no such field file")
    try:
        # our own file object: np.load leaks the one it opens when the zip is damaged
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
            files = list(data.files)
            if "format" in files and str(data["format"]) != FIELD_FORMAT_NAME:
                raise FieldFileError(f"{path}: format is {str(data['format'])!r}, expected {FIELD_FORMAT_NAME!r}")
            missing = [k for k in _REQUIRED if k not in files]
            if missing:
                raise FieldFileError(f"{path}: missing entries {missing}")
            content = {k: data[k] for k in _REQUIRED}
    except FieldFileError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError...
        raise FieldFileError(f"{path}: not a readable .npz field file ({type(exc).__name__}: {exc})") from None
    try:
        version = int(content["version"])
    except (TypeError, ValueError) as exc:
        raise FieldFileError(f"{path}: unreadable format version ({exc})") from None
    if version != FIELD_FORMAT_VERSION:
        raise FieldFileError(
            f"{path}: field format version {version}, this code reads version "
            f"{FIELD_FORMAT_VERSION}; rebuild it with `pcnl-twin field build`"
        )
    try:
        field = PotentialField(
            content["points"],
            content["stiffness"],
            content["sigma"],
            content["phi0"],
            content["damping"],
            max_force_n=float(content["max_force_n"]),
        )
        shape = tuple(int(v) for v in content["shape"])
        if len(shape) != 3:
            raise FieldInputError(f"shape must have 3 entries, got {shape}")
        origin = tuple(float(v) for v in content["origin_m"])
        if len(origin) != 3:
            raise FieldInputError("grid origin and spacing must be finite, spacing > 0")
        grid = GridSpec(origin, float(content["spacing_m"]), shape)
        if not (math.isfinite(grid.spacing_m) and grid.spacing_m > 0) or not all(
            math.isfinite(v) for v in grid.origin_m
        ):
            raise FieldInputError("grid origin and spacing must be finite, spacing > 0")
        ratio = float(content["truncation_ratio"])
        truncation_log_cutoff(ratio)
        params = json.loads(str(content["params_json"]))
        if not isinstance(params, dict):
            raise FieldInputError("params_json must hold a JSON object")
        return BakedField(
            grid,
            content["values"],
            float(content["damping_uniform"]),
            float(content["max_force_n"]),
            field=field,
            truncation_ratio=ratio,
            demo_names=tuple(str(s) for s in np.atleast_1d(content["demo_names"])),
            demo_checksums=tuple(str(s) for s in np.atleast_1d(content["demo_checksums"])),
            params=params,
        )
    except (FieldInputError, ValueError, TypeError, OverflowError) as exc:
        raise FieldFileError(f"{path}: inconsistent field file: {exc}") from None
