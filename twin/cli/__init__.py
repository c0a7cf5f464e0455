"""The ``pcnl-twin`` command. Each subcommand lives in its own module of this package.

A module listed in :data:`SUBCOMMANDS` provides ``add_arguments(parser)`` and
``run(args) -> int``; it is imported only when its subcommand runs, so one
broken optional piece cannot stop the others. A subcommand module parses its
arguments, calls the domain code and writes files or prints; the one shared
helper is :mod:`twin.cli.progress` (the terminal progress bar).
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: name -> (module, one-line help). Add a line here for a new subcommand.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "ik-limits": ("twin.cli.ik_limits", "reproduce Fig. 5: constrained IK with default and modified joint-1 limits"),
    "rehearse": ("twin.cli.rehearse", "pure-sim rehearsal (no hardware)"),
    "export": ("twin.cli.export", "export a rehearsal's session recording (.mcap) as one CSV log per trial"),
    "workspace": (
        "twin.cli.workspace",
        "reproduce Fig. 6: the rcm-constrained tip workspace inside the kidney, judged by the gate",
    ),
    "field": ("twin.cli.field", "haptic potential field: build from demonstrations (bake to .npz) or show slices"),
    "snapshot": ("twin.cli.snapshot", "render the scene headless to a PNG (pybullet TinyRenderer)"),
    "mock-meca500": (
        "drivers.meca500.mock.node",
        "mock Meca500 robot (TCP text protocol) on 127.0.0.1 for CI and rehearsal",
    ),
    "meca500-driver": (
        "drivers.meca500.node",
        "Meca500 driver node: mecademicpy <-> Zenoh, motion only from approved commands",
    ),
    "falcon-driver": (
        "drivers.falcon.node",
        "Novint Falcon driver node: 1 kHz device loop <-> Zenoh (real device, or --mock)",
    ),
    "twin-node": (
        "twin.cli.twin_node",
        "the twin's shadow-mode live loop: Falcon -> teleop -> safety gate -> approved commands, haptic force",
    ),
    "view": ("twin.cli.view", "watch a running system live in a browser (read-only viewer on 127.0.0.1)"),
    "operator": (
        "twin.cli.operator",
        "operator console: status, reset, resume, stop, home (authenticated operator commands)",
    ),
    "keygen": ("twin.cli.keygen", "make the deployment key that the twin, the drivers and the console share"),
    "soak": ("twin.cli.soak", "soak test: shadow-mode teleoperation on a loopback rig with faults injected at random"),
    "certs": ("twin.cli.certs", "make a lab CA and one certificate per node (mutual TLS for a lab deployment)"),
    "zenoh-config": (
        "twin.cli.zenoh_config",
        "write a ready, commented Zenoh configuration for one node's role (TLS, ACL, router)",
    ),
    "router": (
        "twin.cli.router",
        "run the lab's Zenoh router (star layout; it enforces the access control on every link)",
    ),
    "clock-check": (
        "twin.cli.clock_check",
        "how far each node's clock is from this machine's, from its records (a lab's time sync; read-only)",
    ),
    "record": ("twin.cli.record", "record a running system from outside into an MCAP file (read-only)"),
    "replay": ("twin.cli.replay", "replay a recorded session through a fresh twin loop and gate; criteria, plots"),
    "demos": ("twin.cli.demos", "expert demonstrations: record one from a session (or the bus), check a folder"),
    "report": ("twin.cli.report", "a trainee's (or the cohort's) HTML report from the training database"),
    "study": ("twin.cli.study", "the paper's three-group study on a simulated trainee cohort calibrated to Table 3"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pcnl-twin", description="PCNL training digital twin")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        # Arguments are added lazily by the module itself.
        p.set_defaults(_needs_args=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        parser.parse_args(argv)  # prints help or the error and exits
        return 2
    name = argv[0]
    module = importlib.import_module(SUBCOMMANDS[name][0])
    p = argparse.ArgumentParser(prog=f"pcnl-twin {name}", description=SUBCOMMANDS[name][1])
    module.add_arguments(p)
    args = p.parse_args(argv[1:])
    return int(module.run(args) or 0)
