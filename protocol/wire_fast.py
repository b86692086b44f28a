"""The decoder's fast path: one compiled pass over a canonical envelope.

:func:`protocol.codec.decode` first offers every ``bytes`` payload to :func:`decode_canonical`.
It handles the large, frequent kinds (VioEstimate, FeatureMap, DepthImage, TrajectoryPlan)
when they are encoded exactly as :func:`protocol.codec.encode` writes them (fields in spec
order, the shortest msgpack forms), which is what every covis publisher sends. One kernel
call (:func:`protocol.wire_kernels.scan_envelope`) parses the fields and checks every value as
the message validators do, each array where it lies in the payload (the encoder pads every
array's data to a multiple of 8 bytes); Python then only slices the id and enum strings and
wraps the arrays as read-only views of the payload ``bytes``, in one builder function
generated per message class. Nothing is copied: the arrays keep the payload alive.

Why: a received 1,000-feature map decoded by msgpack and the Python validators runs some
hundred Python operations and a dozen numpy calls, each slow after the idle gap between two
maps (cold caches); the scanner is one call of compact machine code (see docs/protocol.md
for the measured effect). Not copying matters as much: writing a fresh 137 kB buffer after an
idle gap cost about 40 us of a cold decode's 120 (measured on the development VM).

It is an accelerator, never a second definition: it accepts an envelope only when the
general decoder would accept it and build the equal message, and returns ``None`` for
everything else (another kind, a valid but unusual encoding, or any flaw), which then takes
the general path and gets its precise error. ``tests/test_codec_fast_path.py`` checks this
differentially over the fuzz corpus.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import msgpack
import numpy as np

from protocol.messages import MESSAGE_TYPES, SCHEMA_VERSION, Message, Spec

try:
    from protocol import wire_kernels as _k
except ImportError:  # pragma: no cover - without numba every envelope takes the general path
    _k = None

_SYMBOLS = {"m": 0, "h": 1, "w": 2}  # the shared dimensions the scanner bounds (n: not eligible)
_MIN_STR_LEN = 255  # the scanner reads fixstr and str8 only: strings up to 255 bytes


class _FastField(NamedTuple):
    name: str
    code: int  # wire_kernels.KIND_*
    dtype: np.dtype | None  # arrays
    ndim: int
    members: dict[bytes, Any] | None  # enums: the value's UTF-8 bytes -> member


class _FastLayout(NamedTuple):
    cls: type[Message]
    fields: tuple[_FastField, ...]
    table: np.ndarray  # (F, TABLE_COLUMNS) int64, read-only
    blob: np.ndarray  # packed keys and array heads, uint8, read-only
    start: int  # header length: the scan starts here
    build: Callable[..., Message | None]  # (data, ints, floats) -> message (see _builder)


def _array_check(spec: Spec) -> int:
    if spec.rigid:
        return _k.CHECK_RIGID
    if spec.covariance:
        return _k.CHECK_COVARIANCE
    if spec.dtype == np.float64:
        return _k.CHECK_FINITE8
    if spec.dtype == np.float32:
        return _k.CHECK_FINITE4
    return _k.CHECK_NONE


def _row(spec: Spec, name: str, blob: bytearray) -> tuple[list[int], _FastField] | None:
    """The scanner's table row of one field, or None if the scanner cannot check it."""
    key = msgpack.packb(name)
    row = [0] * _k.TABLE_COLUMNS
    row[1], row[2] = len(blob), len(key)
    blob += key
    if spec.kind == "ident":
        row[0] = _k.KIND_IDENT
        return row, _FastField(name, _k.KIND_IDENT, None, 0, None)
    if spec.kind == "int" and spec.minimum == 0:
        row[0] = _k.KIND_UINT
        return row, _FastField(name, _k.KIND_UINT, None, 0, None)
    if spec.kind == "float" and spec.minimum in (None, 0.0):
        sign = _k.SIGN_POSITIVE if spec.positive else _k.SIGN_NON_NEGATIVE if spec.minimum == 0.0 else _k.SIGN_ANY
        row[0], row[13] = _k.KIND_FLOAT, sign
        return row, _FastField(name, _k.KIND_FLOAT, None, 0, None)
    if spec.kind == "enum" and all(isinstance(m.value, str) for m in spec.enum_type):
        row[0] = _k.KIND_ENUM
        members = {m.value.encode(): m for m in spec.enum_type}
        return row, _FastField(name, _k.KIND_ENUM, None, 0, members)
    if spec.kind == "array" and len(spec.shape) <= 4 and all(
            isinstance(d, int) or d in _SYMBOLS for d in spec.shape):
        le = spec.dtype.newbyteorder("<")
        head = b"\x94" + msgpack.packb(le.str)  # [dtype, shape, pad, data]
        row[0], row[3], row[4], row[5] = _k.KIND_ARRAY, len(blob), len(head), len(spec.shape)
        blob += head
        for axis, d in enumerate(spec.shape):
            row[6 + axis] = d if isinstance(d, int) else -1 - _SYMBOLS[d]
        row[10], row[11], row[12] = le.itemsize, _array_check(spec), int(spec.optional)
        return row, _FastField(name, _k.KIND_ARRAY, le, len(spec.shape), None)
    return None


@functools.cache
def _fast_layouts() -> dict[bytes, _FastLayout]:
    """The eligible message classes, by the exact header bytes their canonical envelope starts with."""
    if _k is None or sys.byteorder != "little":  # the arrays are little endian on the wire
        return {}
    out = {}
    for cls in MESSAGE_TYPES.values():
        blob = bytearray()
        rows = [_row(spec, name, blob) for name, spec in cls.specs().items()]
        if (any(r is None for r in rows) or len(rows) > _k.MAX_FIELDS
                or cls._check_relations is not Message._check_relations):
            continue  # cross-field checks are the validators' job
        head = (b"\x94" + msgpack.packb("covis") + msgpack.packb(SCHEMA_VERSION) + msgpack.packb(cls.KIND.value)
                + bytes([0x80 | len(rows)]))
        table = np.array([r for r, _ in rows], dtype=np.int64)
        table.flags.writeable = False
        blob_arr = np.frombuffer(bytes(blob), dtype=np.uint8)
        fields = tuple(f for _, f in rows)
        out[head] = _FastLayout(cls, fields, table, blob_arr, len(head), _builder(cls, fields))
    return out


_U8 = np.dtype(np.uint8)


def decode_canonical(data: bytes, max_features: int, max_pixels: int, max_str_len: int) -> Message | None:
    """The message in ``data`` if it is a valid canonical envelope of an eligible kind, else None.

    ``data`` must be ``bytes`` no larger than the decoder's ``max_bytes`` (the caller checks);
    the limits are those of :class:`protocol.codec.DecodeLimits`. The message's arrays are
    read-only views of ``data`` (immutable, and kept alive by them).
    """
    # Every statement here runs once per received message, typically after an idle gap with
    # cold caches, where each Python or numpy call costs several times its hot-loop time: hence
    # as few calls as possible (one view, one kernel call, one generated builder).
    layouts = _fast_layouts()
    if len(data) < 10 or max_str_len < _MIN_STR_LEN or not layouts:
        return None
    # The header is 0x94 "covis" <version> <kind> <map header>: its length follows from the kind's.
    layout = layouts.get(data[:10 + data[8] - 0xA0]) if 0xA0 <= data[8] <= 0xBF else None
    if layout is None:
        return None
    status, ints, floats = _k.scan_envelope(np.frombuffer(data, _U8), layout.start, layout.table, layout.blob,
                                            max_features, max_pixels)
    return None if status else layout.build(data, ints, floats)


def _builder(cls: type[Message], fields: tuple[_FastField, ...]) -> Callable[..., Message | None]:
    """A straight-line function that builds a ``cls`` from the scanner's results.

    Generated once per message class (like :mod:`dataclasses` generates ``__init__``): a loop over
    the fields with a branch per field kind ran several times as many Python operations per
    message. It reads field ``i``'s results at ``r[i * RESULT_COLUMNS:]`` and ``fl[i]`` (see
    scan_envelope), slices the id and enum strings out of ``data``, wraps the arrays as views of
    ``data`` and adopts the values as the new message's attribute dict (every value is already
    checked). An enum string that is no member's value returns None (the general path then
    raises the precise error).
    """
    width = _k.RESULT_COLUMNS
    env: dict[str, Any] = {"_new": object.__new__, "_set": object.__setattr__, "_nd": np.ndarray, "_cls": cls}
    lines, items = [], []
    for i, f in enumerate(fields):
        b = i * width
        if f.code == _k.KIND_ARRAY:
            spec = cls.specs()[f.name]
            env[f"_dt{i}"] = f.dtype
            dims = [str(d) if isinstance(d, int) else f"r[{b + 1 + a}]" for a, d in enumerate(spec.shape)]
            view = f"_nd(({', '.join(dims)},), _dt{i}, data, r[{b}])"
            items.append(f"None if r[{b}] < 0 else {view}" if spec.optional else view)
        elif f.code == _k.KIND_UINT:
            items.append(f"r[{b}]")
        elif f.code == _k.KIND_FLOAT:
            items.append(f"fl[{i}]")
        elif f.code == _k.KIND_IDENT:
            items.append(f"data[r[{b}]:r[{b + 1}]].decode('ascii')")
        else:
            env[f"_members{i}"] = f.members
            lines.append(f"    v{i} = _members{i}.get(data[r[{b}]:r[{b + 1}]])")
            lines.append(f"    if v{i} is None:")
            lines.append("        return None")
            items.append(f"v{i}")
    body = ", ".join(f"{f.name!r}: {item}" for f, item in zip(fields, items, strict=True))
    name = f"_build_{cls.__name__}"
    source = "\n".join([f"def {name}(data, r, fl):", *lines, "    msg = _new(_cls)",
                        f"    _set(msg, '__dict__', {{{body}}})", "    return msg"])
    exec(compile(source, f"<wire_fast {name}>", "exec"), env)  # the source is built above from the specs only
    return env[name]
