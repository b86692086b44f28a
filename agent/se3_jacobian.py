"""SE(3) exponential with its left Jacobian, sharing one set of coefficients.

For ``xi = [rho, phi]`` (the project's left-perturbation twists, ``agent.geometry``):
``exp(xi + d) ~ exp(J d) exp(xi)`` with ``J = [[J_l(phi), Q(rho, phi)], [0, J_l(phi)]]``
(Barfoot's ``Q``). The alignment solver needs both at every iteration for a handful of agents,
so the coefficients are computed once, with Python's math for small batches, and every
coefficient switches to its Taylor series below 0.1 rad where the closed forms cancel.
"""

from __future__ import annotations

import math

import numpy as np

from agent.geometry import skew

_SERIES_ANGLE = 0.1  # below this all coefficients use their Taylor series (no cancellation)


def _coefficients(theta: np.ndarray):
    """sin(t)/t, (1-cos t)/t^2, (t-sin t)/t^3 and Barfoot's two Q coefficients, stable for all t."""
    small = theta < _SERIES_ANGLE
    t = np.where(small, 1.0, theta)
    s2 = theta * theta
    s4, s6, s8 = s2 * s2, s2 * s2 * s2, s2 * s2 * s2 * s2
    sin, cos = np.sin(t), np.cos(t)
    a = np.where(small, 1 - s2 / 6 + s4 / 120 - s6 / 5040 + s8 / 362880, sin / t)
    b = np.where(small, 0.5 - s2 / 24 + s4 / 720 - s6 / 40320 + s8 / 3628800, (1 - cos) / t**2)
    c = np.where(small, 1 / 6 - s2 / 120 + s4 / 5040 - s6 / 362880, (t - sin) / t**3)
    d = np.where(small, 1 / 24 - s2 / 720 + s4 / 40320 - s6 / 3628800, (t * t + 2 * cos - 2) / (2 * t**4))
    e = np.where(small, 1 / 120 - s2 / 2520 + s4 / 120960 - s6 / 9979200, (2 * t - 3 * sin + t * cos) / (2 * t**5))
    return a, b, c, d, e


def _coefficients_small(theta: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`_coefficients` for a handful of angles (one per agent), with Python's math.

    The solver evaluates this every iteration for N angles; scalar math is several times
    faster than ~40 numpy calls on length-N arrays and gives the same values.
    """
    rows = []
    for th in np.asarray(theta, dtype=float).ravel().tolist():
        if th < _SERIES_ANGLE:
            s2 = th * th
            s4, s6, s8 = s2 * s2, s2 * s2 * s2, s2 * s2 * s2 * s2
            rows.append((1 - s2 / 6 + s4 / 120 - s6 / 5040 + s8 / 362880,
                         0.5 - s2 / 24 + s4 / 720 - s6 / 40320 + s8 / 3628800,
                         1 / 6 - s2 / 120 + s4 / 5040 - s6 / 362880,
                         1 / 24 - s2 / 720 + s4 / 40320 - s6 / 3628800,
                         1 / 120 - s2 / 2520 + s4 / 120960 - s6 / 9979200))
        else:
            sn, cs = math.sin(th), math.cos(th)
            rows.append((sn / th, (1 - cs) / th**2, (th - sn) / th**3, (th * th + 2 * cs - 2) / (2 * th**4),
                         (2 * th - 3 * sn + th * cs) / (2 * th**5)))
    arr = np.array(rows, dtype=float).reshape(-1, 5)
    return tuple(arr[:, i].reshape(np.shape(theta)) for i in range(5))


def se3_exp_and_left_jacobian(xi: np.ndarray, *, jacobian: bool = True):
    """``exp(xi)`` as ``R (..., 3, 3)``, ``t (..., 3)``, and the left Jacobian ``J (..., 6, 6)``.

    ``exp(xi + d) ~ exp(J d) exp(xi)``; ``J = [[J_l(phi), Q(rho, phi)], [0, J_l(phi)]]`` with
    Barfoot's ``Q``. Equal to :func:`agent.geometry.se3_exp` (tested); one shared set of
    coefficients makes it cheap enough for every solver iteration. ``jacobian=False`` skips J
    (returns None for it).
    """
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., :3], xi[..., 3:]
    th = np.linalg.norm(phi, axis=-1)
    coef = _coefficients_small(th) if th.size <= 64 else _coefficients(th)
    a, b, c, d, e = (k[..., None, None] for k in coef)
    P = skew(phi)
    PP = P @ P
    eye = np.eye(3)
    R = eye + a * P + b * PP
    Jl = eye + b * P + c * PP
    t = np.einsum("...ij,...j->...i", Jl, rho)
    if not jacobian:
        return R, t, None
    Rh = skew(rho)
    PR, RP = P @ Rh, Rh @ P
    PRP = PR @ P
    Q = 0.5 * Rh + c * (PR + RP + PRP) + d * (P @ PR + RP @ P - 3 * PRP) + e * (PRP @ P + P @ PRP)
    J = np.zeros((*xi.shape[:-1], 6, 6))
    J[..., :3, :3] = Jl
    J[..., 3:, 3:] = Jl
    J[..., :3, 3:] = Q
    return R, t, J


def se3_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SE(3) for ``xi = [rho, phi]``. ``(..., 6) -> (..., 6, 6)``."""
    return se3_exp_and_left_jacobian(xi)[2]
