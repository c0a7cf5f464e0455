"""A lab certificate authority and one certificate per node, for labs without a PKI.

``pcnl-twin certs --out DIR --nodes twin,falcon,meca500,viewer`` (:mod:`twin.cli.certs`) calls
:func:`write_lab_certificates`. It writes into ``DIR``::

    ca.pem              the lab CA's certificate (every node gets a copy: it is what they trust)
    ca-key.pem          the lab CA's private key (mode 0600; keep it OFF the rig, it makes new nodes)
    <node>.pem          the node's certificate, common name = <node> (the role the ACL knows it by)
    <node>-key.pem      the node's private key (mode 0600; copy it to that node's machine only)

Every node certificate is good for both ends of a mutual-TLS link (server and client
authentication): a Zenoh peer listens and connects. Its subject alternative names are the node
name, ``localhost`` and ``127.0.0.1`` plus the host names or addresses given for it: a node
that others connect to (the router) needs the name or address they dial in its certificate,
since Zenoh checks it (``verify_name_on_connect``). Keys are ECDSA P-256 (what rustls, Zenoh's
TLS, handles fastest). Made with the ``cryptography`` library.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

#: the node names the product knows (a lab may add its own, e.g. a second viewer)
DEFAULT_NODES = ("twin", "falcon", "meca500", "viewer", "operator", "router")
CA_NAME = "pcnl-twin lab CA"
DEFAULT_VALID_DAYS = 365
_NODE_NAME = re.compile(r"^[a-z0-9][a-z0-9-]{0,62}$")


class CertificateError(ValueError):
    """A certificate that cannot be made or written (the message names the node or file and why)."""


@dataclass(frozen=True)
class Credential:
    """A certificate and its private key, in memory."""

    certificate: x509.Certificate
    private_key: ec.EllipticCurvePrivateKey

    @property
    def common_name(self) -> str:
        return str(self.certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)

    def certificate_pem(self) -> bytes:
        return self.certificate.public_bytes(serialization.Encoding.PEM)

    def private_key_pem(self) -> bytes:
        return self.private_key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )


@dataclass(frozen=True)
class NodeFiles:
    """Where one node's certificate and key were written."""

    name: str
    certificate: Path
    private_key: Path


@dataclass(frozen=True)
class LabCertificates:
    """What :func:`write_lab_certificates` wrote."""

    directory: Path
    ca_certificate: Path
    ca_private_key: Path
    nodes: tuple[NodeFiles, ...]
    not_after: dt.datetime


def check_node_name(name: str) -> str:
    """``name`` if it can be a node's common name and file name (lower-case letters, digits, '-')."""
    if not isinstance(name, str) or not _NODE_NAME.match(name):
        raise CertificateError(
            f"node name {name!r} is not usable: lower-case letters, digits and '-', starting with a letter or digit"
        )
    return name


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(microsecond=0)


def make_ca(
    common_name: str = CA_NAME,
    valid_days: float = DEFAULT_VALID_DAYS * 5,
    not_before: dt.datetime | None = None,
) -> Credential:
    """A self-signed lab CA (may sign node certificates only: path length 0)."""
    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or _now() - dt.timedelta(minutes=5)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Credential(cert, key)


def _san(name: str, hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    entries: list[x509.GeneralName] = []
    seen: set[str] = set()
    for host in (name, "localhost", "127.0.0.1", *hosts):
        host = host.strip()
        if not host or host in seen:
            continue
        seen.add(host)
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?$", host):
                raise CertificateError(
                    f"host {host!r} for node {name!r} is neither an IP address nor a DNS name"
                ) from None
            entries.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(entries)


def make_node_certificate(
    ca: Credential,
    name: str,
    hosts: Sequence[str] = (),
    valid_days: float = DEFAULT_VALID_DAYS,
    not_before: dt.datetime | None = None,
) -> Credential:
    """A node certificate signed by ``ca``: common name ``name``, server and client authentication.

    ``not_before`` (default: five minutes ago) and ``valid_days`` set its validity; tests make an
    expired one with a start in the past."""
    check_node_name(name)
    if not valid_days > 0:
        raise CertificateError(f"node {name!r}: valid_days must be > 0, got {valid_days}")
    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or _now() - dt.timedelta(minutes=5)
    ca_ski = ca.certificate.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca.certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=False,
                crl_sign=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .add_extension(_san(name, hosts), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
        .sign(ca.private_key, hashes.SHA256())
    )
    return Credential(cert, key)


def _write(path: Path, data: bytes, private: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    try:
        fd = os.open(path, flags, 0o600 if private else 0o644)
    except FileExistsError:
        raise CertificateError(f"{path} already exists; pcnl-twin certs never overwrites (use another --out)") from None
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def node_file_names(name: str) -> tuple[str, str]:
    """The certificate and key file names of a node inside a certificates folder."""
    return f"{name}.pem", f"{name}-key.pem"


def write_credential(directory: Path, name: str, credential: Credential) -> NodeFiles:
    """Write one node's certificate and key (mode 0600) into ``directory``; refuses to overwrite."""
    cert_name, key_name = node_file_names(check_node_name(name))
    cert_path, key_path = directory / cert_name, directory / key_name
    _write(key_path, credential.private_key_pem(), private=True)
    _write(cert_path, credential.certificate_pem(), private=False)
    return NodeFiles(name, cert_path, key_path)


def write_lab_certificates(
    out_dir: str | os.PathLike[str],
    nodes: Sequence[str] = DEFAULT_NODES,
    hosts: Mapping[str, Sequence[str]] | None = None,
    valid_days: float = DEFAULT_VALID_DAYS,
) -> LabCertificates:
    """Make a lab CA and one certificate per node in ``out_dir`` (created; files never overwritten).

    ``hosts`` maps a node name to the extra DNS names or IP addresses its certificate carries
    (the address others dial to reach it)."""
    names = [check_node_name(n.strip()) for n in nodes]
    if not names:
        raise CertificateError("no node names given (e.g. --nodes twin,falcon,meca500,viewer)")
    if len(set(names)) != len(names):
        raise CertificateError(f"node names repeat: {names}")
    hosts = dict(hosts or {})
    unknown = sorted(set(hosts) - set(names))
    if unknown:
        raise CertificateError(f"hosts given for {unknown}, which are not among the nodes {names}")
    if not valid_days > 0:
        raise CertificateError(f"valid_days must be > 0, got {valid_days}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ca = make_ca(valid_days=max(valid_days, DEFAULT_VALID_DAYS * 5))
    ca_cert, ca_key = out / "ca.pem", out / "ca-key.pem"
    for path in [ca_cert, ca_key, *(out / f for n in names for f in node_file_names(n))]:
        if path.exists():
            raise CertificateError(f"{path} already exists; pcnl-twin certs never overwrites (use another --out)")
    _write(ca_key, ca.private_key_pem(), private=True)
    _write(ca_cert, ca.certificate_pem(), private=False)
    written = []
    not_after = ca.certificate.not_valid_after_utc
    for name in names:
        cred = make_node_certificate(ca, name, hosts.get(name, ()), valid_days=valid_days)
        written.append(write_credential(out, name, cred))
        not_after = min(not_after, cred.certificate.not_valid_after_utc)
    return LabCertificates(out, ca_cert, ca_key, tuple(written), not_after)
