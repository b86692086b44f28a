"""256-bit binary descriptors: Hamming distances and helpers for synthetic descriptors.

A descriptor is a row of 32 ``uint8`` (256 bits, ORB/BRIEF style), as carried by
``protocol.messages.FeatureMap.descriptors``. The distance of two descriptors is the number
of differing bits, an integer in [0, 256].

The distance matrix is computed word-wise: each descriptor is viewed as four ``uint64``
words, the outer XOR of one word column is popcounted (``np.bitwise_count``) and the four
counts are summed. That is exact integer arithmetic (no BLAS, no floating point), so the
result is the same on every machine, and it is about as fast as a float32 matrix product over
unpacked bits. Rows are processed in chunks so memory stays bounded for large maps.
"""

from __future__ import annotations

import numpy as np

DESCRIPTOR_BYTES = 32
DESCRIPTOR_BITS = 8 * DESCRIPTOR_BYTES
_WORDS = DESCRIPTOR_BYTES // 8
# Upper bound on the (rows x cols) uint64 temporary of one chunk (32 MB).
_CHUNK_ELEMENTS = 4_000_000


def as_descriptors(desc: np.ndarray, name: str = "descriptors") -> np.ndarray:
    """Check and return ``desc`` as a C-contiguous ``(m, 32) uint8`` array.

    Raises ``ValueError`` naming ``name`` for any other dtype or shape.
    """
    d = np.asarray(desc)
    if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"{name}: expected (m, {DESCRIPTOR_BYTES}) uint8, got {d.shape} {d.dtype}")
    return np.ascontiguousarray(d)


def _words(desc: np.ndarray) -> np.ndarray:
    """``(m, 32) uint8 -> (m, 4) uint64`` view (a copy only if not contiguous)."""
    return np.ascontiguousarray(desc).view(np.uint64)


def hamming_distances(desc_a: np.ndarray, desc_b: np.ndarray) -> np.ndarray:
    """All pairwise Hamming distances between two descriptor sets.

    ``desc_a (m, 32) uint8``, ``desc_b (n, 32) uint8`` -> ``(m, n) uint16`` (bits, 0..256).
    Either set may be empty.
    """
    a = _words(as_descriptors(desc_a, "desc_a"))
    b = _words(as_descriptors(desc_b, "desc_b"))
    m, n = a.shape[0], b.shape[0]
    out = np.empty((m, n), dtype=np.uint16)
    if m == 0 or n == 0:
        return out
    rows = max(1, _CHUNK_ELEMENTS // n)
    for start in range(0, m, rows):  # chunks of rows, not a loop over features
        stop = min(m, start + rows)
        acc = np.zeros((stop - start, n), dtype=np.uint16)
        for w in range(_WORDS):
            acc += np.bitwise_count(np.bitwise_xor.outer(a[start:stop, w], b[:, w]))
        out[start:stop] = acc
    return out


def hamming_rowwise(desc_a: np.ndarray, desc_b: np.ndarray) -> np.ndarray:
    """Distances of corresponding rows: ``(m, 32), (m, 32) -> (m,) uint16``."""
    a = _words(as_descriptors(desc_a, "desc_a"))
    b = _words(as_descriptors(desc_b, "desc_b"))
    if a.shape != b.shape:
        raise ValueError(f"desc_b: {b.shape[0]} rows where desc_a has {a.shape[0]}")
    return np.bitwise_count(a ^ b).sum(axis=1, dtype=np.uint16)


def random_descriptors(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` independent uniformly random descriptors, ``(n, 32) uint8``.

    Two random descriptors differ in 128 +- 8 bits, far above any sensible match threshold.
    """
    return rng.integers(0, 256, size=(n, DESCRIPTOR_BYTES), dtype=np.uint8)


def flip_bits(desc: np.ndarray, n_bits: int | np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Copies of ``desc (m, 32)`` with exactly ``n_bits`` distinct bits flipped per row.

    Models the appearance change of one landmark seen by two cameras: the result is at
    Hamming distance exactly ``n_bits`` (scalar or ``(m,)``) from the input row.
    """
    d = as_descriptors(desc, "desc")
    m = d.shape[0]
    k = np.broadcast_to(np.asarray(n_bits, dtype=np.int64), (m,))
    if np.any((k < 0) | (k > DESCRIPTOR_BITS)):
        raise ValueError(f"n_bits: must be within [0, {DESCRIPTOR_BITS}]")
    # A random permutation of the 256 bit positions per row; flip the first k of them.
    order = np.argsort(rng.random((m, DESCRIPTOR_BITS)), axis=1)
    flip = np.zeros((m, DESCRIPTOR_BITS), dtype=bool)
    np.put_along_axis(flip, order, np.arange(DESCRIPTOR_BITS)[None, :] < k[:, None], axis=1)
    bits = np.unpackbits(d, axis=1).astype(bool) ^ flip
    return np.packbits(bits, axis=1)
