"""Hostile TOML for the config loaders: random text, and mutations of valid config files.

:func:`config_fuzz_inputs` yields TOML documents for :func:`protocol.config.loads_config`,
starting from the defaults of real config classes (written by :func:`toml_dumps`): byte-level
mutations of the text (flips, truncation, insertions of TOML syntax, duplicated or deleted
lines), value-level mutations of the table (a leaf replaced by a hostile value of another
type, a huge, negative, non-finite or empty one; unknown keys; a table replaced by a scalar
and back; lists grown, emptied or nested) and random bytes decoded as text. A loader must
answer every one with a config or a :class:`~protocol.errors.ConfigError`, nothing else.
Driven by one injected ``numpy.random.Generator``, so any input is reproducible.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

_HOSTILE: list[Any] = [True, False, 0, -1, 1, 2**63 - 1, -(2**63), 0.0, -0.0, 1e308, -1e308, 5e-324,
                       float("nan"), float("inf"), float("-inf"), "", "x", "auto", "peer", "tcp/127.0.0.1:7447",
                       "tls/[::1]:0", "a" * 300, "\u00e9\u0000\n", [], [1, 2, 3], [0.5] * 7, ["a", 1], [[1], [2]],
                       {}, {"x": 1}, {"enabled": True}]
_SNIPPETS = ["=", "[", "]", "[[", "]]", "{", "}", "\"", "'", "'''", "\"\"\"", "#", "\n", ",", ".", "nan", "inf",
             "-inf", "1e999", "0x", "true", "1979-05-27T07:32:00Z", "\\u0000", "\\", "=\n=", "[a.b]", "a = 1\na = 2"]


def toml_dumps(data: Mapping[str, Any]) -> str:
    """A TOML document for a plain table (values: bool, int, float, str, lists, tables; None is left out).

    Top-level tables become ``[section]`` headers, deeper ones inline tables.
    """
    lines = [f"{_key(k)} = {_value(v)}" for k, v in data.items() if v is not None and not isinstance(v, Mapping)]
    for k, v in data.items():
        if isinstance(v, Mapping):
            lines.append(f"\n[{_key(k)}]")
            lines += [f"{_key(kk)} = {_value(vv)}" for kk, vv in v.items() if vv is not None]
    return "\n".join(lines) + "\n"


def _key(k: Any) -> str:
    return json.dumps(str(k))


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (JSON escapes are TOML escapes)
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v if x is not None) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _pick(rng: np.random.Generator, options: Sequence[Any]) -> Any:
    return options[int(rng.integers(len(options)))]


def _paths(data: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a nested table (tables and their leaves)."""
    out = []
    if isinstance(data, dict):
        for k, v in data.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    return out


def _hostile(rng: np.random.Generator) -> Any:
    value = _pick(rng, _HOSTILE)
    return json.loads(json.dumps(value)) if isinstance(value, (list, dict)) else value  # a fresh copy


def mutate_table(data: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """One value-level mutation of a (deep-copied) table."""
    data = json.loads(json.dumps(data))  # deep copy (the tables hold only JSON values)
    paths = _paths(data)
    op = int(rng.integers(7))
    if not paths or op == 0:  # an unknown key somewhere
        target = data if not paths else _node(data, _pick(rng, paths)[:-1])
        target[_pick(rng, ["unknown", "x" * 40, "Mode", "", "a.b", "listen "])] = _hostile(rng)
        return data
    path = _pick(rng, paths)
    parent, key = _node(data, path[:-1]), path[-1]
    value = parent[key]
    if op == 1:  # delete a key (the default applies)
        del parent[key]
    elif op == 2:  # a hostile value of any type
        parent[key] = _hostile(rng)
    elif op == 3 and isinstance(value, (int, float)) and not isinstance(value, bool):  # a numeric edge
        parent[key] = _pick(rng, [-value, value * 1e6, value - 1, 0, -1e-9, value + 0.5, 2**62])
    elif op == 4 and isinstance(value, list):  # lists grown, emptied, nested or retyped
        parent[key] = _pick(rng, [[], value + value, [value], [str(x) for x in value], value[:1]])
    elif op == 5 and isinstance(value, dict):  # a table replaced by a scalar, or emptied
        parent[key] = _pick(rng, [1, "table", [], {}])
    else:
        parent[key] = _hostile(rng)
    return data


def _node(data: dict[str, Any], path: Sequence[str]) -> dict[str, Any]:
    for k in path:
        data = data[k]
    return data


def mutate_text(text: str, rng: np.random.Generator) -> str:
    """One text-level mutation: a snippet of TOML syntax inserted, characters flipped, lines cut."""
    if not text:
        return _pick(rng, _SNIPPETS)
    op = int(rng.integers(5))
    pos = int(rng.integers(len(text) + 1))
    if op == 0:
        return text[:pos] + _pick(rng, _SNIPPETS) + text[pos:]
    if op == 1:
        return text[:pos]
    if op == 2:
        chars = list(text)
        for i in rng.integers(0, len(chars), size=int(rng.integers(1, 4))):
            chars[i] = chr(int(rng.integers(0, 0x250)))
        return "".join(chars)
    lines = text.split("\n")
    i = int(rng.integers(len(lines)))
    if op == 3:
        lines.insert(i, lines[i])  # a duplicated key or table header
    else:
        del lines[i]
    return "\n".join(lines)


def random_text(rng: np.random.Generator, max_len: int = 200) -> str:
    raw = rng.integers(0, 256, size=int(rng.integers(0, max_len + 1)), dtype=np.uint8).tobytes()
    return raw.decode("latin-1")


def config_fuzz_inputs(rng: np.random.Generator, base: dict[str, Any], n: int) -> Iterator[str]:
    """``n`` TOML documents derived from the plain table ``base`` (a config's defaults).

    About 10 % random text, 30 % text mutations of the valid document, 45 % table mutations
    (one to three stacked), 15 % both.
    """
    valid = toml_dumps(base)
    for _ in range(n):
        u = rng.random()
        if u < 0.10:
            yield random_text(rng)
        elif u < 0.40:
            yield mutate_text(valid, rng)
        elif u < 0.85:
            table = base
            for _ in range(int(rng.integers(1, 4))):
                table = mutate_table(table, rng)
            yield toml_dumps(table)
        else:
            yield mutate_text(toml_dumps(mutate_table(base, rng)), rng)
