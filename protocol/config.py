"""Frozen-dataclass configs, loadable from TOML.

Every tunable part of covis is a frozen dataclass with documented defaults. This module turns
TOML tables (or plain dicts, or ``--set a.b=value`` overrides) into those dataclasses,
strictly: an unknown key, a wrong type or a non-finite number raises :class:`ConfigError`
naming the dotted field. Supported field types: ``bool``, ``int``, ``float``, ``str``, enums
(by value or by name), ``tuple[T, ...]`` and fixed ``tuple[A, B, C]``, ``T | None`` and nested
config dataclasses.

Field-level constraints (a positive rate, an ordered range) belong in each config's
``__post_init__``, raising through :func:`require`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from protocol.errors import ConfigError

C = TypeVar("C")


def require(condition: bool, field: str, problem: str) -> None:
    """Raise :class:`ConfigError` for ``field`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(field, problem)


def config_from_dict(cls: type[C], data: Mapping[str, Any], *, prefix: str = "") -> C:
    """Build the dataclass ``cls`` from a mapping; missing keys take their defaults."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(data, Mapping):
        raise ConfigError(prefix or "<root>", f"expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(_join(prefix, unknown[0]), f"unknown key (known: {', '.join(fields)})")
    kwargs = {name: _convert(hints[name], value, _join(prefix, name)) for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as err:
        if prefix and not err.field.startswith(prefix):
            raise ConfigError(_join(prefix, err.field), err.problem) from None
        raise


def load_config(
    cls: type[C],
    path: str | Path | None = None,
    *,
    section: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> C:
    """Load ``cls`` from a TOML file (optionally one ``section`` of it), then apply overrides.

    ``overrides`` maps dotted paths to values (``{"planner.k_perc": 0.0}``); string values are
    parsed as TOML literals when they look like one, so CLI ``--set`` strings work.
    """
    if path is None:
        return _from_toml_data(cls, {}, section=section, overrides=overrides)
    p = Path(path)
    try:
        with p.open("rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise ConfigError(str(p), "no such config file") from None
    except IsADirectoryError:
        raise ConfigError(str(p), "is a directory, not a config file") from None
    except OSError as err:
        raise ConfigError(str(p), f"cannot be read ({err.strerror or err})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(str(p), f"not valid TOML (not UTF-8 at byte {err.start})") from None
    return loads_config(cls, text, section=section, overrides=overrides, source=str(p))


def loads_config(
    cls: type[C],
    text: str,
    *,
    section: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    source: str = "<string>",
) -> C:
    """:func:`load_config` from TOML text; ``source`` names it in errors (a file name)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(source, f"not valid TOML ({err})") from None
    return _from_toml_data(cls, data, section=section, overrides=overrides)


def _from_toml_data(cls: type[C], data: dict[str, Any], *, section: str | None,
                    overrides: Mapping[str, Any] | None) -> C:
    if section is not None:
        data = data.get(section, {})
        if not isinstance(data, dict):
            raise ConfigError(section, "expected a table")
    for dotted, value in (overrides or {}).items():
        _set_dotted(data, dotted, parse_literal(value) if isinstance(value, str) else value)
    return config_from_dict(cls, data, prefix=section or "")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The inverse of :func:`config_from_dict`: plain TOML/JSON-friendly values."""
    out = {}
    for f in dataclasses.fields(cfg):
        out[f.name] = _plain(getattr(cfg, f.name))
    return out


def with_overrides(cfg: C, overrides: Mapping[str, Any]) -> C:
    """A copy of ``cfg`` with dotted-path overrides applied and re-validated."""
    data = config_to_dict(cfg)
    for dotted, value in overrides.items():
        _set_dotted(data, dotted, parse_literal(value) if isinstance(value, str) else value)
    return config_from_dict(type(cfg), data)


def parse_literal(text: str) -> Any:
    """Parse a CLI value as a TOML literal (``3``, ``0.5``, ``true``, ``[1, 2]``), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return config_to_dict(value)
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(".".join(parts[: i + 1]), "is not a table")
        node = child
    node[parts[-1]] = value


def _convert(tp: Any, value: Any, field: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        errors = []
        for a in non_none:
            try:
                return _convert(a, value, field)
            except ConfigError as err:
                errors.append(err.problem)
        raise ConfigError(field, "; ".join(errors))
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        return config_from_dict(tp, value, prefix=field)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, tp):
            return value
        for member in tp:
            if value == member.value or value == member.name:
                return member
        choices = ", ".join(str(m.value) for m in tp)
        raise ConfigError(field, f"{value!r} is not one of: {choices}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(field, f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{field}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(field, f"expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{field}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(field, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(field, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(field, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(field, f"must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(field, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config field type {tp!r} at {field}")
