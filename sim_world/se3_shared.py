"""``se3_exp`` for the simulated VIO's per-frame twists, with its intermediates computed once.

:func:`agent.geometry.se3_exp` builds ``exp(phi)`` and the left Jacobian ``J_l(phi)`` through
two functions that each take the norm of ``phi``, its sine/cosine coefficients, its skew
matrix and the skew matrix's square. For the world's tiny batches (one twist per vehicle,
twice per camera frame) that repetition, not the arithmetic, is most of the cost. This is the
same sequence of numpy operations on the same arrays with each intermediate computed once, so
the result is the same to the last bit (a test compares it with agent.geometry on random and
small-angle twists).
"""

from __future__ import annotations

import numpy as np

from agent.geometry import angle_coefficients, make_transform, skew

_EYE3 = np.eye(3)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential of twists ``xi = [rho, phi]`` ``(..., 6) -> (..., 4, 4)``, equal to agent.geometry.se3_exp."""
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    A, B, C = angle_coefficients(theta)
    S = skew(phi)
    SS = S @ S
    J = _EYE3 + B * S + C * SS  # so3_left_jacobian(phi)
    R = _EYE3 + A * S + B * SS  # so3_exp(phi)
    return make_transform(R, np.einsum("...ij,...j->...i", J, rho))
