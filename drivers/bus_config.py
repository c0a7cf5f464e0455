"""One place builds every node's Zenoh bus from its command line: defaults, the lab's file, the rules.

Every node entry point calls :func:`add_bus_arguments` on its parser and
:func:`bus_from_args` ``(args, role)`` for its bus::

    --listen ENDPOINT / --connect ENDPOINT   (repeatable; added to the file's endpoints)
    --zenoh-config FILE                      a standard Zenoh JSON5 configuration, merged over the defaults
    --insecure-network                       allow plain tcp/udp to other machines (logged, records marked)
    --time-base monotonic|synced             what record stamps are (drivers.clock); default: the file's
                                             metadata.pcnl_time_base, else monotonic

**Defaults** (what a node gets with no file): peer mode (router mode for the router role),
multicast and gossip scouting off, no endpoint but those given. A key the file sets wins over
the default; a key it does not set keeps the product's default (a key counts as set when its
value differs from Zenoh's own default). The file is read by Zenoh's own loader
(``zenoh.Config.from_file``: JSON5, or YAML by its extension).

**Endpoint policy** (fail closed): ``tcp/`` or ``udp/`` on loopback is always allowed;
``tls/`` anywhere needs mutual TLS configured (``transport.link.tls``: ``root_ca_certificate``,
``enable_mtls: true``, the node's certificate and private key for the directions it uses),
checked here before Zenoh sees it (files readable, private keys private, certificates in date,
signed by the given CA, the common name not another role's); ``tcp/``/``udp/`` to another
machine needs ``--insecure-network``, and so does multicast scouting. Other protocols are
refused. Every refusal is a :class:`BusConfigError` naming the file or option and what to do.

**Access control**: with TLS in use, the node enforces :func:`drivers.zenoh_acl.lab_acl` on its
links unless the file has an ``access_control`` section of its own (then that one, checked to
still let the node's ``--approver`` put approvals and its ``--operator`` names put operator
commands, so that the identities a node obeys and the certificates its ACL admits agree).

**--insecure-network** gives up the transport's secrecy and peer authentication: anyone on
the network can read the traffic, and only the records' tags (the deployment key) stand
between a stranger and the command path. The node logs a warning at every start and every
record it sends carries :attr:`drivers.wire.RecordFlags.INSECURE_NETWORK`.

**Time base** (:mod:`drivers.clock`): ``monotonic`` (one machine) or ``synced`` (a lab whose
machines' clocks are synchronised). The lab's file may declare it as ``metadata.pcnl_time_base``
(Zenoh's ``metadata`` is free JSON that Zenoh itself does not interpret); ``--time-base`` that
contradicts the file is refused. :func:`bus_from_args` sets the process's time base before the
bus opens; :func:`open_bus` alone does not (a test or a bench opening a bus keeps its own).

:func:`role_config_text` writes the commented per-role file that ``pcnl-twin zenoh-config`` ships.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers import clock
from drivers.bus import ZENOH_LINK_DEFAULTS, ZenohBus, is_loopback_endpoint
from drivers.wire import DEFAULT_PREFIX, Keys, RecordFlags, set_process_flags
from drivers.zenoh_acl import NODE_ROLES, ROLES, ROUTER_ROLE, allowed_puts, common_name_for, lab_acl

_log = logging.getLogger("pcnl.bus")

#: the TLS settings (``transport/link/tls/...``) that mutual TLS needs
TLS_KEY = "transport/link/tls"
#: where a Zenoh file declares the lab's time base (Zenoh's free-form ``metadata``)
TIME_BASE_KEY = "pcnl_time_base"
#: how long a client waits for its router at start before it gives up (the generated configs)
ROUTER_WAIT_MS = 30_000

INSECURE_WARNING = (
    "--insecure-network: this node's Zenoh links to other machines are plain tcp/udp: NOT encrypted and the "
    "peers NOT authenticated; anyone on the network can read the traffic, and only the deployment key's record "
    "tags protect the command path; every record this node sends is marked INSECURE_NETWORK"
)


class BusConfigError(ValueError):
    """A bus configuration pcnl-twin refuses (the message names the file or option and what to do)."""


@dataclass(frozen=True)
class BusPlan:
    """A node's resolved bus configuration: what :func:`open_bus` opens, and what it is, for people."""

    role: str
    mode: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    mtls: bool
    acl: dict[str, Any] | None
    insecure_network: bool
    certificate_cn: str | None
    config_file: Path | None
    config: Any = field(compare=False, repr=False)  # the zenoh.Config
    time_base: clock.TimeBase = clock.TimeBase.MONOTONIC  # --time-base, else the file's, else monotonic

    def describe(self) -> str:
        """One line for the node's start-up message."""
        links = ", ".join([*(f"listen {e}" for e in self.listen), *(f"connect {e}" for e in self.connect)])
        security = (
            f"mutual TLS as {self.certificate_cn!r}" + (", access control on" if self.acl else ", NO access control")
            if self.mtls
            else ("INSECURE network" if self.insecure_network else "loopback only")
        )
        return f"zenoh {self.mode}: {links or 'no endpoint'}; {security}; time base {self.time_base.value}"


# ----------------------------------------------------------------------------- arguments


def add_bus_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The bus options every node takes: ``--listen``, ``--connect``, ``--zenoh-config``, ``--insecure-network``."""
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on, repeatable (tcp/127.0.0.1:P; other machines: tls/HOST:P)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, repeatable (a node, or the lab's router)",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 configuration merged over the defaults (pcnl-twin zenoh-config writes one per role)",
    )
    parser.add_argument(
        "--insecure-network",
        action="store_true",
        help="allow plain tcp/udp links to other machines: no encryption, no peer authentication (logged; "
        "every record sent is marked)",
    )
    parser.add_argument(
        "--time-base",
        choices=clock.TIME_BASES,
        default=None,
        help="what record stamps are: monotonic (one machine) or synced (the wall clock of a lab whose machines "
        "are synchronised by chrony or PTP); every node of a system must use the same (default: the "
        f"--zenoh-config file's metadata.{TIME_BASE_KEY}, else monotonic)",
    )


def bus_from_args(args: argparse.Namespace, role: str) -> ZenohBus:
    """The node's bus from the options of :func:`add_bus_arguments` (and ``--prefix``, ``--approver``,
    ``--operator`` when the node has them), after setting the process's time base
    (:func:`drivers.clock.set_time_base`). :class:`BusConfigError` (a ValueError) if refused."""
    plan = plan_from_args(args, role)
    clock.set_time_base(plan.time_base)
    return open_bus(plan)


def plan_from_args(args: argparse.Namespace, role: str) -> BusPlan:
    approver = getattr(args, "approver", None)
    operators = getattr(args, "operator", None)
    return plan_bus(
        role,
        listen=getattr(args, "listen", ()) or (),
        connect=getattr(args, "connect", ()) or (),
        config_file=getattr(args, "zenoh_config", None),
        insecure_network=bool(getattr(args, "insecure_network", False)),
        prefix=getattr(args, "prefix", DEFAULT_PREFIX) or DEFAULT_PREFIX,
        approvers=(common_name_for(approver),) if approver else ("twin",),
        operators=tuple(common_name_for(o) for o in operators) if operators else ("operator",),
        check_approver=role == "meca500" and bool(approver),
        check_operators=role in ("meca500", "twin"),
        time_base=getattr(args, "time_base", None),
    )


def open_bus(plan: BusPlan) -> ZenohBus:
    """Open the planned bus; with ``--insecure-network`` warn and mark every record of this process."""
    import zenoh

    if plan.insecure_network:
        _log.warning(INSECURE_WARNING)
        set_process_flags(RecordFlags.INSECURE_NETWORK)
    try:
        bus = ZenohBus(config=plan.config)
    except zenoh.ZError as exc:
        where = f" (configuration {plan.config_file})" if plan.config_file else ""
        raise BusConfigError(
            f"zenoh could not open the {plan.role} node's session{where}: {exc}".split(" at /")[0]
            + (
                "; is the router (or the node it connects to) running and does its certificate carry the "
                "name or address dialled?"
                if plan.connect
                else ""
            )
        ) from exc
    _log.info("%s bus: %s", plan.role, plan.describe())
    return bus


# ----------------------------------------------------------------------------- the plan


def _get(cfg: Any, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def _set(cfg: Any, key: str, value: Any) -> None:
    cfg.insert_json5(key, json.dumps(value))


def _mode_value(value: Any, mode: str) -> Any:
    """A Zenoh mode-dependent value (``{router: .., peer: .., client: ..}``) for ``mode``."""
    if isinstance(value, dict) and set(value) <= {"router", "peer", "client"}:
        return value.get(mode)
    return value


def product_defaults(role: str) -> dict[str, Any]:
    """The product's defaults, under Zenoh configuration keys (the file's values win)."""
    return {
        "mode": "router" if role == ROUTER_ROLE else "peer",
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": [],
        "connect/endpoints": [],
        **ZENOH_LINK_DEFAULTS,
    }


def load_config_file(path: Path) -> Any:
    """A zenoh.Config from a JSON5 (or YAML) file, read by Zenoh's own loader."""
    import zenoh

    path = Path(path)
    if not path.is_file():
        raise BusConfigError(f"--zenoh-config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except (zenoh.ZError, ValueError) as exc:
        raise BusConfigError(f"--zenoh-config {path}: not a valid Zenoh configuration: {exc}") from exc


def plan_bus(
    role: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | os.PathLike[str] | None = None,
    insecure_network: bool = False,
    prefix: str = DEFAULT_PREFIX,
    approvers: Sequence[str] = ("twin",),
    operators: Sequence[str] = ("operator",),
    check_approver: bool = False,
    check_operators: bool = False,
    time_base: str | clock.TimeBase | None = None,
) -> BusPlan:
    """Resolve a node's bus configuration (see the module docstring); :class:`BusConfigError` if refused."""
    import zenoh

    if role not in ROLES:
        raise BusConfigError(f"unknown bus role {role!r}; the roles are {', '.join(ROLES)}")
    path = Path(config_file) if config_file is not None else None
    where = f"--zenoh-config {path}: " if path else ""
    cfg = load_config_file(path) if path else zenoh.Config()
    pristine = zenoh.Config()
    for key, value in product_defaults(role).items():
        if _get(cfg, key) == _get(pristine, key):
            _set(cfg, key, value)
    tx, rx = _get(cfg, "transport/link/tx/batch_size"), _get(cfg, "transport/link/rx/buffer_size")
    if isinstance(tx, int) and isinstance(rx, int) and rx < tx:  # a file's larger batches: receive them whole
        _set(cfg, "transport/link/rx/buffer_size", tx)
    mode = _get(cfg, "mode")
    if mode not in ("peer", "client", "router"):
        raise BusConfigError(f"{where}mode {mode!r} is not peer, client or router")
    if role == ROUTER_ROLE and mode != "router":
        raise BusConfigError(f"{where}the router role runs in mode 'router', the file says {mode!r}")
    if role != ROUTER_ROLE and mode == "router":
        raise BusConfigError(f"{where}mode 'router' is for `pcnl-twin router`; a {role} node is a peer or a client")
    endpoints: dict[str, list[str]] = {}
    for direction, extra in (("listen", listen), ("connect", connect)):
        value = _mode_value(_get(cfg, f"{direction}/endpoints"), mode) or []
        if not isinstance(value, list) or not all(isinstance(e, str) for e in value):
            raise BusConfigError(f"{where}{direction}.endpoints must be a list of endpoint strings")
        merged = list(dict.fromkeys([*value, *extra]))
        for ep in merged:
            problem = endpoint_problem(ep, insecure_network)
            if problem:
                raise BusConfigError(f"{where}{direction} endpoint {ep!r}: {problem}")
        endpoints[direction] = merged
        try:
            _set(cfg, f"{direction}/endpoints", merged)
        except zenoh.ZError as exc:
            raise BusConfigError(f"{where}{direction} endpoints {merged}: zenoh refuses them: {exc}") from exc
    base = _time_base(cfg, where, time_base)
    if mode == "client" and endpoints["listen"]:
        raise BusConfigError(f"{where}a client does not listen; remove listen endpoints or use mode 'peer'")
    tls_used = {d: any(_proto(e) == "tls" for e in eps) for d, eps in endpoints.items()}
    if _get(cfg, "scouting/multicast/enabled") and not insecure_network:
        raise BusConfigError(
            f"{where}multicast scouting links this node with any Zenoh peer on the network; turn it off "
            "(scouting.multicast.enabled: false) and give endpoints, or pass --insecure-network"
        )
    mtls = tls_used["listen"] or tls_used["connect"]
    cn = _check_tls(cfg, where, role, tls_used) if mtls else None
    keys = Keys(prefix)
    acl: dict[str, Any] | None = None
    if mtls:
        current = _get(cfg, "access_control")
        if current.get("enabled"):
            acl = current
        else:
            acl = lab_acl(keys, approvers=approvers, operators=operators)
            _set(cfg, "access_control", acl)
        if check_approver:
            for name in approvers:
                _require_put(acl, name, keys.approved_command, where, "--approver")
        if check_operators:
            for name in operators:
                _require_put(acl, name, keys.robot_operator, where, "--operator")
    elif _get(cfg, "access_control").get("enabled") and not insecure_network:
        _log.info("%saccess control is on without TLS; its certificate subjects match nothing", where)
    return BusPlan(
        role=role,
        mode=mode,
        listen=tuple(endpoints["listen"]),
        connect=tuple(endpoints["connect"]),
        mtls=mtls,
        acl=acl,
        insecure_network=insecure_network,
        certificate_cn=cn,
        config_file=path,
        config=cfg,
        time_base=base,
    )


def _time_base(cfg: Any, where: str, option: str | clock.TimeBase | None) -> clock.TimeBase:
    """``--time-base`` (``option``), else the file's ``metadata.pcnl_time_base``, else monotonic."""
    metadata = _get(cfg, "metadata")
    declared = metadata.get(TIME_BASE_KEY) if isinstance(metadata, dict) else None
    try:
        from_file = None if declared is None else clock.parse_time_base(declared)
        given = None if option is None else clock.parse_time_base(option)
    except clock.ClockConfigError as exc:
        raise BusConfigError(f"{where}metadata.{TIME_BASE_KEY}: {exc}" if declared is not None else str(exc)) from exc
    if given is not None and from_file is not None and given is not from_file:
        raise BusConfigError(
            f"{where}--time-base {given.value} contradicts the file's metadata.{TIME_BASE_KEY} {from_file.value}: "
            "every node of a lab must stamp in the same time base; drop the option or fix the file"
        )
    return given or from_file or clock.TimeBase.MONOTONIC


def _proto(endpoint: str) -> str:
    return endpoint.partition("/")[0]


def _locator(endpoint: str) -> str:
    """The endpoint without its ``?metadata`` and ``#config`` parts."""
    return endpoint.split("#", 1)[0].split("?", 1)[0]


def endpoint_problem(endpoint: str, insecure_network: bool = False) -> str | None:
    """Why the endpoint policy refuses ``endpoint`` (None if it is allowed; TLS is checked apart)."""
    proto, sep, address = _locator(endpoint).partition("/")
    if not sep or not address:
        return "not an endpoint (PROTOCOL/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447 or tls/lab-router:7447)"
    if proto == "tls":
        return None
    if proto in ("tcp", "udp"):
        if is_loopback_endpoint(_locator(endpoint)) or insecure_network:
            return None
        host = address.rpartition(":")[0] or address
        return (
            f"{proto}/ to {host} (not loopback) would be plain and unauthenticated; use tls/{address} with the lab's "
            "certificates (pcnl-twin certs, pcnl-twin zenoh-config --tls-dir), or pass --insecure-network"
        )
    return f"protocol {proto!r} is not allowed (tcp or udp on loopback, tls anywhere)"


def _require_put(acl: dict[str, Any], cn: str, key: str, where: str, option: str) -> None:
    import zenoh

    allowed = allowed_puts(acl, cn)
    if not any(zenoh.KeyExpr(ke).includes(zenoh.KeyExpr(key)) for ke in allowed):
        raise BusConfigError(
            f"{where}its access_control does not let the certificate {cn!r} ({option}) put on {key}; "
            "add it to the rules, or name an identity the ACL admits"
        )


# ----------------------------------------------------------------------------- certificates


def _readable_file(path: Any, what: str, where: str, private: bool = False) -> Path:
    if not path:
        raise BusConfigError(f"{where}mutual TLS needs transport.link.tls.{what} (a file path)")
    p = Path(path)
    if not p.is_file():
        raise BusConfigError(f"{where}transport.link.tls.{what} {p}: no such file")
    try:
        mode = p.stat().st_mode
        data = p.read_bytes()
    except OSError as exc:
        raise BusConfigError(f"{where}transport.link.tls.{what} {p}: cannot be read ({exc.strerror})") from exc
    if private and mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise BusConfigError(
            f"{where}private key {p} can be read by others (mode {stat.S_IMODE(mode):o}); chmod 600 {p}"
        )
    if not data.strip():
        raise BusConfigError(f"{where}transport.link.tls.{what} {p} is empty")
    return p


def _load_certificate(path: Path, what: str, where: str) -> Any:
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError as exc:
        raise BusConfigError(f"{where}transport.link.tls.{what} {path} is not a PEM certificate ({exc})") from exc


def certificate_common_name(cert: Any) -> str | None:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else None


def _check_tls(cfg: Any, where: str, role: str, used: dict[str, bool]) -> str:
    """Check the mutual-TLS settings before Zenoh sees them; the node's certificate common name."""
    from cryptography.hazmat.primitives import serialization

    tls = _get(cfg, TLS_KEY)
    if tls.get("enable_mtls") is not True:
        raise BusConfigError(
            f"{where}tls/ endpoints need mutual TLS: set transport.link.tls.enable_mtls: true "
            "(pcnl-twin zenoh-config writes it)"
        )
    ca_path = _readable_file(tls.get("root_ca_certificate"), "root_ca_certificate", where)
    ca = _load_certificate(ca_path, "root_ca_certificate", where)
    now = dt.datetime.now(dt.UTC)
    names: set[str] = set()
    for direction in ("listen", "connect"):
        if not used[direction]:
            continue
        cert_path = _readable_file(tls.get(f"{direction}_certificate"), f"{direction}_certificate", where)
        key_path = _readable_file(tls.get(f"{direction}_private_key"), f"{direction}_private_key", where, private=True)
        cert = _load_certificate(cert_path, f"{direction}_certificate", where)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise BusConfigError(
                f"{where}certificate {cert_path} is valid from {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
                f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now: make a new one (pcnl-twin certs)"
            )
        try:
            cert.verify_directly_issued_by(ca)
        except Exception as exc:  # ValueError, TypeError or InvalidSignature: all mean "not from this CA"
            raise BusConfigError(
                f"{where}certificate {cert_path} is not signed by the CA {ca_path}; peers would refuse it"
            ) from exc
        try:
            key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        except (ValueError, TypeError) as exc:
            raise BusConfigError(f"{where}{key_path} is not an unencrypted PEM private key ({exc})") from exc
        if key.public_key().public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
        ) != cert.public_key().public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
        ):
            raise BusConfigError(f"{where}private key {key_path} is not the key of certificate {cert_path}")
        cn = certificate_common_name(cert)
        if not cn:
            raise BusConfigError(f"{where}certificate {cert_path} has no common name (the ACL matches on it)")
        if cn != role and cn in ROLES:
            raise BusConfigError(
                f"{where}certificate {cert_path} is the {cn!r} node's; a {role} node needs its own ({role}.pem)"
            )
        names.add(cn)
    if len(names) > 1:
        raise BusConfigError(f"{where}the listen and connect certificates name different nodes: {sorted(names)}")
    return names.pop()


# ----------------------------------------------------------------------------- per-role files


def role_config(
    role: str,
    tls_dir: str | os.PathLike[str],
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    router: str | None = None,
    prefix: str = DEFAULT_PREFIX,
    approvers: Sequence[str] = ("twin",),
    operators: Sequence[str] = ("operator",),
    time_base: str | clock.TimeBase | None = None,
) -> dict[str, Any]:
    """A role's Zenoh configuration (a JSON-able dict) for a lab with certificates in ``tls_dir``.

    ``time_base`` (if given) is declared as ``metadata.pcnl_time_base``: every node using the file
    stamps in it (``synced`` for a lab across machines).

    With ``router`` (an endpoint such as ``tls/10.0.0.5:7447``) a node is a client of the lab's
    router (the star layout); without, a peer with the given direct links. The router role
    listens on ``listen`` (default ``tls/0.0.0.0:7447``)."""
    if role not in ROLES:
        raise BusConfigError(f"unknown role {role!r}; the roles are {', '.join(ROLES)}")
    d = Path(tls_dir).resolve()
    ca, cert, key = d / "ca.pem", d / f"{role}.pem", d / f"{role}-key.pem"
    for p in (ca, cert, key):
        if not p.is_file():
            raise BusConfigError(f"--tls-dir {d}: {p.name} is missing (pcnl-twin certs --out {d} --nodes {role},...)")
    if role == ROUTER_ROLE:
        if router:
            raise BusConfigError("the router role takes --listen, not --router")
        mode, listen, connect = "router", list(listen) or ["tls/0.0.0.0:7447"], list(connect)
    elif router:
        if listen or connect:
            raise BusConfigError("a node behind the router connects to it only: give --router or --listen/--connect")
        mode, listen, connect = "client", [], [router]
    else:
        mode, listen, connect = "peer", list(listen), list(connect)
    out: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(ca),
                    "enable_mtls": True,
                    "listen_certificate": str(cert),
                    "listen_private_key": str(key),
                    "connect_certificate": str(cert),
                    "connect_private_key": str(key),
                    "verify_name_on_connect": True,
                    "close_link_on_expiration": True,
                }
            }
        },
        "access_control": lab_acl(Keys(prefix), approvers=approvers, operators=operators),
    }
    if mode == "client":
        out["connect"]["timeout_ms"] = ROUTER_WAIT_MS
        out["connect"]["exit_on_failure"] = True
    if time_base is not None:
        try:
            out["metadata"] = {TIME_BASE_KEY: clock.parse_time_base(time_base).value}
        except clock.ClockConfigError as exc:
            raise BusConfigError(str(exc)) from exc
    return out


_COMMENTS = {
    "metadata": [
        "pcnl_time_base: what record stamps are (docs/deploying.md, Time base). synced: the wall clock, for a lab",
        "whose machines are synchronised by chrony or PTP (check with `chronyc tracking`); monotonic: one machine.",
        "Every node of the lab must use the same; a node refuses records stamped in another base.",
    ],
    "mode": [
        "peer: direct links to the nodes given; client: everything through the lab's router (star layout);",
        "router: `pcnl-twin router` only. A client does not listen.",
    ],
    "listen": ["Endpoints this node accepts links on. Another machine reaches it only over tls/."],
    "connect": [
        "Endpoints this node dials (the router, in the star layout). The dialled name or address must be in",
        "the other end's certificate (verify_name_on_connect): `pcnl-twin certs --host router=ADDRESS`.",
    ],
    "scouting": ["No discovery: a node links only with the endpoints above (multicast would need --insecure-network)."],
    "transport": [
        "Mutual TLS: this node shows its certificate (common name = its role, what the ACL knows it by) and",
        "accepts only peers whose certificate the lab CA signed. Keep the private key on this machine (mode 600).",
    ],
    "access_control": [
        "Who may say what (default deny), matched by the peer's certificate common name. Every node and the",
        "router enforce the same table on their own links: twin -> approvals, verdicts, status, force;",
        "meca500 -> robot state and events; falcon -> Falcon state and events; operator -> operator commands;",
        "viewer, recorder -> nothing (they subscribe only); router -> what it forwards. Edit it to allow",
        "other operators; the Meca500 driver refuses to start if its --approver or --operator is not allowed here.",
    ],
}


def role_config_text(role: str, config: dict[str, Any], header: Sequence[str] = ()) -> str:
    """The commented JSON5 text of a role's configuration (what ``pcnl-twin zenoh-config`` writes)."""
    lines = [f"// pcnl-twin Zenoh configuration for the {role} node.", *(f"// {h}" for h in header)]
    lines.append(
        f"// Use it as: --zenoh-config FILE (merged over pcnl-twin's defaults). Roles: {', '.join(NODE_ROLES)}."
    )
    lines.append("{")
    items = list(config.items())
    for i, (key, value) in enumerate(items):
        for c in _COMMENTS.get(key, ()):
            lines.append(f"  // {c}")
        body = json.dumps(value, indent=2).replace("\n", "\n  ")
        lines.append(f"  {key}: {body}{',' if i < len(items) - 1 else ''}")
    lines.append("}")
    return "\n".join(lines) + "\n"
