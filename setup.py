"""Build the optional C kernel of the IK loop (ik/_ckernel.c); everything else is in pyproject.toml.

``optional=True``: without a working C compiler the extension is skipped and
ik.rcm falls back to its pure-Python loop (same results, slower).
"""

import sys

from setuptools import Extension, setup

# No floating-point contraction (FMA): the kernel must round like the Python reference loop.
# -Wall -Wextra: it compiles clean (unit_tests/test_ik_ckernel.py adds -Werror, so a new warning fails).
_FLAGS = (
    [] if sys.platform == "win32" else ["-O2", "-std=c99", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra"]
)

setup(ext_modules=[Extension("ik._ckernel", sources=["ik/_ckernel.c"], extra_compile_args=_FLAGS, optional=True)])
