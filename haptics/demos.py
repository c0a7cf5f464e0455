"""Expert demonstrations: recorded joint angles, their tool-tip paths, and re-sampling.

Paper section 3.1: a demonstration is recorded from the robot; its tool-tip positions
come from the forward kinematics with a rigid tool (eqs. 2-3, ``ik.Meca500.tip``); the
points are re-sampled evenly along each path, since uneven spacing over-weights slow
regions, and stacked into xi_d (eq. 19).

On-disk format (version :data:`DEMO_FORMAT_VERSION`), a small UTF-8 CSV::

    # pcnl-twin demonstration v1
    # name: stone_lower
    # tool_length_m: 0.15
    t_s,q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad
    0.000000000,-0.155796000000,...

The first line names the format and version; ``# key: value`` lines follow (``name`` and
``tool_length_m`` are required); then the column header and one row per sample. Column
order in the header is free, but all seven columns must be present. Time must increase
strictly; at least two samples; every value finite. :func:`load_demonstration` raises
:class:`DemoFormatError` naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
#: A file or folder name.
StrPath = str | os.PathLike[str]

DEMO_FORMAT_VERSION = 1
DEMO_MAGIC = "# pcnl-twin demonstration v"
COLUMNS = ("t_s", "q1_rad", "q2_rad", "q3_rad", "q4_rad", "q5_rad", "q6_rad")


class DemoFormatError(ValueError):
    """A demonstration file or array is malformed (the message names the file and why)."""


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One recorded demonstration: sample times (s), joint angles (rad, (M, 6)), tool length (m)."""

    name: str
    t_s: np.ndarray
    q_rad: np.ndarray
    tool_length_m: float
    source: str = "<memory>"

    def __post_init__(self) -> None:
        where = f"{self.source} ({self.name})" if self.name else self.source
        t = np.array(self.t_s, dtype=float)
        q = np.array(self.q_rad, dtype=float)
        if t.ndim != 1 or q.ndim != 2 or q.shape[1] != 6 or q.shape[0] != t.shape[0]:
            raise DemoFormatError(f"{where}: need t_s (M,) and q_rad (M, 6), got {t.shape} and {q.shape}")
        if t.shape[0] < 2:
            raise DemoFormatError(f"{where}: a demonstration needs at least two samples, got {t.shape[0]}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise DemoFormatError(f"{where}: NaN or inf in the samples")
        if np.any(np.diff(t) <= 0.0):
            bad = int(np.argmax(np.diff(t) <= 0.0))
            raise DemoFormatError(
                f"{where}: time must increase strictly; sample {bad + 1} at "
                f"{t[bad + 1]!r} s does not come after {t[bad]!r} s"
            )
        if not (
            isinstance(self.tool_length_m, (int, float))
            and math.isfinite(self.tool_length_m)
            and self.tool_length_m > 0
        ):
            raise DemoFormatError(f"{where}: tool_length_m must be a finite number > 0, got {self.tool_length_m!r}")
        if not isinstance(self.name, str) or not self.name.strip() or "\n" in self.name:
            raise DemoFormatError(f"{where}: the name must be a non-empty single-line string")
        t.setflags(write=False)
        q.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "tool_length_m", float(self.tool_length_m))

    @property
    def n_samples(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def checksum(self) -> str:
        """sha256 of the content (tool length, times, joint angles as little-endian float64),
        independent of how the file was formatted."""
        h = hashlib.sha256()
        h.update(f"pcnl-twin-demo-v{DEMO_FORMAT_VERSION}:{self.tool_length_m!r}:".encode())
        h.update(np.ascontiguousarray(self.t_s, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.q_rad, dtype="<f8").tobytes())
        return h.hexdigest()


def format_demonstration(demo: Demonstration) -> str:
    """The file text of ``demo`` (module docstring); floats with 12 decimals (q) and 9 (t)."""
    lines = [
        f"{DEMO_MAGIC}{DEMO_FORMAT_VERSION}",
        f"# name: {demo.name}",
        f"# tool_length_m: {demo.tool_length_m!r}",
        ",".join(COLUMNS),
    ]
    for t, q in zip(demo.t_s, demo.q_rad, strict=True):
        lines.append(f"{t:.9f}," + ",".join(f"{v:.12f}" for v in q))
    return "\n".join(lines) + "\n"


def save_demonstration(path: StrPath, demo: Demonstration) -> Path:
    """Write ``demo`` to ``path`` in the version-1 format."""
    out = Path(path)
    out.write_text(format_demonstration(demo), encoding="utf-8")
    return out


def parse_demonstration(text: str, source: str = "<text>") -> Demonstration:
    """Parse the file text of one demonstration; :class:`DemoFormatError` names ``source``."""
    lines = text.splitlines()
    if not lines or not lines[0].startswith(DEMO_MAGIC):
        raise DemoFormatError(
            f"{source}: not a pcnl-twin demonstration (the first line must be '{DEMO_MAGIC}{DEMO_FORMAT_VERSION}')"
        )
    version_text = lines[0][len(DEMO_MAGIC) :].strip()
    if version_text != str(DEMO_FORMAT_VERSION):
        raise DemoFormatError(
            f"{source}: demonstration format version {version_text!r}, this code reads version {DEMO_FORMAT_VERSION}"
        )
    meta: dict[str, str] = {}
    n = 1
    while n < len(lines) and lines[n].startswith("#"):
        key, sep, value = lines[n][1:].partition(":")
        if sep:
            meta[key.strip()] = value.strip()
        n += 1
    for key in ("name", "tool_length_m"):
        if key not in meta:
            raise DemoFormatError(f"{source}: missing the '# {key}: ...' header line")
    try:
        tool_length = float(meta["tool_length_m"])
    except ValueError:
        raise DemoFormatError(f"{source}: tool_length_m {meta['tool_length_m']!r} is not a number") from None
    if n >= len(lines):
        raise DemoFormatError(f"{source}: missing the column header line ({','.join(COLUMNS)})")
    header = [c.strip() for c in lines[n].split(",")]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DemoFormatError(f"{source}: missing columns {missing} in the header {header}")
    if len(set(header)) != len(header):
        raise DemoFormatError(f"{source}: duplicate columns in the header {header}")
    order = [header.index(c) for c in COLUMNS]
    rows = []
    for lineno, line in enumerate(lines[n + 1 :], start=n + 2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != len(header):
            raise DemoFormatError(f"{source}: line {lineno} has {len(fields)} fields, the header has {len(header)}")
        try:
            values = [float(fields[i]) for i in order]
        except ValueError:
            raise DemoFormatError(f"{source}: line {lineno} has a value that is not a number") from None
        if not all(math.isfinite(v) for v in values):
            raise DemoFormatError(f"{source}: line {lineno} has a NaN or infinite value")
        rows.append(values)
    arr = np.array(rows, dtype=float).reshape(-1, 7)
    return Demonstration(meta["name"], arr[:, 0], arr[:, 1:], tool_length, source=source)


def load_demonstration(path: StrPath) -> Demonstration:
    """Read one demonstration file (module docstring)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DemoFormatError(f"{path}: no such demonstration file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DemoFormatError(f"{path}: cannot read the demonstration file ({exc})") from None
    return parse_demonstration(text, source=str(path))


def load_demonstrations(paths: str | Path | Iterable[StrPath]) -> list[Demonstration]:
    """Read demonstration files; a directory stands for its ``*.csv`` files (sorted)."""
    out: list[Demonstration] = []
    for p in [paths] if isinstance(paths, (str, Path)) else paths:
        p = Path(p)
        if p.is_dir():
            files = sorted(p.glob("*.csv"))
            if not files:
                raise DemoFormatError(f"{p}: no demonstration (*.csv) files in this directory")
            out.extend(load_demonstration(f) for f in files)
        else:
            out.append(load_demonstration(p))
    if not out:
        raise DemoFormatError("no demonstration files given")
    return out


def tip_path(demo: Demonstration) -> FloatArray:
    """The tool-tip positions (M, 3) of ``demo`` by forward kinematics (eqs. 2-3)."""
    from ik import Meca500

    robot = Meca500(tool_length=demo.tool_length_m)
    return np.array([robot.tip(q) for q in demo.q_rad])


def arc_length(path: npt.ArrayLike) -> FloatArray:
    """Cumulative arc length (M,) of a polyline (M, 3), starting at 0."""
    p = np.asarray(path, dtype=float)
    seg = np.sqrt(np.sum(np.diff(p, axis=0) ** 2, axis=1))
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_path(path: npt.ArrayLike, spacing_m: float) -> FloatArray:
    """Points evenly spaced along a polyline (section 3.1: "re-sampled so that all of the
    points are evenly spread apart").

    The path of length L is cut into ``n = max(1, round(L / spacing_m))`` equal arcs, so
    the returned ``n + 1`` points include both ends and are ``L / n`` apart along the
    path (within half a spacing of ``spacing_m`` per path, exact for long paths).
    Repeated samples (the robot standing still) carry no length and no weight.
    """
    p = np.asarray(path, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"path must have shape (M, 3), got {p.shape}")
    if p.shape[0] < 2:
        raise ValueError(f"path needs at least two points, got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise ValueError("path must be finite (found NaN or inf)")
    if not (isinstance(spacing_m, (int, float)) and math.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"spacing_m must be a finite number > 0, got {spacing_m!r}")
    s = arc_length(p)
    total = float(s[-1])
    if total <= 0.0:
        raise ValueError("path has zero length (all samples at one point): nothing to re-sample")
    keep = np.concatenate([[True], np.diff(s) > 0.0])
    s, p = s[keep], p[keep]
    n = max(1, int(round(total / spacing_m)))
    targets = np.linspace(0.0, total, n + 1)
    return np.stack([np.interp(targets, s, p[:, c]) for c in range(3)], axis=1)
