"""The layout of the covis wire format (:mod:`protocol.codec`), precomputed per message class:
each field's wire types, dtype and packed pieces (:func:`layout_of`), shared by the encoder
(:mod:`protocol.codec_encoder`) and the decoder."""

from __future__ import annotations

import functools
from typing import NamedTuple

import msgpack
import numpy as np

from protocol.messages import MESSAGE_TYPES, SCHEMA_VERSION, Message, Spec

MAGIC = "covis"

# Wire types each scalar field kind accepts (bool is excluded from int explicitly).
_WIRE_TYPES: dict[str, tuple[type, ...]] = {
    "ident": (str,),
    "int": (int,),
    "float": (float,),
    "enum": (str,),
    "counters": (dict,),
    "idents": (list,),
}


def wire_dtype(dtype: np.dtype) -> str:
    """The dtype string on the wire: little endian (``"<f8"``) or byte-order free (``"|u1"``)."""
    return np.dtype(dtype).newbyteorder("<").str


class FieldLayout(NamedTuple):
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


class MessageLayout(NamedTuple):
    """Everything the codec precomputes about one message class."""

    cls: type[Message]
    fields: tuple[FieldLayout, ...]
    names: frozenset[str]
    head: bytes  # packed: envelope array header, magic, version, kind, field-map header
    counters: tuple[str, ...]  # fields held to max_counters
    idents: tuple[str, ...]  # fields held to max_agents


@functools.cache
def layout_of(cls: type[Message]) -> MessageLayout:
    fields = []
    for name, spec in cls.specs().items():
        key = msgpack.packb(name)
        if spec.kind == "array":
            le = spec.dtype.newbyteorder("<")
            head = b"\x94" + msgpack.packb(le.str)
            fixed = all(isinstance(d, int) for d in spec.shape)
            if fixed:
                head += msgpack.packb(list(spec.shape))  # constant: no per-message packing
            fields.append(FieldLayout(name, spec, (), le, le.str, spec.shape, key, head, fixed))
        else:
            fields.append(FieldLayout(name, spec, _WIRE_TYPES[spec.kind], None, None, (), key, b"", False))
    head = b"\x94" + msgpack.packb(MAGIC) + msgpack.packb(SCHEMA_VERSION) + msgpack.packb(cls.KIND.value)
    head += _map_header(len(fields))
    return MessageLayout(cls, tuple(fields), frozenset(f.name for f in fields), head,
                   tuple(f.name for f in fields if f.spec.kind == "counters"),
                   tuple(f.name for f in fields if f.spec.kind == "idents"))


TYPES_BY_TAG: dict[str, type[Message]] = {kind.value: cls for kind, cls in MESSAGE_TYPES.items()}


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else (b"\xde" + n.to_bytes(2, "big") if n < 65536 else
                                             b"\xdf" + n.to_bytes(4, "big"))
