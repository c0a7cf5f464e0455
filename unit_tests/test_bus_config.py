"""The bus configuration every node builds from its arguments (drivers/bus_config.py), the lab ACL
(drivers/zenoh_acl.py), the lab certificates (twin/lab/certs.py) and their subcommands.

Nothing here opens a network link except the insecure-network test's loopback session.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import stat

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from drivers import wire
from drivers.auth import AuthKey
from drivers.bus import ZenohBus
from drivers.bus_config import (
    BusConfigError,
    add_bus_arguments,
    bus_from_args,
    endpoint_problem,
    plan_bus,
    plan_from_args,
    role_config,
    role_config_text,
)
from drivers.zenoh_acl import ROLES, allowed_puts, common_name_for, lab_acl
from twin.cli import main as cli_main
from twin.lab.certs import (
    CertificateError,
    make_ca,
    make_node_certificate,
    write_credential,
    write_lab_certificates,
)
from twin.rig import free_tcp_port

KEYS = wire.Keys("lab")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """A lab's certificates (every product role) made once for the module."""
    return write_lab_certificates(
        tmp_path_factory.mktemp("certs"), ["twin", "falcon", "meca500", "viewer", "operator", "router"]
    )


@pytest.fixture(autouse=True)
def _no_process_flags():
    yield
    wire.set_process_flags(0)


def _write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text)
    return path


def _tls_file(tmp_path, certs, role="twin", listen=("tls/127.0.0.1:7447",), **tls_overrides):
    cfg = role_config(role, certs.directory, listen=list(listen), prefix="lab")
    cfg["transport"]["link"]["tls"].update(tls_overrides)
    return _write(tmp_path, f"{role}.json5", role_config_text(role, cfg))


def _args(argv):
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    p.add_argument("--prefix", default="lab")
    p.add_argument("--approver", default=None)
    p.add_argument("--operator", action="append", default=None)
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- defaults and merging


def test_the_defaults_are_peer_mode_on_loopback_with_scouting_off():
    plan = plan_bus("twin", listen=["tcp/127.0.0.1:7447"])
    cfg = plan.config
    assert plan.mode == "peer" and plan.listen == ("tcp/127.0.0.1:7447",) and plan.connect == ()
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert not plan.mtls and plan.acl is None and not plan.insecure_network
    assert json.loads(cfg.get_json("access_control"))["enabled"] is False
    assert plan_bus("router", listen=["tcp/127.0.0.1:7447"]).mode == "router"


def test_the_file_wins_where_it_says_something_and_the_defaults_stay_elsewhere(tmp_path):
    f = _write(
        tmp_path,
        "lab.json5",
        """{ // a lab's own file, JSON5 with comments and trailing commas
          mode: "client",
          connect: { endpoints: ["tcp/127.0.0.1:7999"], },
          scouting: { gossip: { enabled: true } },
          transport: { link: { tx: { lease: 3000 } } },
        }""",
    )
    plan = plan_bus("falcon", connect=["tcp/127.0.0.1:7998"], config_file=f)
    cfg = plan.config
    assert plan.mode == "client"
    assert plan.connect == ("tcp/127.0.0.1:7999", "tcp/127.0.0.1:7998")  # the command line adds to the file
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is True  # set by the file
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False  # not set: the product's default
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(cfg.get_json("listen/endpoints")) == []  # Zenoh's default would listen on every interface


def test_every_node_uses_the_products_small_link_batches_unless_its_file_sets_its_own(tmp_path):
    from drivers.bus import ZENOH_LINK_BATCH_BYTES, loopback_config

    for cfg in (plan_bus("twin", listen=["tcp/127.0.0.1:7447"]).config, loopback_config(["tcp/127.0.0.1:7447"])):
        assert json.loads(cfg.get_json("transport/link/tx/batch_size")) == ZENOH_LINK_BATCH_BYTES
        assert json.loads(cfg.get_json("transport/link/rx/buffer_size")) == ZENOH_LINK_BATCH_BYTES
    f = _write(tmp_path, "lab.json5", "{ transport: { link: { tx: { batch_size: 16384 } } } }")
    cfg = plan_bus("twin", listen=["tcp/127.0.0.1:7447"], config_file=f).config
    assert json.loads(cfg.get_json("transport/link/tx/batch_size")) == 16384
    assert json.loads(cfg.get_json("transport/link/rx/buffer_size")) == 16384  # never smaller than a batch


def test_a_broken_or_missing_file_is_named(tmp_path):
    bad = _write(tmp_path, "bad.json5", "{ mode: 'peer', listen: ")
    with pytest.raises(BusConfigError, match=r"--zenoh-config .*bad\.json5: not a valid Zenoh configuration"):
        plan_bus("twin", config_file=bad)
    with pytest.raises(BusConfigError, match=r"--zenoh-config .*nope\.json5: no such file"):
        plan_bus("twin", config_file=tmp_path / "nope.json5")
    unknown = _write(tmp_path, "unknown.json5", "{ mode: 'peer', no_such_section: { x: 1 } }")
    with pytest.raises(BusConfigError, match="unknown.json5"):
        plan_bus("twin", config_file=unknown)


def test_modes_and_roles_must_agree(tmp_path):
    with pytest.raises(BusConfigError, match="unknown bus role"):
        plan_bus("robot")
    router_file = _write(tmp_path, "r.json5", "{ mode: 'router' }")
    with pytest.raises(BusConfigError, match="mode 'router' is for `pcnl-twin router`"):
        plan_bus("twin", config_file=router_file)
    peer_file = _write(tmp_path, "p.json5", "{ mode: 'peer' }")
    with pytest.raises(BusConfigError, match="the router role runs in mode 'router'"):
        plan_bus("router", config_file=peer_file)
    client_file = _write(tmp_path, "c.json5", "{ mode: 'client' }")
    with pytest.raises(BusConfigError, match="a client does not listen"):
        plan_bus("twin", listen=["tcp/127.0.0.1:7447"], config_file=client_file)


# ----------------------------------------------------------------------------- the endpoint policy


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447", "udp/127.0.0.1:7447", "tcp/127.0.0.1:7447#iface=lo"],
)
def test_loopback_tcp_and_udp_are_allowed_without_configuration(endpoint):
    assert endpoint_problem(endpoint) is None
    plan_bus("twin", listen=[endpoint])


@pytest.mark.parametrize(
    "endpoint", ["tcp/10.0.0.5:7447", "tcp/0.0.0.0:7447", "udp/192.168.1.4:7447", "tcp/lab-pc:7447"]
)
def test_plain_tcp_to_another_machine_is_refused_with_what_to_do(endpoint):
    with pytest.raises(BusConfigError) as err:
        plan_bus("meca500", connect=[endpoint])
    text = str(err.value)
    assert endpoint in text and "not loopback" in text and "tls/" in text and "--insecure-network" in text
    assert plan_bus("meca500", connect=[endpoint], insecure_network=True).insecure_network


@pytest.mark.parametrize("endpoint", ["quic/127.0.0.1:7447", "ws/127.0.0.1:80", "unixsock-stream//tmp/x", "7447"])
def test_other_protocols_and_non_endpoints_are_refused(endpoint):
    with pytest.raises(BusConfigError, match="not allowed|not an endpoint"):
        plan_bus("twin", listen=[endpoint], insecure_network=True)


def test_multicast_scouting_needs_the_insecure_flag(tmp_path):
    f = _write(tmp_path, "m.json5", "{ scouting: { multicast: { enabled: true } } }")
    with pytest.raises(BusConfigError, match="multicast scouting"):
        plan_bus("viewer", config_file=f)
    assert plan_bus("viewer", config_file=f, insecure_network=True).insecure_network


def test_insecure_network_warns_and_marks_every_record(caplog):
    args = _args(["--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--insecure-network"])
    key = AuthKey.generate()
    assert wire.decode(wire.Encoder("x", key).encode(wire.FalconForce((0.0, 0.0, 0.0))), key).flags == 0
    with caplog.at_level(logging.WARNING, logger="pcnl.bus"):
        bus = bus_from_args(args, "falcon")
    try:
        assert any("--insecure-network" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
        rec = wire.decode(wire.Encoder("x", key).encode(wire.FalconForce((0.0, 0.0, 0.0))), key)
        assert rec.flags & wire.RecordFlags.INSECURE_NETWORK
    finally:
        bus.close()


def test_zenohbus_takes_endpoints_or_a_config_not_both():
    with pytest.raises(ValueError, match="not both"):
        ZenohBus(listen=["tcp/127.0.0.1:7447"], config=zenoh.Config())
    with pytest.raises(ValueError, match="not on loopback"):
        ZenohBus(listen=["tcp/10.0.0.5:7447"])


# ----------------------------------------------------------------------------- mutual TLS


def test_a_generated_role_file_plans_mutual_tls_with_the_lab_acl(tmp_path, certs):
    plan = plan_bus("twin", config_file=_tls_file(tmp_path, certs), prefix="lab")
    assert plan.mtls and plan.certificate_cn == "twin" and plan.acl is not None and plan.acl["enabled"]
    assert "mutual TLS as 'twin'" in plan.describe()
    assert json.loads(plan.config.get_json("transport/link/tls/enable_mtls")) is True


def test_tls_without_mutual_authentication_is_refused(tmp_path, certs):
    f = _write(
        tmp_path,
        "t.json5",
        f"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: '{certs.ca_certificate}' }} }} }} }}",
    )
    with pytest.raises(BusConfigError, match="enable_mtls: true"):
        plan_bus("twin", listen=["tls/127.0.0.1:7447"], config_file=f)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("listen_private_key", None, "needs transport.link.tls.listen_private_key"),
        ("listen_certificate", "/nonexistent/twin.pem", "no such file"),
        ("root_ca_certificate", "KEYFILE", "not a PEM certificate"),
    ],
)
def test_tls_files_are_checked_before_zenoh_sees_them(tmp_path, certs, field, value, match):
    value = {"KEYFILE": str(certs.directory / "twin-key.pem")}.get(value, value)
    with pytest.raises(BusConfigError, match=match):
        plan_bus("twin", config_file=_tls_file(tmp_path, certs, **{field: value}))


def test_another_roles_certificate_is_refused(tmp_path, certs):
    d = certs.directory
    f = _tls_file(
        tmp_path, certs, listen_certificate=str(d / "falcon.pem"), listen_private_key=str(d / "falcon-key.pem")
    )
    with pytest.raises(BusConfigError, match=r"falcon\.pem is the 'falcon' node's; a twin node needs its own"):
        plan_bus("twin", config_file=f)


def test_a_private_key_others_can_read_is_refused(tmp_path, certs):
    key = tmp_path / "twin-key.pem"
    key.write_bytes((certs.directory / "twin-key.pem").read_bytes())
    os.chmod(key, 0o644)
    with pytest.raises(BusConfigError, match="can be read by others.*chmod 600"):
        plan_bus("twin", config_file=_tls_file(tmp_path, certs, listen_private_key=str(key)))


def test_a_key_that_is_not_the_certificates_is_refused(tmp_path, certs):
    with pytest.raises(BusConfigError, match="is not the key of certificate"):
        plan_bus(
            "twin", config_file=_tls_file(tmp_path, certs, listen_private_key=str(certs.directory / "falcon-key.pem"))
        )


def test_an_expired_certificate_or_one_from_another_ca_is_refused_at_start(tmp_path, certs):
    other = make_ca()
    write_credential(tmp_path, "twin", make_node_certificate(other, "twin"))
    with pytest.raises(BusConfigError, match="is not signed by the CA"):
        plan_bus(
            "twin",
            config_file=_tls_file(
                tmp_path,
                certs,
                listen_certificate=str(tmp_path / "twin.pem"),
                listen_private_key=str(tmp_path / "twin-key.pem"),
            ),
        )
    from cryptography.hazmat.primitives import serialization

    from twin.lab.certs import Credential

    ca = Credential(
        x509.load_pem_x509_certificate(certs.ca_certificate.read_bytes()),
        serialization.load_pem_private_key(certs.ca_private_key.read_bytes(), None),
    )
    old_dir = tmp_path / "old"
    old_dir.mkdir()
    past = dt.datetime.now(dt.UTC) - dt.timedelta(days=10)
    write_credential(old_dir, "twin", make_node_certificate(ca, "twin", valid_days=1, not_before=past))
    with pytest.raises(BusConfigError, match="not now: make a new one"):
        plan_bus(
            "twin",
            config_file=_tls_file(
                tmp_path,
                certs,
                listen_certificate=str(old_dir / "twin.pem"),
                listen_private_key=str(old_dir / "twin-key.pem"),
            ),
        )


# ----------------------------------------------------------------------------- the ACL


def test_the_lab_acl_lets_each_role_put_only_on_its_own_keys():
    acl = lab_acl(KEYS)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert KEYS.approved_command in allowed_puts(acl, "twin")
    assert KEYS.gate_verdict in allowed_puts(acl, "twin") and KEYS.falcon_force in allowed_puts(acl, "twin")
    assert set(allowed_puts(acl, "meca500")) == {KEYS.robot_state, KEYS.robot_event}
    assert set(allowed_puts(acl, "falcon")) == {KEYS.falcon_state, KEYS.falcon_event}
    assert allowed_puts(acl, "operator") == (KEYS.robot_operator,)
    assert allowed_puts(acl, "viewer") == () and allowed_puts(acl, "recorder") == ()
    assert allowed_puts(acl, "intruder") == ()
    everyone_puts = {k for cn in ("twin", "meca500", "falcon", "operator") for k in allowed_puts(acl, cn)}
    assert set(allowed_puts(acl, "router")) == everyone_puts
    for cn in ("twin", "meca500", "falcon", "operator", "viewer", "recorder", "router"):
        assert KEYS.approved_command not in allowed_puts(acl, cn) or cn in ("twin", "router")
    # every rule names only the prefix's keys, and no query, liveliness or delete is allowed to anyone
    for rule in acl["rules"]:
        assert all(k.startswith("lab/") for k in rule["key_exprs"])
        assert set(rule["messages"]) <= {"put", "declare_subscriber"}
    zenoh.Config().insert_json5("access_control", json.dumps(acl))  # Zenoh accepts it


def test_only_the_twin_and_the_router_may_put_haptic_guidance():
    acl = lab_acl(KEYS, approvers=["twin"], operators=["operator"], extra_subjects=["viewer-2"])
    allowed = {cn for cn in (*ROLES, "viewer-2", "intruder") if KEYS.falcon_guidance in allowed_puts(acl, cn)}
    assert allowed == {"twin", "router"}


def test_approvers_and_operators_are_the_labs_choice():
    acl = lab_acl(KEYS, approvers=["twin-b"], operators=["nurse", "surgeon"])
    assert KEYS.approved_command in allowed_puts(acl, "twin-b")
    assert KEYS.approved_command not in allowed_puts(acl, "twin")
    assert allowed_puts(acl, "nurse") == (KEYS.robot_operator,) == allowed_puts(acl, "surgeon")
    assert KEYS.robot_operator not in allowed_puts(acl, "operator")
    assert common_name_for("twin-node") == "twin" and common_name_for("operator") == "operator"
    assert common_name_for("twin-b") == "twin-b"
    with pytest.raises(ValueError, match="at least one approver"):
        lab_acl(KEYS, approvers=[])


def test_the_drivers_approver_and_operators_must_be_admitted_by_the_files_acl(tmp_path, certs):
    f = _tls_file(tmp_path, certs, role="meca500")
    plan = plan_from_args(_args(["--zenoh-config", str(f), "--approver", "twin-node"]), "meca500")
    assert KEYS.approved_command in allowed_puts(plan.acl, "twin")
    with pytest.raises(
        BusConfigError, match=r"does not let the certificate 'twin-b' \(--approver\) put on lab/twin/approved"
    ):
        plan_from_args(_args(["--zenoh-config", str(f), "--approver", "twin-b"]), "meca500")
    with pytest.raises(BusConfigError, match=r"'nurse' \(--operator\)"):
        plan_from_args(_args(["--zenoh-config", str(f), "--operator", "nurse"]), "meca500")


def test_a_file_without_an_acl_gets_the_lab_acl_built_from_the_nodes_identities(tmp_path, certs):
    cfg = role_config("meca500", certs.directory, listen=["tls/127.0.0.1:7447"], prefix="lab")
    del cfg["access_control"]
    f = _write(tmp_path, "noacl.json5", role_config_text("meca500", cfg))
    plan = plan_from_args(_args(["--zenoh-config", str(f), "--operator", "nurse"]), "meca500")
    assert plan.acl is not None and allowed_puts(plan.acl, "nurse") == (KEYS.robot_operator,)
    assert json.loads(plan.config.get_json("access_control"))["enabled"] is True


# ----------------------------------------------------------------------------- certificates


def test_lab_certificates_have_the_role_as_common_name_both_usages_and_private_keys(tmp_path):
    made = write_lab_certificates(tmp_path / "c", ["twin", "router"], hosts={"router": ["10.0.0.5", "lab-router"]})
    assert stat.S_IMODE(made.ca_private_key.stat().st_mode) == 0o600
    ca = x509.load_pem_x509_certificate(made.ca_certificate.read_bytes())
    for node in made.nodes:
        assert stat.S_IMODE(node.private_key.stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate(node.certificate.read_bytes())
        assert cert.subject.rfc4514_string() == f"CN={node.name}"
        cert.verify_directly_issued_by(ca)
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    router = x509.load_pem_x509_certificate((tmp_path / "c" / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "lab-router" in san.get_values_for_type(x509.DNSName)
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.5"}


def test_certificates_are_never_overwritten_and_bad_names_are_refused(tmp_path):
    write_lab_certificates(tmp_path, ["twin"])
    with pytest.raises(CertificateError, match="already exists"):
        write_lab_certificates(tmp_path, ["falcon"])
    for bad in (["Twin"], ["../x"], [], ["a", "a"]):
        with pytest.raises(CertificateError):
            write_lab_certificates(tmp_path / "new", bad)
    with pytest.raises(CertificateError, match="not among the nodes"):
        write_lab_certificates(tmp_path / "new2", ["twin"], hosts={"router": ["10.0.0.5"]})
    with pytest.raises(CertificateError, match="neither an IP address nor a DNS name"):
        write_lab_certificates(tmp_path / "new3", ["router"], hosts={"router": ["bad host!"]})


# ----------------------------------------------------------------------------- the subcommands


def test_pcnl_twin_certs_and_zenoh_config_make_a_lab_that_zenoh_loads(tmp_path, capsys):
    d = tmp_path / "certs"
    assert (
        cli_main(
            ["certs", "--out", str(d), "--nodes", "twin,falcon,meca500,viewer,router", "--host", "router=10.0.0.5"]
        )
        == 0
    )
    assert "keep it off the rig" in capsys.readouterr().out
    assert cli_main(["certs", "--out", str(d), "--nodes", "twin"]) == 2
    assert "already exists" in capsys.readouterr().err
    out = tmp_path / "router.json5"
    assert (
        cli_main(
            [
                "zenoh-config",
                "--role",
                "router",
                "--tls-dir",
                str(d),
                "--listen",
                "tls/10.0.0.5:7447",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "mutual TLS as 'router'" in capsys.readouterr().out
    text = out.read_text()
    assert text.startswith("// pcnl-twin Zenoh configuration for the router node.") and "// Who may say what" in text
    cfg = zenoh.Config.from_file(str(out))
    assert json.loads(cfg.get_json("mode")) == "router"
    for role in ("twin", "falcon", "meca500", "viewer"):
        f = tmp_path / f"{role}.json5"
        assert (
            cli_main(
                ["zenoh-config", "--role", role, "--tls-dir", str(d), "--router", "tls/10.0.0.5:7447", "--out", str(f)]
            )
            == 0
        )
        plan = plan_bus(role, config_file=f)
        assert plan.mode == "client" and plan.connect == ("tls/10.0.0.5:7447",) and plan.certificate_cn == role
    assert (
        cli_main(["zenoh-config", "--role", "twin", "--tls-dir", str(d), "--router", "tls/x:1", "--out", str(f)]) == 2
    )
    assert "already exists" in capsys.readouterr().err
    assert (
        cli_main(["zenoh-config", "--role", "operator", "--tls-dir", str(d), "--out", str(tmp_path / "op.json5")]) == 2
    )
    assert "operator.pem is missing" in capsys.readouterr().err
    assert not (tmp_path / "op.json5").exists()


def test_the_router_subcommand_refuses_a_plain_lab_endpoint(capsys):
    assert cli_main(["router", "--listen", "tcp/10.0.0.5:7447"]) == 2
    assert "--insecure-network" in capsys.readouterr().err
    assert cli_main(["router"]) == 2
    assert "at least one --listen" in capsys.readouterr().err


def test_every_node_takes_the_bus_options():
    import importlib

    for module in (
        "drivers.meca500.node",
        "drivers.falcon.node",
        "twin.cli.twin_node",
        "twin.cli.operator",
        "twin.cli.view",
    ):
        p = argparse.ArgumentParser()
        importlib.import_module(module).add_arguments(p)
        options = {o for a in p._actions for o in a.option_strings}
        assert {"--listen", "--connect", "--zenoh-config", "--insecure-network", "--time-base"} <= options, module


def test_role_files_refuse_mixed_layouts_and_set_a_bounded_wait_for_the_router(certs):
    cfg = role_config("falcon", certs.directory, router="tls/10.0.0.2:7447")
    assert cfg["mode"] == "client" and cfg["listen"]["endpoints"] == []
    assert cfg["connect"] == {"endpoints": ["tls/10.0.0.2:7447"], "timeout_ms": 30000, "exit_on_failure": True}
    assert role_config("router", certs.directory)["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    with pytest.raises(BusConfigError, match="connects to it only"):
        role_config("falcon", certs.directory, listen=["tls/127.0.0.1:1"], router="tls/10.0.0.2:7447")
    with pytest.raises(BusConfigError, match="takes --listen, not --router"):
        role_config("router", certs.directory, router="tls/10.0.0.2:7447")
    with pytest.raises(BusConfigError, match="unknown role"):
        role_config("robot", certs.directory)


# ----------------------------------------------------------------------------- the time base


@pytest.fixture
def _restore_time_base():
    from drivers import clock

    yield
    clock.set_time_base("monotonic")


def test_the_time_base_is_the_option_else_the_files_metadata_else_monotonic(tmp_path, certs):
    from drivers.clock import TimeBase

    assert plan_from_args(_args([]), "falcon").time_base is TimeBase.MONOTONIC
    assert plan_from_args(_args(["--time-base", "synced"]), "falcon").time_base is TimeBase.SYNCED
    f = tmp_path / "falcon.json5"
    f.write_text(
        role_config_text(
            "falcon", role_config("falcon", certs.directory, router="tls/127.0.0.1:7447", time_base="synced")
        )
    )
    assert "// pcnl_time_base: what record stamps are" in f.read_text()
    plan = plan_bus("falcon", config_file=f)
    assert plan.time_base is TimeBase.SYNCED and "time base synced" in plan.describe()
    assert plan_from_args(_args(["--zenoh-config", str(f), "--time-base", "synced"]), "falcon").time_base.value == (
        "synced"
    )
    with pytest.raises(BusConfigError, match="contradicts the file's metadata.pcnl_time_base synced"):
        plan_from_args(_args(["--zenoh-config", str(f), "--time-base", "monotonic"]), "falcon")
    bad = tmp_path / "bad.json5"
    bad.write_text(json.dumps({"metadata": {"pcnl_time_base": "gps"}}))
    with pytest.raises(BusConfigError, match=r"metadata.pcnl_time_base: unknown time base 'gps'"):
        plan_bus("falcon", config_file=bad)
    with pytest.raises(BusConfigError, match="unknown time base"):
        role_config("falcon", certs.directory, time_base="gps")
    assert "metadata" not in role_config("falcon", certs.directory)


def test_a_nodes_bus_sets_the_process_time_base_before_it_opens(_restore_time_base):
    from drivers import clock

    key = AuthKey.generate()
    bus = bus_from_args(_args(["--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--time-base", "synced"]), "falcon")
    try:
        assert clock.time_base() is clock.TimeBase.SYNCED
        rec = wire.decode(wire.Encoder("x", key).encode(wire.FalconForce((0.0, 0.0, 0.0))), key)
        assert rec.flags & wire.RecordFlags.SYNCED_TIME
    finally:
        bus.close()
    # a test's or a bench's own bus (open_bus) keeps the process's time base
    clock.set_time_base("monotonic")
    from drivers.bus_config import open_bus

    with open_bus(plan_bus("falcon", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], time_base="synced")):
        assert clock.time_base() is clock.TimeBase.MONOTONIC


def test_zenoh_config_writes_the_synced_time_base_for_a_lab_unless_told(tmp_path, certs, capsys):
    from drivers.clock import TimeBase

    out = tmp_path / "twin.json5"
    args = ["zenoh-config", "--role", "twin", "--tls-dir", str(certs.directory), "--router", "tls/10.0.0.5:7447"]
    assert cli_main([*args, "--out", str(out)]) == 0
    assert "time base synced" in capsys.readouterr().out
    assert plan_bus("twin", config_file=out).time_base is TimeBase.SYNCED
    assert cli_main([*args, "--out", str(out), "--force", "--time-base", "monotonic"]) == 0
    assert plan_bus("twin", config_file=out).time_base is TimeBase.MONOTONIC
