"""The covis wire format: a msgpack envelope around one message, and a strict decoder.

Envelope (one msgpack array of four items)::

    ["covis", SCHEMA_VERSION, "<kind>", {<field name>: <value>, ...}]

Every field of the message type is present, by name, and nothing else. Values on the wire:

========== =========================================================================
field kind wire value
========== =========================================================================
ident      str
int        int (never bool)
float      float (64-bit; an int is not accepted where a float is due)
enum       str, the enum's value
counters   map of str -> int
idents     array of str
array      ``[dtype, shape, pad, data]``: numpy dtype string (``"<f8"``, ``"|u1"``...),
           array of non-negative ints, a bin of 0-7 zero bytes, and a bin of exactly
           prod(shape) * itemsize bytes, C order, little endian. An absent optional
           array is nil. The encoder sizes each pad so that the data starts at a
           multiple of 8 bytes from the start of the envelope.
========== =========================================================================

:func:`decode` trusts nothing. In order it checks: the byte size, msgpack well-formedness
(with msgpack's own length limits, so a hostile length prefix cannot allocate more than the
input), the envelope and header, the type and schema version, the exact field set, each
field's wire type, each array's dtype (equal to the spec, never cast), shape, pad and byte length,
the size limits (features, pixels, agents, counters), and finally constructs the message,
which validates shapes, the shared feature count, finiteness, rigid transforms and
covariances. Arrays are zero-copy, read-only views on the received bytes (of the payload itself
on the fast path, which the pads make possible: a float64 array can be viewed only where it is
8-byte aligned). Any failure raises one :class:`~protocol.errors.ProtocolError` subclass naming
the field; nothing else escapes.
"""

from __future__ import annotations

import functools
import math
import struct
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import msgpack
import numpy as np

from protocol.config import require
from protocol.errors import DecodeError, LimitError, ProtocolError, SchemaError, ValidationError
from protocol.messages import MESSAGE_TYPES, SCHEMA_VERSION, Message, Spec
from protocol.wire_fast import decode_canonical

MAGIC = "covis"
MiB = 1024 * 1024

# Wire types each scalar field kind accepts (bool is excluded from int explicitly).
_WIRE_TYPES: dict[str, tuple[type, ...]] = {
    "ident": (str,),
    "int": (int,),
    "float": (float,),
    "enum": (str,),
    "counters": (dict,),
    "idents": (list,),
}
_WIRE_NAMES = {"ident": "a string", "int": "an integer", "float": "a float", "enum": "a string",
               "counters": "a map", "idents": "an array of strings"}


@dataclass(frozen=True)
class DecodeLimits:
    """Upper bounds that :func:`decode` enforces before a message is built.

    ``max_bytes``: size of one encoded message (16 MiB, room for 50,000 features with their
    covariances, or a 2048 x 2048 float32 depth image). ``max_features``: features ``m`` of a
    map. ``max_pixels``: ``h * w`` of a depth image. ``max_agents``: entries of a ground-truth
    message. ``max_counters``: entries of an AgentStatus counter map. ``max_str_len``: any
    string on the wire (ids are at most 64 characters, counter names 128).
    """

    max_bytes: int = 16 * MiB
    max_features: int = 50_000
    max_pixels: int = 2048 * 2048
    max_agents: int = 1024
    max_counters: int = 1024
    max_str_len: int = 1024

    def __post_init__(self) -> None:
        for name in ("max_bytes", "max_features", "max_pixels", "max_agents", "max_counters", "max_str_len"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value > 0, name,
                    f"must be a positive integer, got {value!r}")
        require(self.max_bytes <= 1024 * MiB, "max_bytes", "must be at most 1 GiB")


DEFAULT_LIMITS = DecodeLimits()

# The symbolic array dimensions of the message specs, and the limit each is held to.
_DIM_LIMITS = {"m": "max_features", "n": "max_agents"}


def wire_dtype(dtype: np.dtype) -> str:
    """The dtype string on the wire: little endian (``"<f8"``) or byte-order free (``"|u1"``)."""
    return np.dtype(dtype).newbyteorder("<").str


class _Field(NamedTuple):
    """One field of a message type, with what the codec needs precomputed."""

    name: str
    spec: Spec
    wire_types: tuple[type, ...]  # accepted wire types of a scalar field
    dtype: np.dtype | None  # little-endian dtype of an array field
    wire_dtype: str | None
    shape: tuple[int | str, ...]
    key: bytes  # the packed field name
    array_head: bytes  # packed: the [dtype, shape, pad, data] array header, dtype, and a fixed shape
    fixed_shape: bool  # no symbolic dimension: the packed shape is part of array_head


class _Layout(NamedTuple):
    """Everything the codec precomputes about one message class."""

    cls: type[Message]
    fields: tuple[_Field, ...]
    names: frozenset[str]
    head: bytes  # packed: envelope array header, magic, version, kind, field-map header
    counters: tuple[str, ...]  # fields held to max_counters
    idents: tuple[str, ...]  # fields held to max_agents


@functools.cache
def _layout(cls: type[Message]) -> _Layout:
    fields = []
    for name, spec in cls.specs().items():
        key = msgpack.packb(name)
        if spec.kind == "array":
            le = spec.dtype.newbyteorder("<")
            head = b"\x94" + msgpack.packb(le.str)
            fixed = all(isinstance(d, int) for d in spec.shape)
            if fixed:
                head += msgpack.packb(list(spec.shape))  # constant: no per-message packing
            fields.append(_Field(name, spec, (), le, le.str, spec.shape, key, head, fixed))
        else:
            fields.append(_Field(name, spec, _WIRE_TYPES[spec.kind], None, None, (), key, b"", False))
    head = b"\x94" + msgpack.packb(MAGIC) + msgpack.packb(SCHEMA_VERSION) + msgpack.packb(cls.KIND.value)
    head += _map_header(len(fields))
    return _Layout(cls, tuple(fields), frozenset(f.name for f in fields), head,
                   tuple(f.name for f in fields if f.spec.kind == "counters"),
                   tuple(f.name for f in fields if f.spec.kind == "idents"))


_TYPES_BY_TAG: dict[str, type[Message]] = {kind.value: cls for kind, cls in MESSAGE_TYPES.items()}


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else (b"\xde" + n.to_bytes(2, "big") if n < 65536 else
                                             b"\xdf" + n.to_bytes(4, "big"))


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
    """Encode a covis message into one msgpack envelope (see the module docstring).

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
    layout = _layout(cls)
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


def _array_pieces(i: int, f: _Field, value: str, lines: list[str], env: dict[str, Any],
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


# --- decoding ---------------------------------------------------------------------------


def decode(data: bytes | bytearray | memoryview, limits: DecodeLimits = DEFAULT_LIMITS, *,
           full_validation: bool = False) -> Message:
    """Decode and validate one envelope; raise a :class:`ProtocolError` subclass on any flaw.

    The returned message's arrays are read-only, zero-copy views: of ``data`` itself when it is
    a canonical envelope in ``bytes`` (the fast path of :mod:`protocol.wire_fast`), else of the
    msgpack bins (which msgpack copies out of ``data``). The message is built through a trusted path that runs only
    the checks the decoder has not already made; ``full_validation=True`` builds it through
    the public constructor instead, which repeats every check: the reference that tests hold
    the fast path to (both accept and refuse exactly the same inputs, with the same errors).
    """
    try:
        # The fast path first, inline: each call layer costs several times its hot-loop time after
        # an idle gap, and this runs once per received message.
        if type(data) is bytes and not full_validation and len(data) <= limits.max_bytes:
            msg = decode_canonical(data, limits.max_features, limits.max_pixels, limits.max_str_len)
            if msg is not None:
                return msg
        return _decode(data, limits, full_validation)
    except ProtocolError:
        raise
    except Exception as err:  # the contract: nothing but ProtocolError leaves decode()
        raise DecodeError("message", f"internal decoder error ({type(err).__name__}: {err})") from err


def _decode(data: Any, limits: DecodeLimits, full_validation: bool) -> Message:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("payload", f"expected bytes, got {type(data).__name__}")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > limits.max_bytes:
        raise LimitError("payload", f"{size} bytes exceed the limit of {limits.max_bytes}")
    envelope = _unpack(data, limits)
    layout = _layout(_check_header(envelope))
    raw_fields = envelope[3]
    if raw_fields.keys() != layout.names:
        missing = [f.name for f in layout.fields if f.name not in raw_fields]
        if missing:
            raise SchemaError(missing[0], f"missing from {layout.cls.__name__}")
        unknown = [name for name in raw_fields if name not in layout.names]
        raise SchemaError(_printable(unknown[0]), f"unknown field of {layout.cls.__name__}")
    dims: dict[str, tuple[int, str]] = {}
    values = {}
    for f in layout.fields:
        value = raw_fields[f.name]
        if f.dtype is not None:
            values[f.name] = _decode_array(value, f, dims) if value is not None else _decode_nil(f)
        elif type(value) in f.wire_types:  # exact types: bool is not an int here
            values[f.name] = value
        else:
            values[f.name] = _decode_scalar(value, f)
    _check_limits(values, layout, dims, limits)
    if not full_validation:
        return layout.cls._from_decoded(values)
    # Hostile but finite values (1e308) may overflow inside numpy validators' products; that
    # must end in a ValidationError, not a floating-point warning turned exception.
    with np.errstate(all="ignore"):
        return layout.cls(**values)


def _unpack(data: Any, limits: DecodeLimits) -> Any:
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_bin_len=limits.max_bytes,
            max_str_len=limits.max_str_len,
            max_array_len=max(limits.max_agents, 64),
            max_map_len=max(limits.max_counters, 64),
            max_ext_len=0,  # no extension types at all (this also refuses msgpack timestamps)
        )
    except msgpack.ExtraData:
        raise DecodeError("payload", "trailing bytes after the envelope") from None
    except msgpack.StackError:
        raise DecodeError("payload", "msgpack nesting too deep") from None
    except UnicodeDecodeError:
        raise DecodeError("payload", "a msgpack string is not valid UTF-8") from None
    except (ValueError, TypeError, OverflowError, MemoryError) as err:
        raise DecodeError("payload", f"not valid msgpack ({_short(err)})") from None


def _check_header(envelope: Any) -> type[Message]:
    if not isinstance(envelope, list) or len(envelope) != 4:
        raise DecodeError("envelope", "expected a 4-item msgpack array [magic, schema, type, fields]")
    magic, version, kind, fields = envelope
    if magic != MAGIC:
        raise DecodeError("envelope", f"magic is {_printable(magic)}, not {MAGIC!r}")
    if isinstance(version, bool) or not isinstance(version, int):
        raise SchemaError("schema", f"version must be an integer, got {type(version).__name__}")
    if version != SCHEMA_VERSION:
        raise SchemaError("schema", f"version {version} is not supported (this build speaks {SCHEMA_VERSION})")
    if not isinstance(kind, str):
        raise SchemaError("type", f"message type must be a string, got {type(kind).__name__}")
    cls = _TYPES_BY_TAG.get(kind)
    if cls is None:
        raise SchemaError("type", f"unknown message type {_printable(kind)}")
    if not isinstance(fields, dict):
        raise DecodeError("fields", f"expected a map of fields, got {type(fields).__name__}")
    return cls


def _decode_nil(f: _Field) -> None:
    if f.spec.optional:
        return None
    raise ValidationError(f.name, "is required but nil on the wire")


def _decode_scalar(value: Any, f: _Field) -> Any:
    # msgpack hands out exactly str, int, float, dict, list (and bool, bytes, None): anything
    # that failed the exact type test above is the wrong wire type.
    if isinstance(value, bool) or not isinstance(value, f.wire_types):
        raise ValidationError(f.name, f"expected {_WIRE_NAMES[f.spec.kind]} on the wire, got {type(value).__name__}")
    return value


def _decode_array(value: Any, f: _Field, dims: dict[str, tuple[int, str]]) -> np.ndarray:
    name = f.name
    if type(value) is not list or len(value) != 4:
        raise DecodeError(name, "an array must be [dtype, shape, pad, data]")
    dtype_str, shape, pad, data = value
    if dtype_str != f.wire_dtype:
        raise ValidationError(name, f"dtype {_printable(dtype_str)} where {f.wire_dtype!r} is expected")
    if type(shape) is not list or len(shape) != len(f.shape):
        raise ValidationError(name, f"shape must be a list of {len(f.shape)} sizes")
    for axis, (got, expected) in enumerate(zip(shape, f.shape, strict=True)):
        if type(got) is not int or got < 0:
            raise ValidationError(name, f"shape[{axis}] is not a non-negative integer")
        if isinstance(expected, str):
            bound = dims.setdefault(expected, (got, name))
            if bound[0] != got:
                raise ValidationError(
                    name, f"axis {axis} has {got} entries but {expected}={bound[0]} in {bound[1]}"
                )
        elif got != expected:
            raise ValidationError(name, f"shape {tuple(shape)} where axis {axis} must be {expected}")
    # Any pad is accepted here (msgpack has copied the data out anyway); only the fast path needs
    # the one that aligns the data, and leaves any other to this path.
    if type(pad) is not bytes or len(pad) > 7 or pad.count(0) != len(pad):
        raise DecodeError(name, "the pad before the data must be a bin of 0 to 7 zero bytes")
    if type(data) is not bytes:
        raise DecodeError(name, f"array data must be msgpack bin, got {type(data).__name__}")
    expected_len = math.prod(shape) * f.dtype.itemsize
    if len(data) != expected_len:
        raise DecodeError(name, f"{len(data)} data bytes for shape {tuple(shape)} (expected {expected_len})")
    return np.ndarray(shape, f.dtype, data)  # read-only and C-contiguous: a view of the immutable bin


def _check_limits(values: Mapping[str, Any], layout: _Layout, dims: dict[str, tuple[int, str]],
                  limits: DecodeLimits) -> None:
    for dim, limit_name in _DIM_LIMITS.items():
        if dim in dims:
            got, field = dims[dim]
            if got > getattr(limits, limit_name):
                raise LimitError(field, f"{got} entries exceed {limit_name}={getattr(limits, limit_name)}")
    if "h" in dims and "w" in dims:
        pixels = dims["h"][0] * dims["w"][0]
        if pixels > limits.max_pixels:
            raise LimitError(dims["h"][1], f"{pixels} pixels exceed max_pixels={limits.max_pixels}")
    for name in layout.counters:
        if len(values[name]) > limits.max_counters:
            raise LimitError(name, f"{len(values[name])} counters exceed max_counters={limits.max_counters}")
    for name in layout.idents:
        if len(values[name]) > limits.max_agents:
            raise LimitError(name, f"{len(values[name])} ids exceed max_agents={limits.max_agents}")


def _printable(value: Any, width: int = 40) -> str:
    """A bounded repr of hostile input, safe to put into an error message or a log."""
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _short(err: Exception) -> str:
    return _printable(str(err), 80).strip("'\"")
