"""Who used the CPU over a window (twin.rig.cpu_seconds_by_process, busiest), as a lagging flood test says."""

from __future__ import annotations

import subprocess
import sys

import pytest

from twin.rig import busiest, cpu_seconds_by_process, wait_until

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads Linux /proc")

BURN = "import time\nwhile time.process_time() < 0.4: pass\n"  # 0.4 s of its own CPU, then it waits


def test_a_process_that_burned_cpu_in_the_window_is_named_with_its_seconds():
    before = cpu_seconds_by_process()
    child = subprocess.Popen([sys.executable, "-c", BURN + "input()"], stdin=subprocess.PIPE, text=True)
    try:
        wait_until(
            lambda: cpu_seconds_by_process().get(child.pid, ("", 0.0))[1] >= 0.3,
            30.0,
            "the child burned 0.3 s (of its 0.4)",
        )
        after = cpu_seconds_by_process()
    finally:
        child.communicate("\n", timeout=10)
    _, cpu = after[child.pid]
    assert cpu >= 0.3
    assert f"[{child.pid}]" in busiest(before, after, n=50)


def test_nothing_used_between_identical_snapshots_says_so():
    snap = {1: ("init", 5.0), 2: ("node", 1.0)}
    assert busiest(snap, snap) == "none measured"
    assert busiest(snap, {1: ("init", 5.0), 2: ("node", 1.5), 3: ("new", 0.25)}) == "node[2] 0.50 s, new[3] 0.25 s"
