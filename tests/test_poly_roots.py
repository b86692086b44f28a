"""agent.poly_roots: known roots, degree drops, and the companion-matrix reference."""

from __future__ import annotations

import numpy as np
import pytest

from agent.feasibility import _real_roots_clipped
from agent.poly_roots import roots_in_interval


def _from_roots(real, complex_pairs=(), lead=1.0):
    """Ascending coefficients of lead * prod (t - r) * prod ((t - a)^2 + b^2)."""
    p = np.poly1d([lead])
    for r in real:
        p *= np.poly1d([1.0, -r])
    for a, b in complex_pairs:
        p *= np.poly1d([1.0, -2 * a, a * a + b * b])
    return p.coeffs[::-1]


def test_known_real_roots_inside_the_interval_are_found_in_order():
    c = _from_roots([-1.0, 0.25, 0.5, 1.7, 2.9, 4.0], [(1.0, 0.3)], lead=-2.5)  # degree 8
    out = roots_in_interval(c[None], np.array([0.0]), np.array([3.0]))[0]
    assert out.shape == (8,)
    np.testing.assert_allclose(out[:4], [0.25, 0.5, 1.7, 2.9], rtol=0, atol=1e-13)
    assert np.all(out[4:] == 0.0)  # padding: the interval's start


def test_roots_at_the_ends_and_exact_zeros():
    c = _from_roots([0.0, 1.0, 2.0])  # roots exactly at lo and hi and inside
    out = roots_in_interval(c[None], np.array([0.0]), np.array([2.0]))[0]
    np.testing.assert_allclose(out, [0.0, 1.0, 2.0], atol=1e-15)


def test_degree_drops_and_constants():
    c = np.zeros((3, 8))
    c[0, :2] = [-1.0, 2.0]  # linear: 0.5
    c[1, :3] = [2.0, -3.0, 1.0]  # quadratic with a 1e-20 leading remainder below: roots 1, 2
    c[1, 7] = 1e-20
    c[2, 0] = 3.0  # a non-zero constant: no root
    out = roots_in_interval(c, np.zeros(3), np.full(3, 5.0))
    assert out[0, 0] == 0.5 and np.all(out[0, 1:] == 0.0)
    np.testing.assert_allclose(out[1, :2], [1.0, 2.0], atol=1e-13)
    assert np.all(out[2] == 0.0)


def test_an_empty_or_reversed_interval_gives_its_start():
    c = _from_roots([0.5, 1.5])
    out = roots_in_interval(np.stack([c, c]), np.array([1.0, 3.0]), np.array([1.0, 2.0]))
    assert np.all(out[0] == 1.0) and np.all(out[1] == 3.0)


@pytest.mark.parametrize("degree", [3, 4, 7])
def test_every_real_root_of_the_reference_is_found(rng, degree):
    # Random polynomials with well-separated known real roots and complex pairs; the companion
    # reference's real roots inside [0, T] (imaginary part negligible) must all be found.
    k = 400
    coeffs, lo, hi, truth = [], np.zeros(k), np.full(k, 3.0), []
    for _ in range(k):
        n_pairs = rng.integers(0, degree // 2 + 1)
        n_real = degree - 2 * n_pairs
        real = np.sort(rng.uniform(-1.0, 4.0, n_real))
        while n_real > 1 and np.min(np.diff(real)) < 1e-3:
            real = np.sort(rng.uniform(-1.0, 4.0, n_real))
        pairs = [(rng.uniform(-1, 4), rng.uniform(0.05, 2.0)) for _ in range(n_pairs)]
        coeffs.append(_from_roots(real, pairs, lead=rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 10.0)))
        truth.append(real[(real >= 0.0) & (real <= 3.0)])
    coeffs = np.array(coeffs)
    out = roots_in_interval(coeffs, lo, hi)
    ref = _real_roots_clipped(coeffs, lo, hi)
    for q in range(k):
        t = truth[q]
        # Clustered roots move by up to ~1e-7 with the coefficients' rounding, so the nominal
        # roots are checked loosely and the found ones by the actual polynomial's residual,
        # against the rounding of its evaluation (sum |c_i| |x|^i times a few ulps).
        np.testing.assert_allclose(out[q, :t.size], t, rtol=0, atol=1e-6)
        assert np.all(out[q, t.size:] == 0.0)
        p, size = np.polynomial.Polynomial(coeffs[q]), np.polynomial.Polynomial(np.abs(coeffs[q]))
        for x in out[q, :t.size]:
            assert abs(p(x)) <= 1e-14 * size(abs(x))
        for r in t:  # the reference sees them too (to its own rounding)
            assert np.min(np.abs(ref[q] - r)) < 1e-6
