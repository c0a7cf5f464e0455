"""``pcnl-twin zenoh-config --role ROLE --tls-dir DIR``: a ready, commented Zenoh configuration for one node.

    pcnl-twin zenoh-config --role router --tls-dir certs --listen tls/0.0.0.0:7447 --out router.json5
    pcnl-twin zenoh-config --role twin --tls-dir certs --router tls/10.0.0.5:7447 --out twin.json5

Roles: twin, falcon, meca500, viewer, operator, recorder, router. With ``--router`` the node connects
to the lab's router only (the star layout); without it, it is a peer with the ``--listen``/``--connect``
links given. The file has mutual TLS with the node's certificate from ``--tls-dir`` (``pcnl-twin
certs``) and the lab's access control; the node uses it with ``--zenoh-config FILE``. The written
file is checked as the node would check it at start. See docs/deploying.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drivers.wire import DEFAULT_PREFIX


def add_arguments(p: argparse.ArgumentParser) -> None:
    from drivers.zenoh_acl import ROLES

    p.add_argument("--role", required=True, choices=ROLES, help="the node this configuration is for")
    p.add_argument("--tls-dir", type=Path, required=True, help="folder of ca.pem, ROLE.pem and ROLE-key.pem")
    p.add_argument(
        "--router", default=None, metavar="ENDPOINT", help="the lab router's endpoint, e.g. tls/10.0.0.5:7447"
    )
    p.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on, repeatable"
    )
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to dial, repeatable")
    p.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help="key-expression prefix the ACL covers (default %(default)s)"
    )
    p.add_argument(
        "--approver",
        action="append",
        default=None,
        metavar="CN",
        help="certificate allowed to approve motion (default twin)",
    )
    p.add_argument(
        "--operator",
        action="append",
        default=None,
        metavar="CN",
        help="certificate allowed to send operator commands, repeatable (default operator)",
    )
    p.add_argument(
        "--time-base",
        choices=("monotonic", "synced"),
        default="synced",
        help="the lab's record time base, written as metadata.pcnl_time_base (default %(default)s: machines "
        "synchronised by chrony or PTP; monotonic: every node on one machine)",
    )
    p.add_argument("--out", type=Path, default=None, help="file to write (default ROLE.json5 here)")
    p.add_argument("--force", action="store_true", help="replace an existing file")


def run(args: argparse.Namespace) -> int:
    from drivers.bus_config import BusConfigError, plan_bus, role_config, role_config_text

    out = args.out or Path(f"{args.role}.json5")
    approvers = tuple(args.approver or ("twin",))
    operators = tuple(args.operator or ("operator",))
    try:
        if out.exists() and not args.force:
            raise BusConfigError(f"{out} already exists (pass --force to replace it)")
        config = role_config(
            args.role,
            args.tls_dir,
            args.listen,
            args.connect,
            args.router,
            args.prefix,
            approvers,
            operators,
            time_base=args.time_base,
        )
        text = role_config_text(args.role, config, header=[f"Made by `pcnl-twin zenoh-config --role {args.role}`."])
        out.write_text(text)
        try:
            plan = plan_bus(args.role, config_file=out, prefix=args.prefix, approvers=approvers, operators=operators)
        except BusConfigError:
            out.unlink()
            raise
    except BusConfigError as exc:
        print(f"zenoh-config: {exc}", file=sys.stderr)
        return 2
    print(f"zenoh-config: wrote {out}: {plan.describe()}")
    return 0
