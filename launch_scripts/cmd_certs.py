"""``covis certs``: the certificates and access control of a secure swarm.

    covis certs --swarm S (--agents N | --ids a0,b7,...) --out DIR [--hosts h1,h2,...] [--days D]
                [--router-listen tls/0.0.0.0:7447] [--no-world] [--force]

Writes into ``DIR`` (created with mode 700):

=========================== ==========================================================
``ca.pem``                  the swarm CA certificate: every member gets a copy
``ca.key``                  the CA private key: keep it off the vehicles (it issues
                            certificates); needed only to add members later
``<name>.pem``/``.key``     one certificate and key per member: agents ``a0`` ...
                            (the ids ``covis launch`` uses) or ``--ids``, ``router``,
                            ``world`` (the simulator) and ``observer`` (read-only)
``access_control.json5``    the Zenoh access control (:mod:`protocol.access_control`),
                            for ``--access-control`` of the router (and of peers)
``router.json5``            a complete Zenoh config of the router (mutual TLS on
                            ``--router-listen``, tls only, the access control), usable
                            with the stock ``zenohd -c``
=========================== ==========================================================

Private keys are written with mode 600. Certificates carry the names ``localhost``,
``127.0.0.1``, ``::1`` and ``--hosts`` (the names or addresses other members dial).

Run it again on the same ``DIR`` to add members: the CA and the existing certificates are
kept (``--force`` issues everything anew, a new CA included), missing ones are issued, and
the access control lists every agent certificate in ``DIR``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
from pathlib import Path

from protocol import access_control, certs
from protocol.errors import ConfigError, InputError
from protocol.keys import validate_ident
from protocol.zenoh_config import validate_endpoint

DEFAULT_DAYS = 365
DEFAULT_ROUTER_LISTEN = "tls/0.0.0.0:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--swarm", required=True, help="swarm name (as in the keys: covis/<swarm>/...)")
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--agents", type=int, metavar="N", help="agents a0 .. a{N-1} (the ids covis launch uses)")
    who.add_argument("--ids", metavar="ID,ID,...", help="explicit agent ids, comma-separated")
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for the certificates and configs")
    parser.add_argument("--hosts", default="", metavar="H1,H2,...",
                        help="host names or IP addresses members dial, added to every certificate")
    parser.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"validity in days (default {DEFAULT_DAYS})")
    parser.add_argument("--router-listen", default=DEFAULT_ROUTER_LISTEN, metavar="ENDPOINT",
                        help=f"the router's endpoint in router.json5 (default {DEFAULT_ROUTER_LISTEN})")
    parser.add_argument("--no-world", action="store_true", help="no simulator certificate (real vehicles only)")
    parser.add_argument("--force", action="store_true", help="replace everything in DIR, the CA included")


def agent_ids(args: argparse.Namespace) -> tuple[str, ...]:
    if args.ids is not None:
        ids = tuple(p.strip() for p in args.ids.split(","))
        return tuple(_named(f"--ids[{i}]", validate_ident, agent) for i, agent in enumerate(ids))
    if not 1 <= args.agents <= 1024:
        raise ConfigError("--agents", f"must be in [1, 1024], got {args.agents}")
    return tuple(f"a{i}" for i in range(args.agents))


def main(args: argparse.Namespace) -> int:
    swarm = _named("--swarm", validate_ident, args.swarm)
    ids = agent_ids(args)
    hosts = certs.validate_hosts(args.hosts.split(","), "--hosts")
    listen = validate_endpoint(args.router_listen, "--router-listen")
    if not listen.startswith("tls/"):
        raise ConfigError("--router-listen", f"{listen!r} is not a tls/ endpoint")
    if not 1 <= args.days <= 3650:
        raise ConfigError("--days", f"must be in [1, 3650], got {args.days}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", f"{out} exists and is not a directory")
    out.mkdir(mode=0o700, parents=True, exist_ok=True)

    ca, kept = _existing(out, args.force)
    now = dt.datetime.now(dt.UTC)
    try:
        pki = certs.issue_swarm(swarm, ids, hosts=hosts, now=now, days=args.days, ca=ca, keep=kept,
                                world=not args.no_world)
    except ConfigError as err:  # e.g. an id that is reserved for a role, or given twice
        raise ConfigError("--ids" if args.ids is not None else "--agents", f"{err.field}: {err.problem}") from None
    if ca is None:
        _write(out / "ca.pem", pki.ca.cert_pem, 0o644)
        _write(out / "ca.key", pki.ca.key_pem, 0o600)
    issued = []
    for name, cred in pki.members.items():
        if name in kept:
            continue
        _write(out / f"{name}.pem", cred.cert_pem, 0o644)
        _write(out / f"{name}.key", cred.key_pem, 0o600)
        issued.append(name)
    agents = _agents_in(out, pki.ca)
    acl = access_control.swarm_access_control(swarm, agents, world=(out / f"{certs.WORLD}.pem").exists())
    _write(out / "access_control.json5", access_control.dumps(acl).encode(), 0o644)
    _write(out / "router.json5", _router_config(out, listen, acl).encode(), 0o644)

    print(f"covis certs: swarm {swarm}, CA {'kept' if ca is not None else 'created'} in {out}")
    print(f"covis certs: issued {', '.join(issued) or 'nothing new'}"
          + (f"; kept {', '.join(sorted(kept))}" if kept else ""))
    print(f"covis certs: access control for agents {', '.join(agents)}; router config {out / 'router.json5'}")
    print(f"covis certs: next: covis router --listen {listen} --tls-ca {out / 'ca.pem'} "
          f"--tls-cert {out / 'router.pem'} --tls-key {out / 'router.key'} "
          f"--access-control {out / 'access_control.json5'}")
    return 0


def _named(flag: str, check, value):
    """``check(value, flag)``, its InputError re-raised as a ConfigError naming ``flag``."""
    try:
        return check(value, flag)
    except InputError as err:
        raise ConfigError(flag, err.problem) from None


def _existing(out: Path, force: bool) -> tuple[certs.Credential | None, dict[str, certs.Credential]]:
    """The CA and member credentials already in ``out`` (none with ``force``)."""
    ca_pem, ca_key = out / "ca.pem", out / "ca.key"
    if force or not ca_pem.exists():
        return None, {}  # a new CA: every member is issued anew (and its files overwritten)
    if not ca_key.exists():
        raise ConfigError("--out", f"{ca_pem} exists without ca.key: cannot add members (use --force for a new CA)")
    ca = certs.Credential(certs.common_name(ca_pem.read_bytes()), ca_pem.read_bytes(), ca_key.read_bytes())
    kept = {}
    for pem in sorted(out.glob("*.pem")):
        key = pem.with_suffix(".key")
        if pem.name == "ca.pem" or not key.exists():
            continue
        cert_pem = pem.read_bytes()
        name = certs.common_name(cert_pem)
        if name == pem.stem and certs.signed_by(cert_pem, ca):
            kept[name] = certs.Credential(name, cert_pem, key.read_bytes())
    return ca, kept


def _agents_in(out: Path, ca: certs.Credential) -> tuple[str, ...]:
    """Agent ids of the member certificates in ``out`` signed by ``ca``."""
    agents = []
    for pem in sorted(out.glob("*.pem")):
        if pem.name == "ca.pem" or not pem.with_suffix(".key").exists():
            continue
        cert_pem = pem.read_bytes()
        name = certs.common_name(cert_pem)
        if name == pem.stem and name not in certs.ROLES and certs.signed_by(cert_pem, ca):
            agents.append(name)
    return tuple(sorted(agents, key=lambda a: (len(a), a)))


def _router_config(out: Path, listen: str, acl: dict) -> str:
    d = out.resolve()
    config = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {
            "protocols": ["tls"],
            "tls": {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
                    "listen_certificate": str(d / "router.pem"), "listen_private_key": str(d / "router.key"),
                    "connect_certificate": str(d / "router.pem"), "connect_private_key": str(d / "router.key"),
                    "verify_name_on_connect": True, "close_link_on_expiration": True},
        }},
        "access_control": acl,
    }
    return ("// covis: Zenoh config of the swarm's router (written by `covis certs`): mutual TLS, access control\n"
            + json.dumps(config, indent=2) + "\n")


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` with ``mode`` from the first byte on (no window with a wider mode)."""
    tmp = path.with_name(f".{path.name}.tmp")
    if tmp.exists():
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.write(fd, data)
        os.fchmod(fd, mode)  # the umask may have narrowed it; never widened beyond ``mode``
    finally:
        os.close(fd)
    os.replace(tmp, path)


if __name__ == "__main__":
    from launch_scripts.cli import main as cli_main

    sys.exit(cli_main(["certs", *sys.argv[1:]]))
