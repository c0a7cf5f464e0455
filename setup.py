"""Build the optional C extensions; everything else is in pyproject.toml.

- ik._ckernel (ik/_ckernel.c): the IK loop. Without it ik.rcm runs its pure-Python loop (same results, slower).
- drivers.meca500._sendguard (drivers/meca500/_sendguard.c): a velocity command's deadline check and its
  write in one call. Without it the check is made in Python just before the write (a wider gap for a frozen
  process; drivers/meca500/send_guard.py).

``optional=True``: without a working C compiler an extension is skipped and its fallback is used.
"""

import sys

from setuptools import Extension, setup

# No floating-point contraction (FMA): the kernel must round like the Python reference loop.
# -Wall -Wextra: it compiles clean (unit_tests/test_ik_ckernel.py adds -Werror, so a new warning fails).
_FLAGS = (
    [] if sys.platform == "win32" else ["-O2", "-std=c99", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra"]
)

setup(
    ext_modules=[
        Extension("ik._ckernel", sources=["ik/_ckernel.c"], extra_compile_args=_FLAGS, optional=True),
        Extension(
            "drivers.meca500._sendguard",
            sources=["drivers/meca500/_sendguard.c"],
            extra_compile_args=_FLAGS,
            optional=True,
        ),
    ]
)
