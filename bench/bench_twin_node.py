"""Twin node benchmark: per-tick compute and Falcon-to-approval latency, beside a raw Zenoh round trip.

Rig (loopback Zenoh, each its own process): ``pcnl-twin twin-node`` (500 Hz, haptics on) and an
echo process (``python -m bench.bench_twin_node --echo ENDPOINT``); this process listens, plays
the Falcon (FalconState at 1 kHz, homed, stamped with CLOCK_MONOTONIC at publish) and a perfect
arm (RobotState at 500 Hz equal to the last approved command, starting at the scene's home pose,
so the twin goes straight to teleoperation).

1. Latency: with the tip settled on the grip target (approvals constant), the target jumps by
   5 mm; latency = arrival (in this process) of the first approval that moves (|dq| > 1e-6 rad)
   minus the ``t_mono_ns`` of the first FalconState carrying the new target. Also reported: the
   same up to the approval's own stamp (the twin's publish time). Both processes share
   CLOCK_MONOTONIC.
2. Peer, measured in the same run and at the same time: the raw Zenoh round trip of a record
   of the same size to the echo process and back (ping at 100 Hz in a thread while 1 runs).
3. Per-tick compute of the twin (teleop + gate + field + encode/publish), from the node's own
   ``--stats-json`` (every tick of the run, median and p99), and the part of it spent in the
   approval's publish call (the Zenoh put: after the loop's idle wait it wakes the transport's
   sender, and other threads of the process may take the GIL while it runs).

Variants, one after the other in the same run (same machine, same load as far as that goes): the
twin node as it runs by default (event-driven: a Falcon sample wakes its loop), and with
``--clock-only`` (it ticks on its 500 Hz clock only, as before the event-driven path), each with its
own raw round trip measured beside it. ``--baseline-tree DIR`` adds a third: the twin node of another
source tree (e.g. ``git archive HEAD | tar -x -C DIR``: the code before a change), run from there.
The top-level figures are the default variant's; ``variants`` holds all of them and
``ratio_event_to_clock_median`` compares the two latencies.

Writes ``bench/results/twin_node.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from twin.rig import free_tcp_port, wait_until

REPO = Path(__file__).resolve().parents[1]
N_STEPS = 40
STEP_M = 0.005


def _echo(endpoint: str, prefix: str) -> int:
    from drivers.bus import ZenohBus

    bus = ZenohBus(connect=[endpoint])
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    bus.subscribe(f"{prefix}/bench/ping", lambda b: bus.publish(f"{prefix}/bench/pong", b))
    stop.wait(120.0)
    bus.close()
    return 0


def _wait(pred, what: str, timeout_s: float = 30.0):
    return wait_until(pred, timeout_s, what, poll_s=0.002)


def run_bench(twin_args: tuple[str, ...] = (), cwd: Path = REPO) -> dict:
    from bench.common import stats_us
    from drivers.auth import write_key_file
    from drivers.bus import ZenohBus
    from drivers.falcon.mapping import DEFAULT_MAPPING
    from drivers.wire import ApprovedCommand, Decoder, Encoder, FalconState, Keys, RobotFlags, RobotState
    from twin.scene import load_scene

    scene = load_scene()
    robot = scene.robot()
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys(f"benchtwin{port}")
    bus = ZenohBus(listen=[endpoint])
    tmp = Path(tempfile.mkdtemp(prefix="bench-twin-node-"))
    stats_path = tmp / "stats.json"
    key = write_key_file(tmp / "deploy.key")
    env = dict(os.environ, PYTHONUNBUFFERED="1", PCNL_KEY_FILE=str(tmp / "deploy.key"))
    twin_log, echo_log = open(tmp / "twin.log", "wb"), open(tmp / "echo.log", "wb")
    twin = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "twin.cli",
            "twin-node",
            "--connect",
            endpoint,
            "--prefix",
            keys.prefix,
            "--rate-hz",
            "500",
            "--stats-json",
            str(stats_path),
            "--sessions-dir",
            str(tmp / "sessions"),
            *twin_args,
        ],
        cwd=cwd,
        env=env,
        stdout=twin_log,
        stderr=subprocess.STDOUT,
    )
    echo = subprocess.Popen(
        [sys.executable, "-m", "bench.bench_twin_node", "--echo", endpoint, "--prefix", keys.prefix],
        cwd=REPO,
        env=env,
        stdout=echo_log,
        stderr=subprocess.STDOUT,
    )
    lock = threading.Lock()
    approvals: list[tuple[int, int, tuple]] = []  # (arrival ns, stamp ns, q)
    pongs: dict[int, int] = {}
    dec = Decoder(ApprovedCommand, key)

    def on_approved(b: bytes) -> None:
        t = time.monotonic_ns()
        rec = dec.decode(b)
        if rec is not None:
            if rec.message.action != 1:
                return  # a STOP (before the streams are fresh): not an approval to time
            with lock:
                approvals.append((t, rec.t_mono_ns, rec.message.q))

    def on_pong(b: bytes) -> None:
        t = time.monotonic_ns()
        with lock:
            pongs[int.from_bytes(b[:8], "little")] = t

    bus.subscribe(keys.approved_command, on_approved)
    bus.subscribe(f"{keys.prefix}/bench/pong", on_pong)
    stop = threading.Event()
    target = {"p": robot.tip(scene.home_q).copy(), "first_stamp": None, "gen": 0, "stamped_gen": -1}
    falcon_enc, robot_enc = Encoder("falcon-driver", key), Encoder("meca500-driver", key)
    flags = int(
        RobotFlags.CONNECTED | RobotFlags.ACTIVATED | RobotFlags.HOMED | RobotFlags.MOTION_ENABLED | RobotFlags.ARMED
    )

    def falcon_loop() -> None:
        next_t = time.monotonic()
        while not stop.is_set():
            with lock:
                p, gen = target["p"].copy(), target["gen"]
            msg = FalconState(
                tuple(DEFAULT_MAPPING.to_device(p)), tuple(float(v) for v in p), (0.0, 0.0, 0.0), 0, 0, 0, 7
            )
            t = time.monotonic_ns()
            bus.publish(keys.falcon_state, falcon_enc.encode(msg, t))
            with lock:
                if target["stamped_gen"] != gen:
                    target["stamped_gen"], target["first_stamp"] = gen, t
            next_t += 0.001
            stop.wait(max(0.0, next_t - time.monotonic()))

    def arm_loop() -> None:
        next_t = time.monotonic()
        while not stop.is_set():
            with lock:
                q = approvals[-1][2] if approvals else tuple(float(v) for v in scene.home_q)
            bus.publish(keys.robot_state, robot_enc.encode(RobotState(time.monotonic(), q, (0.0,) * 6, flags)))
            next_t += 0.002
            stop.wait(max(0.0, next_t - time.monotonic()))

    rtts: list[float] = []

    def ping_loop() -> None:
        pad = bytes(len(Encoder("ping", key).encode(ApprovedCommand((0.0,) * 6))) - 8)
        k = 0
        while not stop.is_set():
            k += 1
            t = time.monotonic_ns()
            bus.publish(f"{keys.prefix}/bench/ping", k.to_bytes(8, "little") + pad)
            stop.wait(0.01)
            with lock:
                got = pongs.pop(k, None)
            if got is not None:
                rtts.append((got - t) * 1e-9)

    threads = [threading.Thread(target=f, daemon=True) for f in (falcon_loop, arm_loop)]
    for th in threads:
        th.start()
    lat_recv, lat_stamp = [], []
    try:
        _wait(lambda: len(approvals) > 50, "approvals from the twin node", 60.0)
        pinger = threading.Thread(target=ping_loop, daemon=True)
        pinger.start()
        threads.append(pinger)
        base = robot.tip(scene.home_q).copy()
        for i in range(N_STEPS):

            def settled():
                with lock:
                    last = [a[2] for a in approvals[-30:]]
                return len(last) == 30 and np.max(np.abs(np.subtract(last, last[0]))) < 1e-7

            _wait(settled, "the approvals to settle")
            with lock:
                q_settled = np.array(approvals[-1][2])
                n0 = len(approvals)
                target["p"] = (
                    base
                    + np.array([0.0, 0.0, STEP_M if i % 2 == 0 else 0.0])
                    + np.array([0.0, STEP_M if i % 4 >= 2 else 0.0, 0.0])
                )
                target["gen"] += 1
            gen = target["gen"]

            def moved(gen=gen, n0=n0, q_settled=q_settled):
                with lock:
                    if target["stamped_gen"] != gen:
                        return None
                    for arr, stamp, q in approvals[n0:]:
                        if np.max(np.abs(np.array(q) - q_settled)) > 1e-6:
                            return arr, stamp, target["first_stamp"]
                return None

            arr, stamp, t_step = _wait(moved, "an approval that moves")
            lat_recv.append((arr - t_step) * 1e-9)
            lat_stamp.append((stamp - t_step) * 1e-9)
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=2.0)
        twin.send_signal(signal.SIGTERM)
        echo.send_signal(signal.SIGTERM)
        for p in (twin, echo):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        bus.close()
        twin_log.close()
        echo_log.close()
    node_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    shutil.rmtree(tmp, ignore_errors=True)  # the node logs are only needed while it runs
    return {
        "falcon_to_approval_arrival": stats_us(lat_recv),
        "falcon_to_approval_stamp": stats_us(lat_stamp),
        "zenoh_round_trip_raw": stats_us(rtts),
        "zenoh_one_way_raw_median_us": float(np.median(rtts) * 1e6 / 2) if rtts else None,
        "twin_tick_compute": {k.replace("compute_", ""): v for k, v in node_stats.items() if k.startswith("compute_")},
        "twin_counters": {k: v for k, v in node_stats.items() if not k.startswith("compute_")},
        "load_average_1min": os.getloadavg()[0],
        "steps": N_STEPS,
        "step_m": STEP_M,
    }


def _report(name: str, r: dict) -> None:
    from bench.common import print_table

    rows = []
    for what in ("falcon_to_approval_arrival", "falcon_to_approval_stamp", "zenoh_round_trip_raw"):
        s = r[what]
        rows.append([what, s.get("n", 0), s.get("median_us", float("nan")), s.get("p99_us", float("nan"))])
    c = r["twin_tick_compute"]
    rows.append(["twin tick compute", c.get("n", 0), c.get("median_us", float("nan")), c.get("p99_us", float("nan"))])
    k = r["twin_counters"]
    if "approval_publish_median_us" in k:  # part of the tick compute: the approval's Zenoh put
        rows.append(
            ["  of it: the approval's put", "", k["approval_publish_median_us"], k.get("approval_publish_p99_us")]
        )
    print_table(f"twin node, {name} (load {r['load_average_1min']:.1f})", ["what", "n", "median us", "p99 us"], rows)
    lat, rtt = r["falcon_to_approval_arrival"], r["zenoh_round_trip_raw"]
    if lat.get("n") and rtt.get("n"):
        r["ratio_latency_to_round_trip_median"] = lat["median_us"] / rtt["median_us"]
        r["latency_minus_round_trip_median_us"] = lat["median_us"] - rtt["median_us"]
        print(
            f"  Falcon->approval latency / raw round trip (medians): {r['ratio_latency_to_round_trip_median']:.2f}"
            f" (latency - round trip: {r['latency_minus_round_trip_median_us']:.0f} us)"
        )


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--echo":
        prefix = argv[argv.index("--prefix") + 1]
        raise SystemExit(_echo(argv[1], prefix))
    from bench.common import write_result

    variants: list[tuple[str, tuple[str, ...], Path]] = [
        ("event_driven", (), REPO),
        ("clock_only", ("--clock-only",), REPO),
    ]
    if "--baseline-tree" in argv:
        tree = Path(argv[argv.index("--baseline-tree") + 1]).resolve()
        if not (tree / "twin" / "cli" / "__main__.py").is_file():
            raise SystemExit(f"--baseline-tree {tree}: not a pcnl-twin source tree (no twin/cli/__main__.py)")
        variants.append(("baseline_tree", (), tree))
    results = {}
    for name, args, cwd in variants:
        results[name] = run_bench(args, cwd)
        _report(name, results[name])
    r = dict(results["event_driven"])
    r["variants"] = results
    ev, clk = results["event_driven"], results["clock_only"]
    if ev["falcon_to_approval_arrival"].get("n") and clk["falcon_to_approval_arrival"].get("n"):
        r["ratio_event_to_clock_median"] = (
            ev["falcon_to_approval_arrival"]["median_us"] / clk["falcon_to_approval_arrival"]["median_us"]
        )
        print(f"  event-driven / clock-only latency (medians): {r['ratio_event_to_clock_median']:.2f}")
    path = write_result("twin_node", r)
    print(f"  written {path.relative_to(REPO)}")


if __name__ == "__main__":
    main()
