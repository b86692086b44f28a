"""Inputs for exercising the codec: valid random messages and hostile byte strings.

:func:`random_message` builds a valid message of any kind (random rigid transforms, SPD
covariances, all enums, optional arrays present or absent); the benchmarks and the transport
tests use it. :func:`fuzz_inputs` yields an endless mix of hostile inputs for
:func:`protocol.codec.decode`: random bytes, byte-level mutations of valid encodings (bit
flips, truncation, insertion, splices of two encodings), structural mutations made at the
msgpack level (missing and unknown fields, wrong wire types, wrong dtypes, shapes and byte
lengths, bad pads, inconsistent feature counts, bad headers, non-finite values, non-rigid
transforms; repacked with :func:`packb_aligned`, so that they still reach the decoder's fast
path) and hand-crafted msgpack with hostile length prefixes and deep nesting. The CI test draws
10,000 of them, ``covis bench fuzz`` a million. Everything is driven by one injected
``numpy.random.Generator``, so a failing input can be reproduced from its seed and index.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import msgpack
import numpy as np

from protocol.codec import encode
from protocol.messages import (
    DESCRIPTOR_BYTES,
    MESSAGE_TYPES,
    AgentMode,
    AgentStatus,
    DepthImage,
    FeatureMap,
    GroundTruth,
    HealthFlags,
    Message,
    MessageKind,
    TrajectoryPlan,
    VioEstimate,
    VioHealth,
    YawPolicy,
)

# --- valid messages ---------------------------------------------------------------------


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly random rotation matrices, ``(3, 3)`` or ``(n, 3, 3)`` (QR of a Gaussian)."""
    shape = (1 if n is None else n, 3, 3)
    Q, R = np.linalg.qr(rng.normal(size=shape))
    Q = Q * np.sign(np.diagonal(R, axis1=-2, axis2=-1))[..., None, :]
    Q[np.linalg.det(Q) < 0, :, 0] *= -1.0  # a reflection becomes a rotation
    return Q[0] if n is None else Q


def random_transform(rng: np.random.Generator, n: int | None = None, *, scale_m: float = 10.0) -> np.ndarray:
    """Random rigid transforms ``(4, 4)`` or ``(n, 4, 4)``, translations ~ N(0, scale_m^2)."""
    R = random_rotation(rng, n)
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = rng.normal(scale=scale_m, size=(*R.shape[:-2], 3))
    T[..., 3, 3] = 1.0
    return T


def random_spd(rng: np.random.Generator, dim: int, n: int | None = None, *, scale: float = 0.1) -> np.ndarray:
    """Random symmetric positive-definite matrices ``(dim, dim)`` or ``(n, dim, dim)``."""
    A = rng.normal(scale=scale, size=(1 if n is None else n, dim, dim))
    C = A @ np.swapaxes(A, -1, -2) + 1e-6 * np.eye(dim)
    C = 0.5 * (C + np.swapaxes(C, -1, -2))  # exactly symmetric
    return C[0] if n is None else C


def _map_fields(rng: np.random.Generator, m: int, with_ids: bool) -> dict[str, Any]:
    return {
        "descriptors": rng.integers(0, 256, size=(m, DESCRIPTOR_BYTES), dtype=np.uint8),
        "points_B": rng.normal(scale=5.0, size=(m, 3)),
        "point_cov_B": random_spd(rng, 3, m, scale=0.05),
        "landmark_ids": rng.integers(0, 2**40, size=m, dtype=np.int64) if with_ids else None,
    }


def random_message(
    kind: MessageKind,
    rng: np.random.Generator,
    *,
    m: int | None = None,
    agent: str = "a0",
    with_ids: bool | None = None,
    image_hw: tuple[int, int] | None = None,
) -> Message:
    """A valid random message of ``kind``.

    ``m``: features of a map (default: random in [0, 64]). ``with_ids``: include
    ``landmark_ids`` (default: a coin flip). ``image_hw``: depth image size (default: random
    up to 24 x 32). ``agent`` is the sender id (GroundTruth lists 0-4 random agents instead).
    """
    m = int(rng.integers(0, 65)) if m is None else m
    with_ids = bool(rng.integers(2)) if with_ids is None else with_ids
    seq, stamp = int(rng.integers(0, 2**63)), int(rng.integers(0, 2**63))
    if kind is MessageKind.VIO:
        return VioEstimate(agent=agent, seq=seq, stamp_ns=stamp, T_V_B=random_transform(rng),
                           v_V=rng.normal(size=3), pose_cov=random_spd(rng, 6),
                           health=VioHealth(rng.choice([h.value for h in VioHealth])),
                           **_map_fields(rng, m, with_ids))
    if kind is MessageKind.FEATURES:
        return FeatureMap(agent=agent, seq=seq, stamp_ns=stamp, T_W_B=random_transform(rng),
                          pose_cov=random_spd(rng, 6), **_map_fields(rng, m, with_ids))
    if kind is MessageKind.TRAJECTORY:
        c = rng.normal(size=(6, 3))
        return TrajectoryPlan(agent=agent, seq=seq, t_start_ns=stamp, duration_s=float(rng.uniform(0.1, 5.0)),
                              p0=c[0], v0=c[1], a0=c[2], alpha=c[3], beta=c[4], gamma=c[5],
                              yaw_policy=YawPolicy(rng.choice([y.value for y in YawPolicy])),
                              yaw_rad=float(rng.uniform(-np.pi, np.pi)))
    if kind is MessageKind.DEPTH:
        h, w = image_hw if image_hw is not None else (int(rng.integers(1, 25)), int(rng.integers(1, 33)))
        return DepthImage(agent=agent, seq=seq, stamp_ns=stamp, fx_px=float(rng.uniform(100, 600)),
                          fy_px=float(rng.uniform(100, 600)), cx_px=w / 2.0, cy_px=h / 2.0, max_range_m=10.0,
                          T_B_C=random_transform(rng, scale_m=0.1),
                          depth_m=rng.uniform(0.2, 10.0, size=(h, w)).astype(np.float32))
    if kind is MessageKind.STATUS:
        counters = {f"c{i}": int(rng.integers(0, 2**62)) for i in range(int(rng.integers(0, 6)))}
        flags = int(rng.integers(0, 2 * max(HealthFlags)))
        return AgentStatus(agent=agent, seq=seq, stamp_ns=stamp,
                           mode=AgentMode(rng.choice([mo.value for mo in AgentMode])),
                           goal_W=rng.normal(size=3), p_W=rng.normal(size=3), health=flags, counters=counters)
    if kind is MessageKind.TRUTH:
        n = int(rng.integers(0, 5))
        return GroundTruth(seq=seq, stamp_ns=stamp, agents=tuple(f"a{i}" for i in range(n)),
                           T_W_B=random_transform(rng, n), v_W=rng.normal(size=(n, 3)))
    raise ValueError(f"unknown message kind {kind!r}")


def seed_corpus(rng: np.random.Generator, per_kind: int = 3, *, max_features: int = 12) -> list[bytes]:
    """Valid encodings of every message kind (small maps, so that fuzzing stays fast)."""
    out = []
    for kind in MESSAGE_TYPES:
        for _ in range(per_kind):
            m = int(rng.integers(0, max_features + 1))
            out.append(encode(random_message(kind, rng, m=m, image_hw=(int(rng.integers(1, 5)), 3))))
    return out


# --- hostile inputs ---------------------------------------------------------------------

_INTERESTING_BYTES = np.array([0x00, 0x01, 0x7F, 0x80, 0xFF, 0xC0, 0xC1, 0xC4, 0xC6, 0xCF, 0xD3, 0xD6,
                               0xDC, 0xDD, 0xDE, 0xDF, 0x90, 0x9F, 0x80, 0x8F, 0xA0, 0xBF], dtype=np.uint8)
_HOSTILE_VALUES: list[Any] = [None, True, False, 0, -1, 2**63 - 1, 2**64 - 1, -(2**63), 1.5, float("nan"),
                              float("inf"), -0.0, 1e308, "", "x" * 70, "Agent", "a/b", "*", b"", b"\x00" * 7,
                              [], [1, 2, 3], {}, {"a": 1}, {"k": -1}, [[[]]], ["a0", 5]]
_HOSTILE_DTYPES = ["<f4", ">f8", "<f8", "<i8", ">i8", "|u1", "|i1", "|b1", "<u8", "<c16", "|O", "<U3",
                   "|V8", "<M8[ns]", "float64", "", "f" * 50, 5, None]
_KINDS = [k.value for k in MessageKind]


def random_bytes(rng: np.random.Generator, max_len: int = 256) -> bytes:
    return rng.integers(0, 256, size=int(rng.integers(0, max_len + 1)), dtype=np.uint8).tobytes()


def mutate_bytes(data: bytes, rng: np.random.Generator, corpus: Sequence[bytes]) -> bytes:
    """One byte-level mutation of ``data``: flips, overwrites, truncation, insertion, splices."""
    buf = bytearray(data)
    op = int(rng.integers(8))
    if not buf:
        return random_bytes(rng, 32)
    if op == 0:  # flip 1-8 random bits
        for pos in rng.integers(0, len(buf), size=int(rng.integers(1, 9))):
            buf[pos] ^= 1 << int(rng.integers(8))
    elif op == 1:  # overwrite bytes with values that mean something to msgpack
        for pos in rng.integers(0, len(buf), size=int(rng.integers(1, 5))):
            buf[pos] = int(rng.choice(_INTERESTING_BYTES))
    elif op == 2:  # truncate
        del buf[int(rng.integers(0, len(buf))):]
    elif op == 3:  # insert random bytes
        pos = int(rng.integers(0, len(buf) + 1))
        buf[pos:pos] = random_bytes(rng, 16)
    elif op == 4:  # delete a span
        a = int(rng.integers(0, len(buf)))
        del buf[a:a + int(rng.integers(1, 64))]
    elif op == 5:  # splice: the head of this encoding with the tail of another
        other = corpus[int(rng.integers(len(corpus)))]
        buf = buf[: int(rng.integers(0, len(buf) + 1))] + other[int(rng.integers(0, len(other) + 1)):]
    elif op == 6:  # duplicate a span
        a = int(rng.integers(0, len(buf)))
        b = min(len(buf), a + int(rng.integers(1, 64)))
        buf[b:b] = buf[a:b]
    else:  # append garbage (trailing data after a valid envelope)
        buf += random_bytes(rng, 8) or b"\x00"
    return bytes(buf)


def crafted_bytes(rng: np.random.Generator) -> bytes:
    """Hand-made msgpack with hostile length prefixes, deep nesting or extension types."""
    op = int(rng.integers(7))
    huge = int(rng.choice([2**31, 2**32 - 1, 2**24, 65537]))
    if op == 0:  # a bin32/str32 claiming gigabytes
        return bytes([int(rng.choice([0xC6, 0xDB]))]) + struct.pack(">I", huge) + random_bytes(rng, 16)
    if op == 1:  # array32/map32 claiming billions of entries
        return bytes([int(rng.choice([0xDD, 0xDF]))]) + struct.pack(">I", huge) + random_bytes(rng, 16)
    if op == 2:  # nesting far deeper than any message
        depth = int(rng.integers(100, 5000))
        return bytes([int(rng.choice([0x91, 0x81]))]) * depth + b"\xc0"
    if op == 3:  # extension types, including the msgpack timestamp (-1)
        code = int(rng.choice([0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xC7]))
        body = bytes([0xFF if rng.integers(2) else int(rng.integers(0, 128))]) + random_bytes(rng, 16)
        return bytes([code]) + (bytes([len(body)]) if code == 0xC7 else b"") + body
    if op == 4:  # a correct header with a hostile array inside the fields map
        arr = [_pick(rng, ["<f8", "|u1"]), [huge, 3], b"\x00" * int(rng.integers(0, 48))]
        return msgpack.packb([
            "covis", 1, _pick(rng, _KINDS), {"points_B": arr, "descriptors": arr}], use_bin_type=True)
    if op == 5:  # non-string map keys
        return msgpack.packb({1: 2, 3.5: None}, strict_types=False) if rng.integers(2) else b"\x81\xc0\xc0"
    return random_bytes(rng, 64)


def _pick(rng: np.random.Generator, options: Sequence[Any]) -> Any:
    """One element of ``options`` as the Python object itself (``rng.choice`` would coerce it)."""
    return options[int(rng.integers(len(options)))]


def _structural_mutation(env: list, rng: np.random.Generator) -> Any:
    fields: dict = env[3]
    names = list(fields)
    arrays = [k for k, v in fields.items() if isinstance(v, list) and len(v) == 4]
    op = int(rng.integers(14))
    if op == 0 and names:  # drop a field
        del fields[names[int(rng.integers(len(names)))]]
    elif op == 1:  # add an unknown field
        fields[_pick(rng, ["extra", "T_V_B", "agents", "depth_m", "mode", "x" * 30])] = _hostile(rng)
    elif op == 2 and names:  # wrong wire type for a field
        fields[names[int(rng.integers(len(names)))]] = _hostile(rng)
    elif op == 3 and arrays:  # wrong dtype string
        fields[_pick(rng, arrays)][0] = _pick(rng, _HOSTILE_DTYPES)
    elif op == 4 and arrays:  # wrong shape: extra/missing axes, negative or huge sizes, floats
        a = fields[arrays[int(rng.integers(len(arrays)))]]
        shape = list(a[1]) if isinstance(a[1], list) else []
        choice = int(rng.integers(5))
        if choice == 0:
            shape.append(1)
        elif choice == 1 and shape:
            shape.pop()
        elif shape:
            shape[int(rng.integers(len(shape)))] = [-1, 2**40, 1.0, True, "3", 0][int(rng.integers(6))]
        a[1] = shape
    elif op == 5 and arrays:  # data bytes too short or too long, or a bad pad
        a = fields[arrays[int(rng.integers(len(arrays)))]]
        choice = int(rng.integers(3))
        if choice == 2:  # non-zero, too long or not a bin (an all-zero pad of 0-7 bytes is realigned)
            a[2] = _pick(rng, [b"\x01", b"\x00\x00\x07", b"\x00" * 8, b"\x00" * 300, "", None, 0, []])
        elif isinstance(a[3], bytes):
            a[3] = a[3][: max(0, len(a[3]) - int(rng.integers(1, 9)))] if choice else a[3] + b"\x00" * 8
    elif op == 6 and arrays:  # a different but self-consistent feature count in one array
        a = fields[arrays[int(rng.integers(len(arrays)))]]
        if isinstance(a[1], list) and a[1] and isinstance(a[3], bytes) and a[1][0]:
            per_row = len(a[3]) // a[1][0]
            a[1] = [a[1][0] + 1, *a[1][1:]]
            a[3] = a[3] + b"\x00" * per_row
    elif op == 7 and arrays:  # non-finite values inside float arrays
        a = fields[arrays[int(rng.integers(len(arrays)))]]
        if a[0] == "<f8" and isinstance(a[3], bytes) and len(a[3]) >= 8:
            raw = bytearray(a[3])
            pos = 8 * int(rng.integers(len(raw) // 8))
            raw[pos:pos + 8] = struct.pack("<d", _pick(rng, [np.nan, np.inf, -np.inf, 1e308]))
            a[3] = bytes(raw)
    elif op == 8 and arrays:  # swap the payloads of two arrays
        x, y = _pick(rng, arrays), _pick(rng, arrays)
        fields[x], fields[y] = fields[y], fields[x]
    elif op == 9:  # bad header: magic, version, type
        slot = int(rng.integers(3))
        env[slot] = [_hostile(rng), _pick(rng, [0, 2, -1, 2**64 - 1, "1", True, 1.0]),
                     _pick(rng, ["", "FEATURES", "nope", 3, None, *_KINDS])][slot]
    elif op == 10:  # wrong envelope arity or type
        return env[: int(rng.integers(0, 4))] if rng.integers(2) else [*env, None]
    elif op == 11:  # fields not a map
        env[3] = list(fields.items()) if rng.integers(2) else None
    elif op == 12 and arrays:  # random bytes of the right length (breaks rigidity, symmetry, ranges)
        a = fields[arrays[int(rng.integers(len(arrays)))]]
        if isinstance(a[3], bytes):
            a[3] = rng.integers(0, 256, size=len(a[3]), dtype=np.uint8).tobytes()
    else:  # change the message type, keep the fields of the old one
        env[2] = _pick(rng, _KINDS)
    return env


def _hostile(rng: np.random.Generator) -> Any:
    return _pick(rng, _HOSTILE_VALUES)


def mutate_structure(data: bytes, rng: np.random.Generator) -> bytes:
    """Unpack a valid encoding, break one thing at the msgpack level, pack it again (realigned)."""
    env = msgpack.unpackb(data, raw=False)
    return packb_aligned(_structural_mutation(env, rng))


def _map_header_len(n: int) -> int:
    return 1 if n < 16 else 3 if n < 65536 else 5


def _is_array(value: Any) -> bool:
    """A ``[dtype, shape, pad, data]`` value whose pad is valid (0-7 zero bytes) and data a bin."""
    return (isinstance(value, list) and len(value) == 4 and isinstance(value[2], bytes) and len(value[2]) <= 7
            and not any(value[2]) and isinstance(value[3], bytes))


def packb_aligned(env: Any) -> bytes:
    """``msgpack.packb(env)`` after giving each array the pad that puts its data at a multiple of 8
    bytes from the start, as :func:`protocol.codec.encode` does.

    Worked out from msgpack's own packing of each piece, independently of the encoder: the
    reference the tests hold ``encode`` to, and the way edited envelopes keep reaching the
    decoder's fast path. Only valid pads are replaced (an invalid one is left as the hostile
    input it is); anything that is not a 4-item envelope with a field map is packed as it is.
    """
    packb = msgpack.packb
    if not (isinstance(env, list) and len(env) == 4 and isinstance(env[3], dict)):
        return packb(env, use_bin_type=True)
    # The envelope's array header, magic, version and kind, then the field map's header.
    offset = len(packb([*env[:3], {}], use_bin_type=True)) - 1 + _map_header_len(len(env[3]))
    fields = {}
    for key, value in env[3].items():
        offset += len(packb(key, use_bin_type=True))
        if _is_array(value):
            dtype, shape, _, data = value
            # array header, dtype, shape, pad header (2 bytes) + k zero bytes, data bin header, data
            before = 1 + len(packb(dtype, use_bin_type=True)) + len(packb(shape, use_bin_type=True)) + 2
            before += len(packb(data, use_bin_type=True)) - len(data)
            value = [dtype, shape, bytes(-(offset + before) % 8), data]
        fields[key] = value
        offset += len(packb(value, use_bin_type=True))
    return packb([*env[:3], fields], use_bin_type=True)


def fuzz_inputs(rng: np.random.Generator, n: int, corpus: Sequence[bytes] | None = None) -> Iterator[bytes]:
    """Yield ``n`` hostile inputs for :func:`protocol.codec.decode` (see the module docstring).

    Roughly: 15 % random bytes, 35 % byte-level mutations, 40 % structural mutations (some
    stacked with a byte mutation), 10 % crafted msgpack.
    """
    corpus = list(corpus) if corpus is not None else seed_corpus(rng)
    makers: list[tuple[float, Callable[[], bytes]]] = [
        (0.15, lambda: random_bytes(rng)),
        (0.35, lambda: mutate_bytes(corpus[int(rng.integers(len(corpus)))], rng, corpus)),
        (0.30, lambda: mutate_structure(corpus[int(rng.integers(len(corpus)))], rng)),
        (0.10, lambda: mutate_bytes(mutate_structure(corpus[int(rng.integers(len(corpus)))], rng), rng, corpus)),
        (0.10, lambda: crafted_bytes(rng)),
    ]
    weights = np.array([w for w, _ in makers])
    choices = rng.choice(len(makers), size=n, p=weights / weights.sum())
    for c in choices:
        yield makers[int(c)][1]()
