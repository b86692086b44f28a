"""The encoder of the covis wire format (:mod:`protocol.codec`): one generated straight-line
function per message class that assembles the msgpack envelope from precomputed pieces and the
arrays' own buffers (the comment below says why)."""

from __future__ import annotations

import math
import struct
import sys
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np

from protocol.codec_layout import FieldLayout, layout_of
from protocol.messages import MESSAGE_TYPES, Message

# --- encoding ---------------------------------------------------------------------------
#
# The envelope is assembled from precomputed msgpack pieces and the arrays' own buffers in
# one b"".join: the array bytes are copied once, into the payload, where msgpack.packb would
# copy them twice (into its buffer, then into the bytes it returns). The output is exactly
# what msgpack.packb(envelope, use_bin_type=True) writes (tests compare the bytes).
#
# Each message class gets one generated straight-line function (as dataclasses generates
# __init__): every constant run of the envelope (field names, array heads, fixed shapes, the
# bin header of a fixed-size array) is one precomputed bytes object, and the message's values
# go through the fewest calls. A publisher encodes after an idle gap, with cold caches, where
# every Python operation costs several times its hot-loop time; the loop over the fields with
# a branch per field kind that this replaces ran about twice as many.


def encode(msg: Message) -> bytes:
    """Encode a covis message into one msgpack envelope (the format: :mod:`protocol.codec`).

    Raises ``TypeError`` for an object that is not a covis message: that is a programming error
    of the caller, not bad wire input.
    """
    encoder = _ENCODERS.get(type(msg))
    if encoder is None:
        raise TypeError(f"not a covis message: {type(msg).__name__}")
    return encoder(msg)


def encoder_of(msg: Message) -> Callable[[Message], bytes]:
    """The function :func:`encode` calls for messages of ``msg``'s class (for a caller that encodes
    many, such as a transport's publish path: one dictionary lookup fewer per message)."""
    encoder = _ENCODERS.get(type(msg))
    if encoder is None:
        raise TypeError(f"not a covis message: {type(msg).__name__}")
    return encoder


_LITTLE_ENDIAN_HOST = sys.byteorder == "little"
packb = msgpack.packb  # a fresh packer per call: encode() may run on several threads at once
_FIXINTS = tuple(bytes([v]) for v in range(128))
_U8, _U16, _U32, _U64 = (struct.Struct(f">B{c}").pack for c in "BHIQ")


def _uint(v: int) -> bytes:
    """msgpack's shortest form of a non-negative int below 2**64, as packb writes it."""
    if v < 0x80:
        return _FIXINTS[v]
    if v <= 0xFF:
        return _U8(0xCC, v)
    if v <= 0xFFFF:
        return _U16(0xCD, v)
    if v <= 0xFFFFFFFF:
        return _U32(0xCE, v)
    return _U64(0xCF, v)


def _bin_header(n: int) -> bytes:
    return _U8(0xC4, n) if n <= 0xFF else _U16(0xC5, n) if n <= 0xFFFF else _U32(0xC6, n)


# The pad of an array: a bin of k zero bytes (2 + k bytes in all), indexed by the offset modulo
# 8 at which the bytes following the pad (the data's bin header) would otherwise end.
_PADS = tuple(b"\xc4" + bytes([k]) + bytes(k) for k in ((-r - 2) % 8 for r in range(8)))


class _Offset:
    """The payload offset at a point of the generated encoder, modulo 8: a constant plus terms
    (Python expressions of the generated function) known only per message."""

    def __init__(self) -> None:
        self.const, self.terms = 0, []

    def add(self, piece: bytes | str) -> None:
        if isinstance(piece, bytes):
            self.const = (self.const + len(piece)) % 8
        else:
            self.terms.append(piece)

    def expr(self, extra: int) -> str:
        return " + ".join([str((self.const + extra) % 8), *self.terms])


def _encoder(cls: type[Message]) -> Callable[[Message], bytes]:
    """The generated encode function of ``cls`` (see the comment above).

    Each variable piece is bound to a local whose length joins the running offset (modulo 8),
    from which each array's pad is chosen; when everything before an array has a constant
    length (as after a fixed-size array), its pad is a constant too.
    """
    env: dict[str, Any] = {"_packb": packb, "_uint": _uint, "_bin": _bin_header, "_asarray": np.ascontiguousarray,
                           "_pads": _PADS}
    lines = ["    v = msg.__dict__"]
    layout = layout_of(cls)
    segments: list[bytes | str] = [layout.head]  # constant bytes, or the expression of a variable piece
    offset = _Offset()
    offset.add(layout.head)

    def variable(name: str, expr: str, target: list[bytes | str], indent: str = "    ") -> None:
        lines.append(f"{indent}{name} = {expr}")
        target.append(name)
        offset.add(f"len({name})")

    for i, f in enumerate(layout.fields):
        kind, value = f.spec.kind, f"v[{f.name!r}]"
        segments.append(f.key)
        offset.add(f.key)
        if kind == "int" and f.spec.minimum is not None and f.spec.minimum >= 0:
            variable(f"s{i}", f"_uint({value})", segments)
        elif kind == "enum":
            env[f"_e{i}"] = {m: packb(m.value) for m in f.spec.enum_type}
            variable(f"s{i}", f"_e{i}[{value}]", segments)
        elif kind == "idents":
            variable(f"s{i}", f"_packb(list({value}))", segments)
        elif kind == "float":  # a Python float packs as a float 64: always 9 bytes
            segments.append(f"_packb({value})")
            offset.add(b"\0" * 9)
        elif kind != "array":  # ident, counters (and a signed int): msgpack's own form
            variable(f"s{i}", f"_packb({value})", segments)
        else:
            segments += _array_pieces(i, f, value, lines, env, offset)
    name = f"_encode_{cls.__name__}"
    items = _join_constants(segments, env)
    source = "\n".join([f"def {name}(msg):", *lines, f"    return b''.join(({', '.join(items)},))"])
    exec(compile(source, f"<codec {name}>", "exec"), env)  # the source is built above from the specs only
    return env[name]


def _array_pieces(i: int, f: FieldLayout, value: str, lines: list[str], env: dict[str, Any],
                  offset: _Offset) -> list[bytes | str]:
    """The pieces of array field ``i``, ``[dtype, shape, pad, data]``; advances ``offset`` past them."""
    env[f"_dt{i}"] = f.dtype
    lines.append(f"    x{i} = {value}")
    indent = "        " if f.spec.optional else "    "
    body: list[str] = []
    start = _Offset()
    start.const, start.terms = offset.const, list(offset.terms)
    pieces: list[bytes | str] = [f.array_head]
    start.add(f.array_head)
    if f.fixed_shape:
        bin_head = _bin_header(math.prod(f.shape) * f.dtype.itemsize)
    else:
        pieces.append(bytes([0x90 | len(f.shape)]))
        start.add(pieces[-1])
        for axis, d in enumerate(f.shape):
            if isinstance(d, int):
                pieces.append(_uint(d))
                start.add(pieces[-1])
            else:
                body.append(f"{indent}d{i}_{axis} = _uint(x{i}.shape[{axis}])")
                pieces.append(f"d{i}_{axis}")
                start.add(f"len(d{i}_{axis})")
        body.append(f"{indent}b{i} = _bin(x{i}.nbytes)")
        bin_head = f"b{i}"
    # The pad: chosen so that the data, after the pad and the bin header, starts at a multiple of 8.
    if not start.terms and isinstance(bin_head, bytes):  # everything before has a constant length
        pieces.append(_PADS[(start.const + len(bin_head)) % 8])
    else:
        extra = f" + len({bin_head})" if isinstance(bin_head, str) else ""
        body.append(f"{indent}q{i} = _pads[({start.expr(len(bin_head) if extra == '' else 0)}{extra}) & 7]")
        pieces.append(f"q{i}")
    pieces.append(bin_head)
    # Message arrays are native and C-contiguous: join reads their buffer, their C-order bytes.
    pieces.append(f"x{i}" if _LITTLE_ENDIAN_HOST else f"_asarray(x{i}, _dt{i})")
    # After the data: aligned, plus the data's size (a multiple of 8 unless the row size is not).
    row_bytes = f.dtype.itemsize * math.prod(d for d in f.shape if isinstance(d, int))
    after = _Offset()
    if f.fixed_shape:
        after.const = (row_bytes) % 8
    elif row_bytes % 8:
        after.terms.append(f"x{i}.nbytes")
    if not f.spec.optional:
        lines.extend(body)
        offset.const, offset.terms = after.const, after.terms
        return pieces
    # An absent array is nil (one byte): its pieces go through a tuple, its size through r{i}.
    items = _join_constants(pieces, env)
    size_after = " + ".join([str(after.const), *after.terms])
    lines.append(f"    if x{i} is None:")
    lines.append(f"        p{i} = (b'\\xc0',)")
    lines.append(f"        r{i} = 1")
    lines.append("    else:")
    lines.extend(body)
    lines.append(f"        p{i} = ({', '.join(items)},)")
    lines.append(f"        r{i} = {size_after}")
    offset.const, offset.terms = 0, [f"r{i}"]
    return [f"*p{i}"]


def _join_constants(segments: list[bytes | str], env: dict[str, Any]) -> list[str]:
    """Expressions for ``segments``: each run of constant bytes becomes one named constant in ``env``."""
    out: list[str] = []
    run = bytearray()
    for seg in [*segments, ""]:
        if isinstance(seg, bytes):
            run += seg
            continue
        if run:
            name = f"_c{len(env)}"
            env[name] = bytes(run)
            out.append(name)
            run.clear()
        if seg:
            out.append(seg)
    return out


_ENCODERS = {cls: _encoder(cls) for cls in MESSAGE_TYPES.values()}
