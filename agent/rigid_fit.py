"""Batched rigid fits between point sets: Kabsch, RANSAC sampling and degeneracy measures.

The building blocks of :func:`agent.matching.verify_rigid`, kept separate because each is
useful (and testable) on its own. All functions are vectorised over hypotheses and points.
"""

from __future__ import annotations

import numpy as np

from agent.geometry import skew


def kabsch(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform with ``Q ~ R P + t`` (Kabsch/Umeyama without scale).

    ``P, Q (..., s, 3)``; ``weights (..., s)`` non-negative (uniform if omitted). Returns
    ``R (..., 3, 3)`` (a proper rotation, det +1) and ``t (..., 3)``. Minimises
    ``sum_k w_k |Q_k - R P_k - t|^2``; for fewer than three non-collinear points the rotation
    about the degenerate axis is arbitrary but still a rotation.
    """
    P = np.asarray(P, dtype=float)
    Q = np.asarray(Q, dtype=float)
    w = np.ones(P.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), P.shape[:-1])
    wsum = w.sum(axis=-1, keepdims=True)
    wn = (w / np.where(wsum > 0, wsum, 1.0))[..., None]  # (..., s, 1)
    cp = np.sum(wn * P, axis=-2)
    cq = np.sum(wn * Q, axis=-2)
    # Cross-covariance of the centred sets: H = sum w (Q - cq)(P - cp)^T = U S V^T, R = U diag(1,1,d) V^T.
    Hm = np.einsum("...si,...sj->...ij", wn * (Q - cq[..., None, :]), P - cp[..., None, :])
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    R = U @ Vt
    t = cq - np.einsum("...ij,...j->...i", R, cp)
    return R, t


def sample_triples(n: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` samples of three distinct indices from ``range(n)`` (n >= 3). ``-> (count, 3) int64``.

    Each sample is uniform over ordered triples of distinct indices: draw from shrinking ranges
    and shift past the indices already taken.
    """
    if n < 3:
        raise ValueError(f"n: need at least 3 points to sample triples, got {n}")
    i1 = rng.integers(0, n, count)
    i2 = rng.integers(0, n - 1, count)
    i2 = i2 + (i2 >= i1)
    i3 = rng.integers(0, n - 2, count)
    lo, hi = np.minimum(i1, i2), np.maximum(i1, i2)
    i3 = i3 + (i3 >= lo)
    i3 = i3 + (i3 >= hi)
    return np.stack([i1, i2, i3], axis=1).astype(np.int64)


def triangle_heights(tri: np.ndarray) -> np.ndarray:
    """Heights of triangles ``(..., 3, 3)`` (vertices on axis -2) from each vertex. ``-> (..., 3)`` m.

    Height i is the distance of vertex i from the line through the other two; the smallest
    height is zero exactly when the three points are collinear.
    """
    tri = np.asarray(tri, dtype=float)
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=-1)  # twice the area
    sides = np.stack(
        [np.linalg.norm(c - b, axis=-1), np.linalg.norm(a - c, axis=-1), np.linalg.norm(b - a, axis=-1)], axis=-1
    )
    return area2[..., None] / np.maximum(sides, 1e-300)


def spread_about_line(P: np.ndarray) -> float:
    """RMS distance (m) of points ``P (n, 3)`` from their best-fit line; 0 for collinear points."""
    P = np.asarray(P, dtype=float)
    if P.shape[0] < 2:
        return 0.0
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    return float(np.sqrt((s[1] ** 2 + s[2] ** 2) / P.shape[0]))


def mahalanobis_sq(r: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``r_k^T C_k^-1 r_k`` for ``r (n, 3)``, ``C (n, 3, 3)`` (or a shared ``(3, 3)``). ``-> (n,)``.

    Non-invertible covariances give ``inf`` (the point cannot be an inlier).
    """
    r = np.asarray(r, dtype=float)
    C = np.broadcast_to(np.asarray(C, dtype=float), (*r.shape, 3))
    out = np.full(r.shape[0], np.inf)
    det = np.linalg.det(C)
    ok = np.isfinite(det) & (det > 0)
    if np.any(ok):
        x = np.linalg.solve(C[ok], r[ok][..., None])[..., 0]
        out[ok] = np.sum(r[ok] * x, axis=-1)
    return out


def fit_information(p_W: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Fisher information ``(6, 6)`` of a rigid transform fitted to points ``p_W (n, 3)`` in W.

    The fit ``D`` is perturbed on the left, ``exp(delta) D``, so a fitted point moves by
    ``[I, -S(p)] delta``; with residual covariances ``C (n, 3, 3)`` the information is
    ``sum_k J_k^T C_k^-1 J_k``.
    """
    p_W = np.asarray(p_W, dtype=float)
    J = np.concatenate([np.broadcast_to(np.eye(3), (p_W.shape[0], 3, 3)), -skew(p_W)], axis=-1)  # (n, 3, 6)
    CiJ = np.linalg.solve(C, J)
    return np.einsum("nki,nkj->ij", J, CiJ)
