"""The secure-swarm flags of every command that opens a Zenoh session.

``add_tls_arguments(parser)`` adds ``--tls-ca``, ``--tls-cert``, ``--tls-key`` and
``--access-control``; ``apply_tls_arguments(cfg, args)`` returns the ``TransportConfig`` with
the given flags applied (flags override the ``[transport]`` table of a config file). A bad
combination raises :class:`protocol.errors.ConfigError` naming the flag, e.g. a TLS
certificate with a ``tcp/`` endpoint, or a CA without a certificate and key.

Typical use, with the files written by ``covis certs --out certs``::

    covis agent --id a0 --mode client --zenoh-connect tls/router.local:7447 \\
        --tls-ca certs/ca.pem --tls-cert certs/a0.pem --tls-key certs/a0.key
"""

from __future__ import annotations

import argparse
import dataclasses

from protocol.errors import ConfigError
from protocol.zenoh_config import TransportConfig

# TransportConfig field -> flag
FLAGS = {"tls_ca": "--tls-ca", "tls_cert": "--tls-cert", "tls_key": "--tls-key",
         "access_control": "--access-control"}


def add_tls_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("secure swarm (mutual TLS; files from `covis certs`)")
    group.add_argument("--tls-ca", metavar="FILE", help="the swarm CA certificate (ca.pem)")
    group.add_argument("--tls-cert", metavar="FILE", help="this node's certificate (e.g. a0.pem)")
    group.add_argument("--tls-key", metavar="FILE", help="this node's private key (e.g. a0.key, mode 600)")
    group.add_argument("--access-control", metavar="FILE",
                       help="Zenoh access control to enforce on this node's links (access_control.json5)")


def apply_tls_arguments(cfg: TransportConfig, args: argparse.Namespace) -> TransportConfig:
    """``cfg`` with the TLS flags that were given; a ConfigError names the offending flag."""
    changes = {name: getattr(args, name) for name in FLAGS if getattr(args, name, None) is not None}
    if not changes:
        return cfg
    try:
        return dataclasses.replace(cfg, **changes)
    except ConfigError as err:
        flag = FLAGS.get(err.field)
        if flag is None:  # an endpoint that is not tls/: the endpoint flags are named by the caller's table
            raise ConfigError(err.field, f"{err.problem} (with {', '.join(FLAGS[c] for c in changes)})") from None
        raise ConfigError(flag, err.problem) from None
