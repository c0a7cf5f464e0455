"""Who may say what on the lab's Zenoh network: the access-control rules every node enforces.

Zenoh's ``access_control`` (default deny) matches the peer at the other end of each link by
the common name of its TLS certificate (``cert_common_names``; mutual TLS makes every peer show
one). :func:`lab_acl` builds the rules the product ships; every node (and the router) applies
the same table to its own links:

======================  =====================================================================
certificate CN          may put on (``<prefix>/...``)
======================  =====================================================================
``twin`` (approver)     ``twin/approved`` (the approval key: only the ``approvers``)
``twin``                ``twin/request``, ``twin/verdict``, ``twin/status``, ``twin/event``,
                        ``falcon/force``, ``falcon/guidance``
``meca500``             ``meca500/state``, ``meca500/event``
``falcon``              ``falcon/state``, ``falcon/event``
``operator`` (allowed)  ``meca500/operator`` (only the ``operators`` the lab allows)
``viewer``, ``recorder``  nothing
``router``              what any of the above may put (it forwards; it filtered by origin)
======================  =====================================================================

Every lab subject may subscribe to anything under the prefix and be sent what it subscribed
to; nothing else (queries, liveliness, other key spaces) is allowed, and a certificate whose
common name is none of these gets nothing at all. A put the rules refuse is dropped by the
receiving peer before any subscriber sees it. Through a router a node sees only the router's
certificate: the router checks the origin, the node trusts the router's forwarding (the
records' tags and each consumer's sender rules, :mod:`drivers.guard`, still apply).

``--approver`` and ``--operator`` name identities the records carry (``twin-node``,
``operator``); :func:`common_name_for` maps the product's record identities to the
certificate names of their roles (``twin-node`` -> ``twin``), any other name is its own
certificate name.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from drivers.wire import Keys

#: the roles a node can run as (the certificate common names the ACL knows)
NODE_ROLES = ("twin", "falcon", "meca500", "viewer", "operator", "recorder")
ROUTER_ROLE = "router"
ROLES = (*NODE_ROLES, ROUTER_ROLE)

#: the product's record identities (``Encoder`` sender names) -> the role whose certificate they run under
RECORD_IDENTITY_ROLES = {
    "twin-node": "twin",
    "falcon-driver": "falcon",
    "meca500-driver": "meca500",
    "operator": "operator",
}

#: the Zenoh messages a rule may allow (everything else stays denied)
PUT = "put"
DECLARE_SUBSCRIBER = "declare_subscriber"


def common_name_for(identity: str) -> str:
    """The certificate common name of the node that sends as record identity ``identity``."""
    return RECORD_IDENTITY_ROLES.get(identity, identity)


def role_put_keys(keys: Keys) -> dict[str, tuple[str, ...]]:
    """The keys each role publishes (the approval key apart: see :func:`lab_acl`)."""
    return {
        "twin": (
            keys.joint_request,
            keys.gate_verdict,
            keys.twin_status,
            keys.twin_event,
            keys.falcon_force,
            keys.falcon_guidance,
        ),
        "meca500": (keys.robot_state, keys.robot_event),
        "falcon": (keys.falcon_state, keys.falcon_event),
        "operator": (),
        "viewer": (),
        "recorder": (),
    }


def _unique(names: Iterable[str]) -> list[str]:
    out: list[str] = []
    for n in names:
        if n not in out:
            out.append(n)
    return out


def lab_acl(
    keys: Keys = Keys(),
    approvers: Sequence[str] = ("twin",),
    operators: Sequence[str] = ("operator",),
    extra_subjects: Sequence[str] = (),
) -> dict[str, Any]:
    """The ``access_control`` section (a JSON-able dict) for every node and router of a lab.

    ``approvers``: certificate names allowed to put approvals; ``operators``: those allowed to
    put operator commands; ``extra_subjects``: more certificate names that may only subscribe
    (a lab's second viewer, say)."""
    approvers, operators = _unique(approvers), _unique(operators)
    if not approvers:
        raise ValueError("the ACL needs at least one approver (the twin's certificate name)")
    puts: dict[str, list[str]] = {role: list(k) for role, k in role_put_keys(keys).items()}
    for name in approvers:
        puts.setdefault(name, []).append(keys.approved_command)
    for name in operators:
        puts.setdefault(name, []).append(keys.robot_operator)
    for name in extra_subjects:
        puts.setdefault(name, [])
    forwarded = _unique(k for ks in puts.values() for k in ks)
    puts[ROUTER_ROLE] = forwarded
    everything = f"{keys.prefix}/**"
    rules: list[dict[str, Any]] = [
        {
            "id": "subscribe",
            "messages": [DECLARE_SUBSCRIBER],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [everything],
        },
        {"id": "deliver", "messages": [PUT], "flows": ["egress"], "permission": "allow", "key_exprs": [everything]},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name, put_keys in puts.items():
        subjects.append({"id": name, "cert_common_names": [name]})
        granted = ["subscribe", "deliver"]
        if put_keys:
            rules.append(
                {
                    "id": f"put-{name}",
                    "messages": [PUT],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": list(put_keys),
                }
            )
            granted.append(f"put-{name}")
        policies.append({"id": f"lab-{name}", "rules": granted, "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def allowed_puts(acl: dict[str, Any], common_name: str) -> tuple[str, ...]:
    """The key expressions ``acl`` lets a peer with certificate ``common_name`` put on (for people)."""
    subject_ids = {s["id"] for s in acl.get("subjects", ()) if common_name in s.get("cert_common_names", ())}
    rules = {r["id"]: r for r in acl.get("rules", ())}
    out: list[str] = []
    for policy in acl.get("policies", ()):
        if subject_ids & set(policy.get("subjects", ())):
            for rid in policy.get("rules", ()):
                rule = rules.get(rid, {})
                if PUT in rule.get("messages", ()) and "ingress" in rule.get("flows", ()):
                    if rule.get("permission") == "allow":
                        out.extend(rule.get("key_exprs", ()))
    return tuple(_unique(out))
