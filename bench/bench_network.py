"""Network benchmark: Falcon record to approval over tcp, over mutual TLS, and through the router.

Three layouts of the same rig on loopback, measured in one run, each beside the raw Zenoh round
trip of the same kind of link (:class:`twin.lab.probe.ShadowProbe`, what ``bench_twin_node``
measures over tcp):

- ``tcp``: plain loopback tcp, no configuration (today's default): the twin node listens, this
  process (the Falcon and a perfect arm) connects to it.
- ``tls``: the same direct links over ``tls/127.0.0.1`` with mutual TLS and the lab's ACL, every
  end with the configuration ``pcnl-twin zenoh-config`` writes for its role (the Falcon and the
  arm as two sessions with their own certificates).
- ``router``: the star layout: ``pcnl-twin router`` on a ``tls/`` port, the twin node and this
  process's sessions its clients (one more hop, through the router's ACL).

Per layout: the Falcon-to-approval latency of grip steps (its median carries the twin's 2 ms tick
phase, so a few tens of steps resolve only a few hundred microseconds), the approval's own one-way
trip (the twin's stamp to the arrival here, every approval of the run: thousands of samples, no
tick phase), and the raw round trip: from this process's Falcon session to an echo process
(``python -m bench.bench_network --echo CONFIG``, holding the twin's certificate, linked like the
twin node) and back, on keys the shipped ACL allows (``falcon/event`` out, ``twin/event`` back). The
layouts run in turn, ``ROUNDS`` times (so that a change of load touches all of them); each
round starts fresh processes. Goal: TLS and the router each add at most 0.2 ms to the median
latency. Writes ``bench/results/network.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LAYOUTS = ("tcp", "tls", "router")
ROUNDS = 3
STEPS = 30  # grip steps per layout and round
STEP_M = 0.005
GOAL_ADDED_US = 200.0


def _echo(argv: list[str]) -> int:
    from drivers.bus import ZenohBus
    from drivers.bus_config import open_bus, plan_bus
    from drivers.wire import Keys
    from twin.lab.probe import run_echo

    prefix = argv[argv.index("--prefix") + 1]
    if "--config" in argv:
        bus = open_bus(plan_bus("twin", config_file=argv[argv.index("--config") + 1], prefix=prefix))
    else:
        bus = ZenohBus(listen=[argv[argv.index("--listen") + 1]])
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    keys = Keys(prefix)
    print("echo: running", flush=True)
    run_echo(bus, keys.falcon_event, keys.twin_event, stop, timeout_s=600.0)
    bus.close()
    return 0


class Layout:
    """One layout's processes (twin node, echo, router) and this process's two sessions."""

    def __init__(self, name: str, tmp: Path, certs: Path, prefix: str, key_file: Path) -> None:
        from drivers.bus_config import role_config, role_config_text
        from twin.rig import free_tcp_port

        self.name, self.tmp, self.prefix = name, tmp, prefix
        self.env = {"PCNL_KEY_FILE": str(key_file)}
        self.stats_path = tmp / f"{name}-stats.json"
        twin_port, echo_port, router_port = free_tcp_port(), free_tcp_port(), free_tcp_port()
        self.configs: dict[str, Path] = {}
        self.router_ep = None
        if name == "tcp":
            self.twin_ep, self.echo_ep = f"tcp/127.0.0.1:{twin_port}", f"tcp/127.0.0.1:{echo_port}"
            return

        def write(label: str, role: str, **kw) -> None:
            path = tmp / f"{name}-{label}.json5"
            path.write_text(role_config_text(role, role_config(role, certs, prefix=prefix, **kw)))
            self.configs[label] = path

        if name == "tls":
            twin_ep, echo_ep = f"tls/127.0.0.1:{twin_port}", f"tls/127.0.0.1:{echo_port}"
            write("twin", "twin", listen=[twin_ep])
            write("echo", "twin", listen=[echo_ep])
            write("falcon", "falcon", connect=[twin_ep, echo_ep])
            write("meca500", "meca500", connect=[twin_ep])
        else:
            self.router_ep = f"tls/127.0.0.1:{router_port}"
            write("router", "router", listen=[self.router_ep])
            for label, role in (("twin", "twin"), ("echo", "twin"), ("falcon", "falcon"), ("meca500", "meca500")):
                write(label, role, router=self.router_ep)

    def _links(self, label: str) -> list[str]:
        if self.name == "tcp":
            return {"twin": ["--listen", self.twin_ep], "echo": ["--listen", self.echo_ep]}[label]
        return ["--config" if label == "echo" else "--zenoh-config", str(self.configs[label])]

    def buses(self) -> tuple:
        from drivers.bus import ZenohBus
        from drivers.bus_config import open_bus, plan_bus

        if self.name == "tcp":
            return ZenohBus(connect=[self.twin_ep, self.echo_ep]), ZenohBus(connect=[self.twin_ep])
        return tuple(
            open_bus(plan_bus(role, config_file=self.configs[role], prefix=self.prefix))
            for role in ("falcon", "meca500")
        )

    def start(self) -> list:
        from twin.rig import CLI, PYTHON, NodeProcess, wait_until

        procs = []
        if self.router_ep is not None:
            router = NodeProcess(
                CLI + ["router", "--prefix", self.prefix, "--zenoh-config", str(self.configs["router"])],
                self.tmp / f"{self.name}-router.log",
            )
            procs.append(router)
            wait_until(lambda: "router: running" in router.log() or not router.alive(), 30.0, "the router running")
        twin = NodeProcess(
            CLI
            + ["twin-node", *self._links("twin"), "--prefix", self.prefix, "--rate-hz", "500", "--no-record"]
            + ["--stats-json", str(self.stats_path)],
            self.tmp / f"{self.name}-twin.log",
            env=self.env,
        )
        echo = NodeProcess(
            [PYTHON, "-m", "bench.bench_network", "--echo", *self._links("echo"), "--prefix", self.prefix],
            self.tmp / f"{self.name}-echo.log",
        )
        procs += [twin, echo]
        wait_until(lambda: "echo: running" in echo.log() or not echo.alive(), 30.0, "the echo running")
        wait_until(lambda: "twin-node: running" in twin.log() or not twin.alive(), 120.0, "the twin node running")
        for p in procs:
            if not p.alive():
                raise RuntimeError(f"{self.name}: a process exited:\n{p.log()[-3000:]}")
        return procs


def run_bench() -> dict:
    from bench.common import stats_us
    from drivers.auth import write_key_file
    from drivers.wire import Keys
    from twin.lab.certs import write_lab_certificates
    from twin.lab.probe import ShadowProbe
    from twin.rig import free_tcp_port
    from twin.scene import load_scene

    scene = load_scene()
    tmp = Path(tempfile.mkdtemp(prefix="bench-network-"))
    key_file = tmp / "deploy.key"
    key = write_key_file(key_file)
    certs = write_lab_certificates(tmp / "certs", ["twin", "falcon", "meca500", "router"]).directory
    prefix = f"benchnet{free_tcp_port()}"
    keys = Keys(prefix)
    samples: dict[str, dict[str, list[float]]] = {
        n: {"recv": [], "stamp": [], "rtt": [], "tick": [], "one_way": [], "offset_worst": []} for n in LAYOUTS
    }
    try:
        for rnd in range(ROUNDS):
            for name in LAYOUTS:
                layout = Layout(name, tmp, certs, prefix, key_file)
                procs = layout.start()
                falcon_bus, robot_bus = layout.buses()
                probe = ShadowProbe(falcon_bus, robot_bus, keys, key, scene)
                try:
                    probe.start()
                    probe.wait_for_approvals(50, 60.0)
                    probe.start_pings(falcon_bus, keys.falcon_event, falcon_bus, keys.twin_event)
                    n0 = len(probe.approvals)
                    recv, stamp = probe.step_latencies(STEPS, STEP_M)
                    one_way = [(arr - st) * 1e-9 for arr, st, _ in probe.approvals[n0:]]
                    offset = probe.clock_offset()
                except BaseException:
                    for proc in procs:
                        print(f"--- {proc.log_path.name}\n{proc.log()[-2000:]}", file=sys.stderr)
                    raise
                finally:
                    probe.close()
                    for p in reversed(procs):
                        p.stop(timeout_s=10.0)
                    falcon_bus.close()
                    robot_bus.close()
                s = samples[name]
                s["recv"] += recv
                s["stamp"] += stamp
                s["rtt"] += probe.round_trips_s
                s["one_way"] += one_way
                if offset.worst_offset_s is not None:
                    s["offset_worst"].append(offset.worst_offset_s)
                node = json.loads(layout.stats_path.read_text()) if layout.stats_path.exists() else {}
                if "compute_median_us" in node:
                    s["tick"].append(node["compute_median_us"] * 1e-6)
                print(
                    f"  round {rnd + 1} {name}: latency median {np.median(recv) * 1e3:.3f} ms, "
                    f"raw round trip median {np.median(probe.round_trips_s) * 1e3:.3f} ms",
                    flush=True,
                )
                print(f"    clock offset: {offset.advice()}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out: dict = {"layouts": {}}
    for name in LAYOUTS:
        s = samples[name]
        out["layouts"][name] = {
            "falcon_to_approval_arrival": stats_us(s["recv"]),
            "falcon_to_approval_stamp": stats_us(s["stamp"]),
            "zenoh_round_trip_raw": stats_us(s["rtt"]),
            "approval_one_way": stats_us(s["one_way"]),
            "twin_tick_compute_median_us": float(np.median(s["tick"]) * 1e6) if s["tick"] else None,
            # the twin node's clock against this process's, bounded by the approvals and the round trip
            # (one machine: it bounds what the measurement can resolve, the true offset being 0)
            "clock_offset_bound_worst_us": float(max(s["offset_worst"]) * 1e6) if s["offset_worst"] else None,
        }
    lay = out["layouts"]

    def med(name: str, what: str) -> float:
        return float(lay[name][what].get("median_us", float("nan")))

    out["tls_adds_us"] = med("tls", "falcon_to_approval_arrival") - med("tcp", "falcon_to_approval_arrival")
    out["router_adds_us"] = med("router", "falcon_to_approval_arrival") - med("tls", "falcon_to_approval_arrival")
    out["tls_adds_to_round_trip_us"] = med("tls", "zenoh_round_trip_raw") - med("tcp", "zenoh_round_trip_raw")
    out["router_adds_to_round_trip_us"] = med("router", "zenoh_round_trip_raw") - med("tls", "zenoh_round_trip_raw")
    out["tls_adds_to_approval_one_way_us"] = med("tls", "approval_one_way") - med("tcp", "approval_one_way")
    out["router_adds_to_approval_one_way_us"] = med("router", "approval_one_way") - med("tls", "approval_one_way")
    out["goal_added_us"] = GOAL_ADDED_US
    out["goal_met"] = bool(out["tls_adds_us"] <= GOAL_ADDED_US and out["router_adds_us"] <= GOAL_ADDED_US)
    out["load_average_1min"] = os.getloadavg()[0]
    out["rounds"], out["steps_per_round"], out["step_m"] = ROUNDS, STEPS, STEP_M
    return out


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--echo":
        raise SystemExit(_echo(argv[1:]))
    from bench.common import print_table, write_result

    r = run_bench()
    rows = []
    for name in LAYOUTS:
        lay = r["layouts"][name]
        lat, stamp, rtt = (
            lay["falcon_to_approval_arrival"],
            lay["falcon_to_approval_stamp"],
            lay["zenoh_round_trip_raw"],
        )
        rows.append(
            [
                name,
                lat.get("n", 0),
                lat.get("median_us", float("nan")),
                lat.get("p99_us", float("nan")),
                stamp.get("median_us", float("nan")),
                lay["approval_one_way"].get("median_us", float("nan")),
                rtt.get("median_us", float("nan")),
            ]
        )
    header = ["layout", "n", "latency median us", "p99 us", "to stamp median us", "approval one way us", "raw rtt us"]
    print_table(f"network (load {r['load_average_1min']:.1f})", header, rows)
    print(
        f"  TLS adds {r['tls_adds_us']:.0f} us, the router {r['router_adds_us']:.0f} us to the median latency "
        f"(goal <= {GOAL_ADDED_US:.0f} us each: {'met' if r['goal_met'] else 'NOT met'}); to the raw round trip: "
        f"TLS {r['tls_adds_to_round_trip_us']:.0f} us, router {r['router_adds_to_round_trip_us']:.0f} us; to the "
        f"approval's one way: TLS {r['tls_adds_to_approval_one_way_us']:.0f} us, "
        f"router {r['router_adds_to_approval_one_way_us']:.0f} us"
    )
    path = write_result("network", r)
    print(f"  written {path.relative_to(REPO)}")


if __name__ == "__main__":
    main()
