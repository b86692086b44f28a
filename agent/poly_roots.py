"""Real roots of many small polynomials inside an interval (the feasibility checks' extremum times).

``roots_in_interval(coeffs, lo, hi)`` returns, per polynomial, every real root inside
``[lo, hi]``; the unused slots hold ``lo``. The checks evaluate a trajectory quantity at the ends
and at these times, so its extreme over the interval is exact.

Method (compiled): isolation by derivatives. Between two consecutive real roots of ``p'`` the
polynomial ``p`` is monotone, so it has at most one root there, and it has one exactly when
its values at the two ends differ in sign. The roots of ``p'`` come the same way from ``p''``,
down to a linear polynomial. Each bracketed root is refined by the Illinois method (regula
falsi that halves the weight of a stale end) to the last bit or 100 steps. A multiple root at
which ``p`` does not change sign may be missed, which cannot change an extreme: the polynomial
being searched is a derivative, and there the quantity does not turn.

It replaces companion-matrix eigenvalues (:func:`agent.feasibility._real_roots_clipped`, kept
as the reference and used without numba): one LAPACK call per polynomial cost most of a
planning step's dynamic check, and the eigenvalues' real parts carry ~1e-12 of rounding where
this finds the root to ~1e-16.
"""

from __future__ import annotations

import numpy as np

from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit

_SIGNIFICANT = 1e-13  # a leading coefficient below this fraction of the largest is zero (as the reference)
MAX_DEGREE = 8


@_jit()
def _horner(c, d, x):
    y = c[d]
    for i in range(d - 1, -1, -1):
        y = y * x + c[i]
    return y


@_jit()
def _refine(c, d, a, b, fa, fb):
    """The root of the monotone ``c`` (degree ``d``) in ``[a, b]``, where ``fa``, ``fb`` differ in sign."""
    side = 0
    x = a
    for _ in range(100):
        x = (a * fb - b * fa) / (fb - fa)
        if not (a < x < b):  # rounding pushed the secant out: bisect
            x = 0.5 * (a + b)
        if x <= a or x >= b:  # a and b are adjacent doubles
            return x
        fx = _horner(c, d, x)
        if fx == 0.0:
            return x
        if (fx > 0.0) == (fb > 0.0):
            b, fb = x, fx
            if side == 1:
                fa *= 0.5
            side = 1
        else:
            a, fa = x, fx
            if side == -1:
                fb *= 0.5
            side = -1
    return x


@_jit()
def _roots_kernel(coeffs, lo, hi, out):
    """See :func:`roots_in_interval`; ``out (k, D)`` is filled with roots then ``lo``."""
    k, D1 = coeffs.shape
    D = D1 - 1
    chain = np.zeros((D1, D1))  # row j: the j-th derivative's coefficients
    found = np.empty(D1)  # roots of the current level, ascending
    prev = np.empty(D1)
    for r in range(k):
        a, b = lo[r], hi[r]
        for s in range(D):
            out[r, s] = a
        scale = 0.0
        for i in range(D1):
            scale = max(scale, abs(coeffs[r, i]))
        d = 0
        for i in range(D, -1, -1):
            if abs(coeffs[r, i]) > _SIGNIFICANT * (scale if scale > 0.0 else 1.0):
                d = i
                break
        if d < 1 or not (a <= b):
            continue
        for i in range(d + 1):
            chain[0, i] = coeffs[r, i]
        for j in range(1, d):
            for i in range(d - j + 1):
                chain[j, i] = (i + 1) * chain[j - 1, i + 1]
        # Level d - 1 is linear.
        n_prev = 0
        lin0, lin1 = chain[d - 1, 0], chain[d - 1, 1]
        x = -lin0 / lin1
        if a <= x <= b:
            prev[0] = x
            n_prev = 1
        for j in range(d - 2, -1, -1):
            dj = d - j
            n = 0
            x0 = a
            f0 = _horner(chain[j], dj, x0)
            if f0 == 0.0:
                found[n] = x0
                n += 1
            for q in range(n_prev + 1):
                x1 = prev[q] if q < n_prev else b
                f1 = _horner(chain[j], dj, x1)
                if f1 == 0.0:
                    if n == 0 or found[n - 1] != x1:
                        found[n] = x1
                        n += 1
                elif f0 != 0.0 and (f0 > 0.0) != (f1 > 0.0):
                    found[n] = _refine(chain[j], dj, x0, x1, f0, f1)
                    n += 1
                x0, f0 = x1, f1
            for q in range(n):
                prev[q] = found[q]
            n_prev = n
        for q in range(min(n_prev, D)):
            out[r, q] = prev[q]


def roots_in_interval(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Every real root in ``[lo, hi]`` of each polynomial, padded with ``lo``: ``(k, d)``.

    ``coeffs (k, d + 1)``: ascending powers, ``d <= MAX_DEGREE``; ``lo``, ``hi`` ``(k,)``.
    Without numba, the companion-matrix reference (its extra times, real parts of complex roots
    clipped to the interval, are harmless for an extreme).
    """
    coeffs = np.ascontiguousarray(coeffs, dtype=float)
    lo = np.ascontiguousarray(lo, dtype=float)
    hi = np.ascontiguousarray(hi, dtype=float)
    if not HAVE_NUMBA or coeffs.shape[1] - 1 > MAX_DEGREE:  # pragma: no cover
        from agent.feasibility import _real_roots_clipped

        return _real_roots_clipped(coeffs, lo, hi)
    out = np.empty((coeffs.shape[0], coeffs.shape[1] - 1))
    _roots_kernel(coeffs, lo, hi, out)
    return out
