"""Haptic assistance from expert demonstrations (paper section 3, eqs. 19-25).

Pure numerics (numpy, scipy's KD-tree), no devices, no middleware, no scene I/O:

- :class:`PotentialField` (``haptics.field``): the exact field, its analytic gradient,
  the bounded force; ``PotentialField.from_demonstrations(demos, scene_or_geometry)``.
- ``haptics.demos``: the demonstration file format, tip paths, arc-length re-sampling.
- ``haptics.profile``: the stiffness profile (funnel, port/tissue, kidney tube, pull).
- ``haptics.baked``: the baked field on its grid and its 1 kHz trilinear lookup
  ``BakedField.force_xyz``.
- ``haptics.bake``: baking a field on a grid (``bake_field``, with a ``progress`` callback).
- ``haptics.field_file``: the field file (``save_field``, ``load_field``, format version,
  ``content_hash``).
- ``haptics.defaults.default_field(scene)``: the default field, baked once and cached.
"""

from .bake import bake_field
from .baked import BakedField, GridSpec
from .demos import DemoFormatError, Demonstration, load_demonstration, load_demonstrations, resample_path, tip_path
from .field import FALCON_MAX_FORCE_N, FieldInputError, PotentialField, saturate
from .field_file import FieldFileError, load_field, save_field
from .profile import FieldGeometry, StiffnessProfile, geometry_from_scene

__all__ = [
    "BakedField",
    "FieldFileError",
    "GridSpec",
    "bake_field",
    "load_field",
    "save_field",
    "DemoFormatError",
    "Demonstration",
    "load_demonstration",
    "load_demonstrations",
    "resample_path",
    "tip_path",
    "FALCON_MAX_FORCE_N",
    "FieldInputError",
    "PotentialField",
    "saturate",
    "FieldGeometry",
    "StiffnessProfile",
    "geometry_from_scene",
]
