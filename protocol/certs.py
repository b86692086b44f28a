"""A swarm's public-key infrastructure: one CA, and a certificate per member.

Every Zenoh link of a secure swarm is mutually authenticated TLS (``protocol.zenoh_config``):
both ends present a certificate signed by the swarm CA, and the access control
(:mod:`protocol.access_control`) knows each member by its certificate's common name:

=============== ================================================================
common name     member
=============== ================================================================
``a0``, ``a1``  an agent; its id is the common name (covis ids, as in the keys)
``router``      the ``covis router`` of the swarm
``world``       the simulator (publishes every agent's vio/depth and sim/truth)
``observer``    read-only tools (evaluation, dashboards): may only subscribe
=============== ================================================================

Keys are EC P-256 (the curve every TLS stack speaks, fast on small CPUs). Member certificates
carry both serverAuth and clientAuth (every member may listen and connect), the subject
alternative names ``localhost``, ``127.0.0.1``, ``::1`` and the given hosts (a connecting side
checks the name it dialled against them), and a validity of ``days`` from ``now``. The CA is
a path-length-0 CA that can only sign member certificates.

Pure: time is an argument; the only randomness is the operating system's CSPRNG inside
``cryptography`` (keys and serial numbers must never come from a seeded generator). Writing
the files (and their permissions) is the job of ``covis certs``.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocol.errors import ConfigError
from protocol.keys import validate_ident

ROUTER = "router"
WORLD = "world"
OBSERVER = "observer"
ROLES = (ROUTER, WORLD, OBSERVER)
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")
ORGANIZATION = "covis swarm"
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                       r"[A-Za-z0-9])?)*$")
_CLOCK_SKEW = dt.timedelta(hours=1)  # valid from an hour before ``now``: hosts' clocks differ


@dataclass(frozen=True)
class Credential:
    """One member's (or the CA's) certificate and private key, PEM encoded."""

    name: str  # the certificate's common name
    cert_pem: bytes
    key_pem: bytes


@dataclass(frozen=True)
class SwarmPki:
    """The CA and the member credentials of one swarm."""

    swarm: str
    ca: Credential
    members: dict[str, Credential] = field(default_factory=dict)

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(n for n in self.members if n not in ROLES)


def validate_hosts(hosts: Iterable[str], field_name: str = "--hosts") -> tuple[str, ...]:
    """Host names or IP addresses for certificates; a ConfigError names a bad one."""
    out = []
    for i, host in enumerate(hosts):
        host = host.strip()
        if not host:
            continue
        if not (_is_ip(host) or _HOSTNAME.match(host)):
            raise ConfigError(f"{field_name}[{i}]", f"{host!r} is not a host name or IP address")
        out.append(host)
    return tuple(dict.fromkeys(out))


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def member_names(agents: Sequence[str], *, world: bool = True, observer: bool = True) -> tuple[str, ...]:
    """The common names of a swarm: its agents (validated ids), then the router, world, observer."""
    ids = []
    for i, agent in enumerate(agents):
        try:
            ids.append(validate_ident(agent, f"agents[{i}]"))
        except Exception as err:
            raise ConfigError(f"agents[{i}]", getattr(err, "problem", str(err))) from None
        if agent in ROLES:
            raise ConfigError(f"agents[{i}]", f"{agent!r} is reserved for the {agent} certificate")
    if len(set(ids)) != len(ids):
        raise ConfigError("agents", "agent ids must be distinct")
    if not ids:
        raise ConfigError("agents", "a swarm needs at least one agent")
    return (*ids, ROUTER, *((WORLD,) if world else ()), *((OBSERVER,) if observer else ()))


def new_ca(swarm: str, now: dt.datetime, days: int) -> Credential:
    """A fresh CA for ``swarm``: valid ``days`` from ``now``; signs member certificates only."""
    validate_ident(swarm, "swarm")
    _check_days(days)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                      x509.NameAttribute(NameOID.COMMON_NAME, f"covis {swarm} CA")])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW).not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage("digital_signature", "key_cert_sign", "crl_sign"), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return Credential(name.rfc4514_string(), _cert_pem(cert), _key_pem(key))


def new_member(ca: Credential, common_name: str, hosts: Sequence[str], now: dt.datetime, days: int) -> Credential:
    """A member certificate ``common_name`` signed by ``ca``, for TLS servers and clients."""
    _check_days(days)
    ca_cert = x509.load_pem_x509_certificate(ca.cert_pem)
    ca_key = serialization.load_pem_private_key(ca.key_pem, password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    names = []
    for host in (*DEFAULT_HOSTS, *validate_hosts(hosts)):
        entry = x509.IPAddress(ipaddress.ip_address(host)) if _is_ip(host) else x509.DNSName(host)
        if entry not in names:
            names.append(entry)
    not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)  # never outlive the CA
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                                 x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW).not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage("digital_signature", "key_agreement"), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return Credential(common_name, _cert_pem(cert), _key_pem(key))


def issue_swarm(swarm: str, agents: Sequence[str], *, hosts: Sequence[str] = (), now: dt.datetime, days: int = 365,
                ca: Credential | None = None, keep: dict[str, Credential] | None = None,
                world: bool = True, observer: bool = True) -> SwarmPki:
    """The CA (``ca``, or a new one) and a certificate for every member of ``swarm``.

    ``keep``: existing member credentials to reuse instead of issuing new ones (for adding
    agents to a swarm whose other members already hold their certificates).
    """
    names = member_names(agents, world=world, observer=observer)
    hosts = validate_hosts(hosts)
    ca = ca or new_ca(swarm, now, days)
    keep = keep or {}
    members = {n: keep[n] if n in keep else new_member(ca, n, hosts, now, days) for n in names}
    return SwarmPki(swarm, ca, members)


def common_name(cert_pem: bytes) -> str:
    """The subject common name of a PEM certificate."""
    cert = x509.load_pem_x509_certificate(cert_pem)
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def signed_by(cert_pem: bytes, ca: Credential) -> bool:
    """Whether the certificate was issued by (and verifies against) the CA."""
    cert = x509.load_pem_x509_certificate(cert_pem)
    ca_cert = x509.load_pem_x509_certificate(ca.cert_pem)
    try:
        cert.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        return False
    return True


def _key_usage(*allowed: str) -> x509.KeyUsage:
    flags = ("digital_signature", "content_commitment", "key_encipherment", "data_encipherment", "key_agreement",
             "key_cert_sign", "crl_sign", "encipher_only", "decipher_only")
    return x509.KeyUsage(**{f: f in allowed for f in flags})


def _check_days(days: int) -> None:
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 3650:
        raise ConfigError("days", f"must be a whole number of days in [1, 3650], got {days!r}")


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
