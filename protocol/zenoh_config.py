"""Transport configuration, and the one function that turns it into a Zenoh config.

:class:`TransportConfig` is what a user sets (TOML table ``[transport]`` or CLI flags);
:func:`zenoh_config_entries` maps it to Zenoh 1.x configuration paths and JSON values, and
:func:`build_zenoh_config` inserts them into a ``zenoh.Config``. Every Zenoh setting covis
relies on is made here, so TLS, access control and other hardening (issue 9) extend this one
place without touching any caller.

Defaults and why:

- ``mode`` peer: agents talk directly; ``client`` goes through ``covis router``.
- ``multicast_scouting`` off: multicast discovery connects to any covis (or other Zenoh)
  process on the LAN, which is surprising on a shared network, does not cross routed links,
  and is often blocked on radios. Deployments list explicit ``connect`` endpoints or use a
  router; turn it on for zero-configuration discovery on one trusted LAN. Gossip scouting
  (Zenoh's default) stays on, so peers connected to one seed learn about each other;
  ``gossip_scouting = false`` keeps a peer to its explicit ``connect`` links only (a fixed
  topology, e.g. the latency evaluation's links through a delay proxy).
- ``lease_ms`` 3000 (Zenoh: 10000): a peer whose process dies is reported gone as soon as its
  TCP link closes (milliseconds on one host); a peer that vanishes without closing the link
  (radio out of range, host powered off) is declared gone after at most one lease. Keep-alives
  go out four times per lease, so three consecutive losses are tolerated.
- ``shared_memory`` on: same-host peers (world server -> agent, the demo) pass large payloads
  through shared memory; it has no effect between hosts.
- ``connect`` retries forever, also in client mode, so that agents may start before the
  router and reconnect after it restarts.
- Zenoh's receive limit is set to ``decode_limits.max_bytes`` plus headroom, so a hostile
  peer cannot make Zenoh reassemble a gigabyte before the codec could refuse it.

Secure swarms (``tls_ca``, ``tls_cert``, ``tls_key``; see docs/secure_swarm.md): every link is
TLS with mutual authentication: this node presents its certificate when it listens and when
it connects, and accepts only peers whose certificate the swarm CA signed. Zenoh is then
restricted to the ``tls`` protocol, so no plain TCP link can be opened or accepted, and every
endpoint must be ``tls/``. The connecting side checks the host it dialled against the
certificate's names (``tls_verify_name``), and a link is closed when the peer's certificate
expires. ``access_control`` names a JSON5 file holding a Zenoh ``access_control`` section
(``covis certs`` writes one), which this node then enforces on its links by certificate
common name (:mod:`protocol.access_control`).
"""

from __future__ import annotations

import enum
import ipaddress
import json
import os
import re
import stat
from dataclasses import dataclass, field
from typing import Any

import zenoh

from protocol.codec import DecodeLimits
from protocol.config import require
from protocol.errors import ConfigError
from protocol.messages import MessageKind


class Mode(enum.Enum):
    """Zenoh node role."""

    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


class Congestion(enum.Enum):
    """What a publisher does when the link's queue is full.

    ``DROP`` (default) drops the new sample: the publisher never waits and a slow receiver
    never stalls it. ``BLOCK`` waits for room; use it only for lossless off-line recording.
    """

    DROP = "drop"
    BLOCK = "block"


_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
_ENDPOINT = re.compile(r"^(?P<proto>[a-z-]+)/(?P<address>[^?#\s]+)(?P<meta>[?#][^\s]*)?$")
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                       r"[A-Za-z0-9])?)*$")


def validate_endpoint(endpoint: object, field_name: str) -> str:
    """Check a Zenoh endpoint such as ``tcp/192.168.1.10:7447`` or ``tls/[::1]:7447``."""
    if not isinstance(endpoint, str):
        raise ConfigError(field_name, f"expected an endpoint string, got {type(endpoint).__name__}")
    match = _ENDPOINT.match(endpoint)
    if not match:
        raise ConfigError(field_name, f"{endpoint!r} is not an endpoint like 'tcp/10.0.0.2:7447'")
    proto, address = match["proto"], match["address"]
    if proto not in _PROTOCOLS:
        raise ConfigError(field_name, f"protocol {proto!r} is not one of {', '.join(_PROTOCOLS)}")
    if proto == "unixsock-stream":
        return endpoint
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(field_name, f"{endpoint!r} needs host:port with a port in 0-65535")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1].split("%")[0])
        except ValueError:
            raise ConfigError(field_name, f"{host!r} is not an IPv6 address") from None
    elif not _is_ipv4(host) and not _HOSTNAME.match(host):
        raise ConfigError(field_name, f"{host!r} is not an IPv4 address, [IPv6] address or host name")
    return endpoint


def _is_ipv4(host: str) -> bool:
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class RateLimits:
    """Maximum publish rate per key (one agent's one topic), in Hz; 0 disables a limit.

    A token bucket of ``burst`` publishes: a publisher may send ``burst`` samples back to
    back, then at most the rate on average; publishes beyond it are dropped and counted. The
    defaults sit well above the nominal rates (VIO 30-200 Hz, depth 15-30 Hz, maps 10 Hz,
    trajectories 10 Hz, status 1 Hz), so they only catch a runaway loop.
    """

    vio_hz: float = 400.0
    depth_hz: float = 60.0
    features_hz: float = 30.0
    trajectory_hz: float = 50.0
    status_hz: float = 10.0
    truth_hz: float = 1000.0
    burst: int = 3

    def __post_init__(self) -> None:
        for kind in MessageKind:
            value = self.rate_hz(kind)
            require(value >= 0.0, f"{kind.value}_hz", f"must be >= 0 (0 = unlimited), got {value}")
        require(self.burst >= 1, "burst", f"must be >= 1, got {self.burst}")

    def rate_hz(self, kind: MessageKind) -> float:
        return getattr(self, f"{kind.value}_hz")


@dataclass(frozen=True)
class TransportConfig:
    """How an agent, the world server or the router joins the Zenoh network (see module doc).

    ``listen``/``connect``: endpoints such as ``tcp/0.0.0.0:7447``; an empty ``listen`` takes
    Zenoh's default (peers on a random TCP port of every interface, routers on 7447).
    ``subscriber_queue``: samples buffered per subscription between Zenoh and the covis worker
    thread; when full the oldest is dropped (latest value wins), never blocking Zenoh.
    ``admin_space``: expose Zenoh's read-only admin space (used by ``covis router`` to print
    the endpoints it actually listens on). ``tls_ca``/``tls_cert``/``tls_key``: PEM files for
    mutually authenticated TLS (all three or none): the swarm CA, this node's certificate and
    its private key (readable by its owner only); endpoints must then use ``tls/``.
    ``tls_verify_name``: check that a dialled host name or address is one of the certificate's
    names (``covis certs --hosts``). ``access_control``: a JSON5 file with the Zenoh access
    control to enforce on this node's links (needs TLS: subjects are certificate names).
    """

    mode: Mode = Mode.PEER
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    shared_memory: bool = True
    lease_ms: int = 3000
    congestion: Congestion = Congestion.DROP
    subscriber_queue: int = 16
    rate_limits: RateLimits = field(default_factory=RateLimits)
    decode_limits: DecodeLimits = field(default_factory=DecodeLimits)
    admin_space: bool = False
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_verify_name: bool = True
    access_control: str | None = None

    def __post_init__(self) -> None:
        require(isinstance(self.mode, Mode), "mode", f"must be one of {', '.join(m.value for m in Mode)}")
        for name in ("listen", "connect"):
            endpoints = getattr(self, name)
            require(isinstance(endpoints, tuple), name, "must be a list of endpoints")
            for i, endpoint in enumerate(endpoints):
                validate_endpoint(endpoint, f"{name}[{i}]")
        require(500 <= self.lease_ms <= 600_000, "lease_ms", f"must be in [500, 600000], got {self.lease_ms}")
        require(1 <= self.subscriber_queue <= 4096, "subscriber_queue",
                f"must be in [1, 4096], got {self.subscriber_queue}")
        tls = (self.tls_ca, self.tls_cert, self.tls_key)
        require(all(t is None for t in tls) or all(isinstance(t, str) and t for t in tls), "tls_ca",
                "tls_ca, tls_cert and tls_key are given together or not at all")
        if self.tls:
            for name in ("listen", "connect"):
                for i, endpoint in enumerate(getattr(self, name)):
                    require(endpoint.startswith("tls/"), f"{name}[{i}]",
                            f"{endpoint!r}: a TLS node accepts and opens tls/ links only (e.g. tls/10.0.0.2:7447)")
        require(self.access_control is None or (isinstance(self.access_control, str) and self.access_control),
                "access_control", "must be the path of a JSON5 file")
        require(self.access_control is None or self.tls, "access_control",
                "needs tls_ca, tls_cert and tls_key: its subjects are certificate common names")

    @property
    def tls(self) -> bool:
        return self.tls_ca is not None


def zenoh_config_entries(cfg: TransportConfig) -> dict[str, Any]:
    """Zenoh configuration paths and their JSON values for ``cfg`` (pure; see the module doc)."""
    entries: dict[str, Any] = {
        "mode": cfg.mode.value,
        "scouting/multicast/enabled": cfg.multicast_scouting,
        "scouting/gossip/enabled": cfg.gossip_scouting,
        "connect/endpoints": list(cfg.connect),
        "connect/exit_on_failure": False,
        "connect/timeout_ms": -1,
        "connect/retry": {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2},
        "transport/shared_memory/enabled": cfg.shared_memory,
        "transport/link/tx/lease": cfg.lease_ms,
        "transport/link/tx/keep_alive": 4,
        "transport/link/rx/max_message_size": cfg.decode_limits.max_bytes + 64 * 1024,
        "adminspace/enabled": cfg.admin_space,
        "adminspace/permissions": {"read": True, "write": False},
    }
    if cfg.listen or cfg.tls:  # a TLS node without listen endpoints listens nowhere (not on plain TCP)
        entries["listen/endpoints"] = list(cfg.listen)
    if cfg.tls:
        entries["transport/link/tls"] = {
            "root_ca_certificate": cfg.tls_ca,
            "listen_certificate": cfg.tls_cert,
            "listen_private_key": cfg.tls_key,
            "connect_certificate": cfg.tls_cert,
            "connect_private_key": cfg.tls_key,
            "enable_mtls": True,
            "verify_name_on_connect": cfg.tls_verify_name,
            "close_link_on_expiration": True,
        }
        entries["transport/link/protocols"] = ["tls"]
    return entries


def build_zenoh_config(cfg: TransportConfig) -> zenoh.Config:
    """A ``zenoh.Config`` for ``cfg``; Zenoh's own rejection of a value becomes a ConfigError.

    The ``access_control`` file, if any, is read here and inserted as the ``access_control``
    section (JSON5 text, as Zenoh reads its own config files).
    """
    config = zenoh.Config()
    for path, value in zenoh_config_entries(cfg).items():
        try:
            config.insert_json5(path, json.dumps(value))
        except Exception as err:  # zenoh raises its own ZError for values it refuses
            raise ConfigError(f"transport.{path.replace('/', '.')}", f"refused by Zenoh: {err}") from None
    if cfg.access_control is not None:
        text = _read_text(cfg.access_control, "transport.access_control")
        try:
            config.insert_json5("access_control", text)
        except Exception as err:
            raise ConfigError("transport.access_control", f"{cfg.access_control}: refused by Zenoh: "
                              f"{str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
    return config


def check_tls_files(cfg: TransportConfig) -> None:
    """Refuse, naming the field, TLS files that are missing or a private key others can read.

    Zenoh would otherwise fail later with a less specific error (or, for the key, not at all).
    """
    if not cfg.tls:
        return
    for name in ("tls_ca", "tls_cert", "tls_key"):
        _read_text(getattr(cfg, name), f"transport.{name}")
    mode = os.stat(cfg.tls_key).st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError("transport.tls_key", f"{cfg.tls_key} is accessible by other users "
                          f"(mode {stat.S_IMODE(mode):04o}); run chmod 600 on it")


def _read_text(path: str, field_name: str) -> str:
    try:
        with open(path, encoding="utf-8") as fh:
            return fh.read()
    except FileNotFoundError:
        raise ConfigError(field_name, f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(field_name, f"{path}: cannot be read ({err})") from None
