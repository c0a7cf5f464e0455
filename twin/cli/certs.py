"""``pcnl-twin certs --out DIR --nodes twin,falcon,meca500,viewer``: a lab CA and one certificate per node.

For labs without a PKI of their own. Writes ``ca.pem`` (every node trusts it), ``ca-key.pem``
(keep it off the rig: it makes new nodes) and ``<node>.pem`` + ``<node>-key.pem`` per node (common
name = the node's role; copy each key to its machine only). A node that others dial by name or
address needs it in its certificate: ``--host router=10.0.0.5`` (repeatable). Never overwrites.
See docs/deploying.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from twin.lab.certs import DEFAULT_NODES, DEFAULT_VALID_DAYS

    p.add_argument("--out", type=Path, required=True, help="folder to write the CA and the node certificates into")
    p.add_argument(
        "--nodes",
        default=",".join(DEFAULT_NODES),
        help="comma-separated node names, each the common name of its certificate (default %(default)s)",
    )
    p.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NODE=HOST[,HOST]",
        help="DNS names or IP addresses others dial to reach NODE (put in its certificate), repeatable",
    )
    p.add_argument(
        "--valid-days", type=float, default=DEFAULT_VALID_DAYS, help="node certificate validity (default %(default)s)"
    )


def run(args: argparse.Namespace) -> int:
    from twin.lab.certs import CertificateError, write_lab_certificates

    hosts: dict[str, list[str]] = {}
    try:
        for item in args.host:
            node, sep, names = item.partition("=")
            if not sep or not node.strip() or not names.strip():
                raise CertificateError(f"--host {item!r}: expected NODE=HOST[,HOST...], e.g. router=10.0.0.5")
            hosts.setdefault(node.strip(), []).extend(h.strip() for h in names.split(",") if h.strip())
        made = write_lab_certificates(
            args.out, [n for n in args.nodes.split(",") if n.strip()], hosts=hosts, valid_days=args.valid_days
        )
    except CertificateError as exc:
        print(f"certs: {exc}", file=sys.stderr)
        return 2
    print(f"certs: wrote the lab CA {made.ca_certificate} (its key {made.ca_private_key}: keep it off the rig)")
    for n in made.nodes:
        print(f"certs: {n.name}: {n.certificate}, key {n.private_key} (mode 600)")
    print(f"certs: node certificates valid until {made.not_after:%Y-%m-%d} UTC")
    return 0
