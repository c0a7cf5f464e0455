"""Twin-world benchmark: the cost of one follower step (the 1 kHz loop's share) and of reading
the tip back from pybullet, beside ik's forward kinematics of the tip, same run, same machine.

- ``step``: ``TwinWorld.step(0.001)`` while the arm moves toward a far target. The joints reach
  pybullet when it is next read (``TwinWorld`` writes lazily, at once only with a GUI), so this
  is the follower's own arithmetic;
- ``step_then_tip``: ``step`` then ``tip()`` while moving: the step's six joint writes and the read
  (what a loop that shows or reads the world each step pays);
- ``step_idle``: ``step`` at the target (nothing to write).
- ``tip_pybullet``: ``TwinWorld.tip()`` with nothing new to write (pybullet getLinkState with
  forward kinematics).
- ``tip_ik`` (the peer): ``Meca500.tip(q)``, a new q each call (the FK memo of
  ``ik.kinematics.cached_frame_poses`` never hits, as in a moving arm's stream).
"""

from __future__ import annotations

import time

import numpy as np

from bench.common import gc_paused, print_table, stats_us, write_result
from twin.scene import load_scene
from twin.world import TwinWorld

N = 20_000


def _time(fn, n: int) -> list[float]:
    out = []
    pc = time.perf_counter
    with gc_paused():
        for _ in range(n):
            t0 = pc()
            fn()
            out.append(pc() - t0)
    return out


def main(argv: list[str]) -> int:
    scene = load_scene()
    robot = scene.robot()
    with TwinWorld(scene) as w:
        far = scene.limits.upper_array * 0.9
        moving = []
        for _ in range(N // 500):  # 0.5 s of motion per chunk: no joint reaches the far target
            w.set_joint_state(scene.home_q)
            w.command(far)
            moving += _time(lambda: w.step(0.001), 500)
            assert not w.at_target, "the moving case must keep moving"
        read = []
        for _ in range(N // 500):

            def step_then_tip():
                w.step(0.001)
                w.tip()

            w.set_joint_state(scene.home_q)
            w.command(far)
            read += _time(step_then_tip, 500)
            assert not w.at_target, "the moving case must keep moving"
        w.set_joint_state(scene.home_q)
        idle = _time(lambda: w.step(0.001), N)
        tip_pb = _time(w.tip, N)
        home = np.asarray(scene.home_q, dtype=float)
        qs = iter([home + 1e-6 * i for i in range(N)])  # a new q each call
        tip_ik = _time(lambda: robot.tip(next(qs)), N)
    res = {
        "step": stats_us(moving),
        "step_then_tip": stats_us(read),
        "step_idle": stats_us(idle),
        "tip_pybullet": stats_us(tip_pb),
        "tip_ik": stats_us(tip_ik),
    }
    peer = res["tip_ik"]["median_us"]
    for k in ("step", "step_then_tip", "step_idle", "tip_pybullet"):
        res[k]["ratio_to_tip_ik"] = res[k]["median_us"] / peer
    rows = [[k, v["median_us"], v["p99_us"], v.get("ratio_to_tip_ik", 1.0)] for k, v in res.items()]
    print_table(f"twin world, {N} calls each", ["call", "median_us", "p99_us", "x tip_ik"], rows)
    path = write_result("world", res)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main([]))
