"""``covis router``: a Zenoh router in this process, for agents on several machines.

Agents in client mode (``--mode client --zenoh-connect tcp/<router-host>:7447``) or peers
that list the router among their ``connect`` endpoints exchange their messages through it.
It runs until SIGINT or SIGTERM, then closes its session and exits with status 0.

``--config FILE`` reads the ``[transport]`` table of a covis TOML file (the same table an
agent reads); ``--listen`` flags replace its ``listen`` endpoints. The mode is always router.

A secure swarm's router (certificates from ``covis certs --out certs``) listens on TLS with
mutual authentication and enforces the swarm's access control::

    covis router --listen tls/0.0.0.0:7447 --tls-ca certs/ca.pem --tls-cert certs/router.pem \
        --tls-key certs/router.key --access-control certs/access_control.json5
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading

from launch_scripts.tls_flags import add_tls_arguments, apply_tls_arguments
from protocol.config import load_config
from protocol.errors import ConfigError
from protocol.zenoh_config import Mode, TransportConfig, validate_endpoint

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
DEFAULT_TLS_LISTEN = "tls/0.0.0.0:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"endpoint to listen on, repeatable (default: {DEFAULT_LISTEN})")
    parser.add_argument("--config", metavar="FILE", help="covis TOML file whose [transport] table configures Zenoh")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one [transport] setting, e.g. --set lease_ms=2000 (repeatable)")
    add_tls_arguments(parser)


def router_config(args: argparse.Namespace) -> TransportConfig:
    """The router's TransportConfig from the flags (a ConfigError names any bad value)."""
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError("--set", f"{item!r} is not KEY=VALUE")
        overrides[key.strip()] = value.strip()
    cfg = load_config(TransportConfig, args.config, section="transport", overrides=overrides)
    listen = tuple(validate_endpoint(e, f"--listen[{i}]") for i, e in enumerate(args.listen or ()))
    tls = cfg.tls or args.tls_ca is not None
    if not listen:
        listen = cfg.listen or ((DEFAULT_TLS_LISTEN if tls else DEFAULT_LISTEN),)
    # The admin space lets the router report the endpoints it really bound (port 0, 0.0.0.0).
    try:
        cfg = dataclasses.replace(cfg, mode=Mode.ROUTER, listen=listen, admin_space=True)
    except ConfigError as err:
        raise ConfigError(err.field.replace("listen", "--listen"), err.problem) from None
    try:
        return apply_tls_arguments(cfg, args)
    except ConfigError as err:
        raise ConfigError(err.field.replace("listen", "--listen"), err.problem) from None


def main(args: argparse.Namespace) -> int:
    from protocol.transport import Transport

    cfg = router_config(args)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        # The swarm name only scopes covis keys; a router forwards every swarm.
        with Transport("router", cfg) as router:
            locators = router.locators() or list(cfg.listen)
            print(f"covis router: zid {router.zid}", flush=True)
            print(f"covis router: listening on {' '.join(locators)}", flush=True)
            if cfg.tls:
                acl = f"access control {cfg.access_control}" if cfg.access_control else "no access control"
                print(f"covis router: mutual TLS with CA {cfg.tls_ca} as {router.tls_identity}; {acl}", flush=True)
            print("covis router: running until SIGINT or SIGTERM", flush=True)
            while not stop.wait(0.5):
                pass
        print("covis router: stopped", flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    from launch_scripts.cli import main as cli_main

    sys.exit(cli_main(["router", *sys.argv[1:]]))
