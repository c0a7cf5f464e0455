"""Twin-world benchmark: the cost of one follower step (the 1 kHz loop's share) and of reading
the tip back from pybullet, beside ik's forward kinematics of the tip, same run, same machine.

- ``step``: ``TwinWorld.step(0.001)`` while the arm moves toward a far target (6 joints written).
- ``step_idle``: ``step`` at the target (nothing to write).
- ``tip_pybullet``: ``TwinWorld.tip()`` (pybullet getLinkState with forward kinematics).
- ``tip_ik`` (the peer): ``Meca500.tip(q)``.
"""

from __future__ import annotations

import time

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
        w.set_joint_state(scene.home_q)
        idle = _time(lambda: w.step(0.001), N)
        tip_pb = _time(w.tip, N)
        q = w.q
        tip_ik = _time(lambda: robot.tip(q), N)
    res = {
        "step": stats_us(moving),
        "step_idle": stats_us(idle),
        "tip_pybullet": stats_us(tip_pb),
        "tip_ik": stats_us(tip_ik),
    }
    peer = res["tip_ik"]["median_us"]
    for k in ("step", "step_idle", "tip_pybullet"):
        res[k]["ratio_to_tip_ik"] = res[k]["median_us"] / peer
    rows = [[k, v["median_us"], v["p99_us"], v.get("ratio_to_tip_ik", 1.0)] for k, v in res.items()]
    print_table(f"twin world, {N} calls each", ["call", "median_us", "p99_us", "x tip_ik"], rows)
    path = write_result("world", res)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main([]))
