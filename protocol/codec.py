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

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from protocol.codec_encoder import encode, encoder_of
from protocol.codec_layout import MAGIC, TYPES_BY_TAG, FieldLayout, MessageLayout, layout_of, wire_dtype
from protocol.config import require
from protocol.errors import DecodeError, LimitError, ProtocolError, SchemaError, ValidationError
from protocol.messages import SCHEMA_VERSION, Message
from protocol.wire_fast import decode_canonical

__all__ = ["DEFAULT_LIMITS", "MAGIC", "DecodeLimits", "decode", "encode", "encoder_of", "wire_dtype"]

MiB = 1024 * 1024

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
    layout = layout_of(_check_header(envelope))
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
    cls = TYPES_BY_TAG.get(kind)
    if cls is None:
        raise SchemaError("type", f"unknown message type {_printable(kind)}")
    if not isinstance(fields, dict):
        raise DecodeError("fields", f"expected a map of fields, got {type(fields).__name__}")
    return cls


def _decode_nil(f: FieldLayout) -> None:
    if f.spec.optional:
        return None
    raise ValidationError(f.name, "is required but nil on the wire")


def _decode_scalar(value: Any, f: FieldLayout) -> Any:
    # msgpack hands out exactly str, int, float, dict, list (and bool, bytes, None): anything
    # that failed the exact type test above is the wrong wire type.
    if isinstance(value, bool) or not isinstance(value, f.wire_types):
        raise ValidationError(f.name, f"expected {_WIRE_NAMES[f.spec.kind]} on the wire, got {type(value).__name__}")
    return value


def _decode_array(value: Any, f: FieldLayout, dims: dict[str, tuple[int, str]]) -> np.ndarray:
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


def _check_limits(values: Mapping[str, Any], layout: MessageLayout, dims: dict[str, tuple[int, str]],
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
