"""Every benchmark module imports and has a ``main`` (``make bench`` is not run by CI, so a bench
whose imports rot would otherwise be found only by the next person who runs it)."""

from __future__ import annotations

import importlib

import pytest

from bench.__main__ import available


def test_there_are_benchmarks():
    assert {"gate", "ik", "faults", "recording", "viewer", "network", "session_overhead", "haptics"} <= set(available())


@pytest.mark.parametrize("name", available())
def test_each_benchmark_imports_and_has_a_main(name):
    module = importlib.import_module(f"bench.bench_{name}")
    assert callable(getattr(module, "main", None)), f"bench/bench_{name}.py has no main()"
