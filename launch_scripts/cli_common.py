"""Flags and config plumbing shared by the ``covis`` commands that open a Zenoh session.

A command's TOML file has one table per part (``[transport]``, ``[sim]``, ``[agent]``,
``[mavlink]``); ``--set SECTION.KEY=VALUE`` overrides one value; the Zenoh flags
(``--zenoh-listen``, ``--zenoh-connect``, ``--mode``) and the secure-swarm flags (``--tls-ca``,
``--tls-cert``, ``--tls-key``, ``--access-control``) override the ``[transport]`` table.
Every bad value raises :class:`protocol.errors.ConfigError` naming the flag or field.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

from launch_scripts.tls_flags import add_tls_arguments, apply_tls_arguments
from protocol.config import load_config
from protocol.errors import ConfigError
from protocol.zenoh_config import Mode, TransportConfig, validate_endpoint


def add_transport_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7448 (repeatable)")
    parser.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    parser.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh mode (default peer)")
    add_tls_arguments(parser)


def add_config_arguments(parser: argparse.ArgumentParser, sections: tuple[str, ...]) -> None:
    tables = ", ".join(f"[{s}]" for s in sections)
    parser.add_argument("--config", metavar="FILE", help=f"covis TOML file with {tables} tables")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help=f"override one setting, e.g. --set {sections[0]}.KEY=VALUE (repeatable)")


def parse_sets(items: list[str], sections: tuple[str, ...]) -> dict[str, dict[str, str]]:
    """``--set`` items as ``{section: {dotted.key: value}}``."""
    out: dict[str, dict[str, str]] = {s: {} for s in sections}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, rest = key.strip().partition(".")
        if not sep or not dot or section not in out or not rest:
            choices = " or ".join(f"{s}.KEY=VALUE" for s in sections)
            raise ConfigError("--set", f"{item!r} is not {choices}")
        out[section][rest] = value.strip()
    return out


def transport_config(args: argparse.Namespace, overrides: dict[str, str]) -> TransportConfig:
    """The ``[transport]`` table of ``--config`` with ``--set transport.*`` and the Zenoh flags applied."""
    cfg = load_config(TransportConfig, getattr(args, "config", None), section="transport", overrides=overrides)
    changes: dict[str, object] = {}
    listen = tuple(validate_endpoint(e, f"--zenoh-listen[{i}]") for i, e in enumerate(args.zenoh_listen))
    connect = tuple(validate_endpoint(e, f"--zenoh-connect[{i}]") for i, e in enumerate(args.zenoh_connect))
    if listen:
        changes["listen"] = listen
    if connect:
        changes["connect"] = connect
    if args.mode is not None:
        changes["mode"] = Mode(args.mode)
    try:
        cfg = dataclasses.replace(cfg, **changes) if changes else cfg
    except ConfigError as err:  # e.g. a tcp/ endpoint while the config file sets TLS
        raise ConfigError("--zenoh-" + ("connect" if "connect" in err.field else "listen")
                          if err.field in ("connect", "listen") else err.field, err.problem) from None
    return apply_tls_arguments(cfg, args)


def parse_floats(text: str, n: int, flag: str) -> tuple[float, ...]:
    """``"1,2.5,-3"`` as ``n`` finite floats, else a ConfigError naming ``flag``."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ConfigError(flag, f"{text!r} is not {n} comma-separated numbers") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ConfigError(flag, f"{text!r} is not {n} comma-separated finite numbers")
    return values
