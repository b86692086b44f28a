"""Hamming distances of 256-bit descriptors and the synthetic-descriptor helpers."""

from __future__ import annotations

import numpy as np
import pytest

import agent.descriptors as descriptors
from agent.descriptors import flip_bits, hamming_distances, hamming_rowwise, random_descriptors


def _reference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ua, ub = np.unpackbits(a, axis=1), np.unpackbits(b, axis=1)
    return (ua[:, None, :] != ub[None, :, :]).sum(axis=2)


def test_distances_equal_bit_reference_and_plain_loop(rng):
    a, b = random_descriptors(37, rng), random_descriptors(23, rng)
    d = hamming_distances(a, b)
    assert d.shape == (37, 23) and d.dtype == np.uint16
    assert np.array_equal(d, _reference(a, b))
    loop = np.array([[bin(int.from_bytes(x.tobytes(), "big") ^ int.from_bytes(y.tobytes(), "big")).count("1")
                      for y in b] for x in a])
    assert np.array_equal(d, loop)
    assert np.array_equal(hamming_rowwise(a[:23], b), np.diag(loop[:23]))


def test_known_values_and_empty_sets():
    zero = np.zeros((1, 32), dtype=np.uint8)
    ones = np.full((1, 32), 255, dtype=np.uint8)
    one_bit = zero.copy()
    one_bit[0, 5] = 0b00010000
    d = hamming_distances(np.vstack([zero, ones]), np.vstack([zero, ones, one_bit]))
    assert d.tolist() == [[0, 256, 1], [256, 0, 255]]
    assert hamming_distances(zero[:0], ones).shape == (0, 1)
    assert hamming_distances(zero, ones[:0]).shape == (1, 0)


def test_chunked_rows_equal_one_chunk(rng, monkeypatch):
    a, b = random_descriptors(50, rng), random_descriptors(40, rng)
    full = hamming_distances(a, b)
    monkeypatch.setattr(descriptors, "_CHUNK_ELEMENTS", 100)  # 2 rows per chunk
    assert np.array_equal(hamming_distances(a, b), full)


def test_flip_bits_gives_exact_distances(rng):
    a = random_descriptors(20, rng)
    k = rng.integers(0, 257, 20)
    assert np.array_equal(hamming_rowwise(a, flip_bits(a, k, rng)), k)
    assert np.array_equal(flip_bits(a, 0, rng), a)
    with pytest.raises(ValueError, match="n_bits"):
        flip_bits(a, 257, rng)


def test_rejects_wrong_dtype_or_shape():
    with pytest.raises(ValueError, match="desc_a"):
        hamming_distances(np.zeros((3, 32), dtype=np.int32), np.zeros((3, 32), dtype=np.uint8))
    with pytest.raises(ValueError, match="desc_b"):
        hamming_distances(np.zeros((3, 32), dtype=np.uint8), np.zeros((3, 16), dtype=np.uint8))
