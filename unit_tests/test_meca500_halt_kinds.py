"""The Meca500 driver halts the arm only with the names of ``HALT_KINDS`` (one list, which the fault matrix reads)."""

from __future__ import annotations

import ast
from pathlib import Path

import drivers.meca500 as pkg
from drivers.meca500.controller import HALT_KINDS

HALTING_CALLS = ("halt", "_fault")  # MotionSupervisor.halt and the driver's _fault, which calls it


def _halt_kinds_in_source() -> dict[str, set[str]]:
    """The first argument of every halting call in the package's modules: a string constant, or the
    parameter ``kind`` inside the halting functions themselves (they pass their own on)."""
    found: dict[str, set[str]] = {}
    for path in sorted(Path(pkg.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
                continue
            if node.func.attr not in HALTING_CALLS or not node.args:
                continue
            first = node.args[0]
            name = first.value if isinstance(first, ast.Constant) else ast.unparse(first)
            found.setdefault(str(name), set()).add(path.name)
    return found


def test_every_halt_of_the_driver_uses_a_name_of_halt_kinds_and_every_name_is_used():
    found = _halt_kinds_in_source()
    passed_on = {k for k in found if k == "kind"}  # _fault(kind, ...) -> halt(kind, ...)
    literal = set(found) - passed_on
    assert literal - HALT_KINDS == set(), f"halts not in HALT_KINDS: {literal - HALT_KINDS}"
    assert HALT_KINDS - literal == set(), f"HALT_KINDS never used: {HALT_KINDS - literal}"


def test_the_fault_matrix_names_a_stop_by_the_drivers_own_list():
    from twin import faults

    assert faults._DRIVER_STOPS is HALT_KINDS
