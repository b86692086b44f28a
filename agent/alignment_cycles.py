"""Cycle consistency of verified pairs: an edge that passed the gate but that a loop contradicts.

The per-pair gate (:class:`agent.alignment_types.GateConfig`) bounds the relative correction
``D_ab`` that RANSAC finds (``p_a ~ D_ab p_b``, both in W). It cannot see a map that is wildly
wrong as a whole but coincides with a neighbour's map in one place: a map turned 45 degrees
about a point keeps the features near that point within the spatial gate, and RANSAC may
fit those few with a small correction. Observed in a real flight: a rogue copy of agent c's
map, turned and shifted, was rejected against c (363 inliers, 45 degrees) and accepted against
b (22 inliers, a small correction), while b and c agreed with each other (185 inliers).

The relative corrections of three agents must close: ``D_ab D_bc D_ca = I`` whatever the
agents' drifts, because each ``D`` relates the same two current estimates. The closure error
is only the fits' noise. A triangle of verified pairs holds at least one wrong edge when its
closure is both large (beyond ``GateConfig.max_cycle_error_m``, measured where the
triangle's shared features are, or ``max_cycle_error_rad``) and significant (chi-square of
the closure under the three fits' covariances above ``GateConfig.cycle_chi2``): a fit on ten
inliers may be off by 0.15 rad honestly, a 45-degree turn on twenty is not noise. Such a
triangle has at least one wrong pair, and support alone cannot say which of the two weaker
ones it is (in that flight a second weak pair, 17 inliers, was just as wrong), so the
triangle keeps only its best-supported pair and suspects the two others. A suspect that
another triangle confirms (one that closes) stays; the rest, if they had passed the gate, are
marked contradicted for this step and do not enter the solve. So with three honest agents
the rogue's coincidental pairs go and the honest ones stay. Losing an honest pair for one
step (two agents and a rogue: nothing confirms them) costs little, since the persistent
correction carries the agents; applying a wrong one does not. Pairs that failed the gate
still take part as evidence: their fits are measurements, only too large to be applied.

The result depends only on the set of verified pairs (every triangle is judged on its own,
ties by pair ids), so it keeps :mod:`agent.alignment`'s order independence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.geometry import invert_transform, make_transform, se3_adjoint, se3_log, so3_log


@dataclass(frozen=True)
class VerifiedPair:
    """One RANSAC-verified pair ``(i, j)``, ``i < j``: ``p_i ~ R p_j + t`` in W.

    ``n_inliers``: its support; ``centroid (3,)``: where its inliers are, by i's estimate in W [m];
    ``cov (6, 6)``: the fit's covariance as a left perturbation ``[rho, phi]`` of D in W.
    """

    i: int
    j: int
    R: np.ndarray
    t: np.ndarray
    n_inliers: int
    centroid: np.ndarray
    cov: np.ndarray


def closure_error(pairs: tuple[VerifiedPair, VerifiedPair, VerifiedPair]) -> tuple[float, float, float]:
    """``(shift_m, angle_rad, chi2)`` of ``E = D_ij D_jk D_ik^-1`` for the pairs (i, j), (j, k), (i, k).

    ``shift_m``: how far E moves the shared features of i, the mean of the (i, j) and (i, k)
    centroids (E maps i's estimate to itself; a rotation error alone would otherwise move
    points by an amount that depends on the origin of W). ``chi2``:
    ``log(E)^T S^-1 log(E)`` with the first-order covariance of the left perturbation of E,
    ``S = C_ij + Ad(D_ij) C_jk Ad(D_ij)^T + Ad(E) C_ik Ad(E)^T``; ``inf`` if S is singular.
    """
    shift, angle, chi2 = closure_errors(list(pairs), np.array([[0, 1, 2]]))
    return float(shift[0]), float(angle[0]), float(chi2[0])


def closure_errors(pairs: list[VerifiedPair], triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`closure_error` of many triangles at once.

    ``triangles (n, 3)``: indices into ``pairs`` of the pairs (i, j), (j, k), (i, k) of each
    triangle. Returns ``shift_m``, ``angle_rad`` and ``chi2``, each ``(n,)``. Batched because
    eight agents have 56 triangles per communication step, and one small linear solve each in
    Python cost a quarter of the alignment.
    """
    R = np.stack([p.R for p in pairs])
    t = np.stack([p.t for p in pairs])
    centroid = np.stack([p.centroid for p in pairs])
    cov = np.stack([p.cov for p in pairs])
    D = make_transform(R, t)
    q_ij, q_jk, q_ik = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    E = D[q_ij] @ D[q_jk] @ invert_transform(D[q_ik])
    c = 0.5 * (centroid[q_ij] + centroid[q_ik])
    moved = np.einsum("nij,nj->ni", E[:, :3, :3], c) + E[:, :3, 3] - c
    shift = np.sqrt(np.sum(moved * moved, axis=1))
    angle = np.linalg.norm(so3_log(E[:, :3, :3]), axis=1)
    A_ij, A_E = se3_adjoint(D[q_ij]), se3_adjoint(E)
    S = cov[q_ij] + A_ij @ cov[q_jk] @ np.swapaxes(A_ij, 1, 2) + A_E @ cov[q_ik] @ np.swapaxes(A_E, 1, 2)
    xi = se3_log(E)
    chi2 = mahalanobis_sq(S, xi)
    chi2[~np.isfinite(chi2)] = np.inf
    return shift, angle, chi2


def mahalanobis_sq(C: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x_n^T C_n^-1 x_n`` for ``C (n, d, d)`` and ``x (n, d)``, ``(n,)``; ``inf`` where ``C_n`` is singular.

    One batched solve; only if some ``C_n`` is singular, one by one, so that it costs only its
    own entry (shared by the pair gate of :mod:`agent.alignment` and the cycle closures).
    """
    try:
        return np.einsum("ni,ni->n", x, np.linalg.solve(C, x[..., None])[..., 0])
    except np.linalg.LinAlgError:
        out = np.full(len(x), np.inf)
        for n in range(len(x)):
            try:
                out[n] = x[n] @ np.linalg.solve(C[n], x[n])
            except np.linalg.LinAlgError:
                pass
        return out


def contradicted_pairs(pairs: list[VerifiedPair], max_error_m: float, max_error_rad: float,
                       chi2_threshold: float) -> set[int]:
    """Indices into ``pairs`` that a triangle contradicts and no triangle confirms.

    ``pairs``: every verified pair, accepted by the gate or not; the caller decides what a
    contradicted pair that had failed the gate anyway means (nothing). A pair is confirmed by
    a triangle that closes; a triangle that does not close contradicts its two weaker pairs.
    """
    by_ids = {(p.i, p.j): q for q, p in enumerate(pairs)}
    neighbours: dict[int, set[int]] = {}
    for p in pairs:
        neighbours.setdefault(p.i, set()).add(p.j)
    triangles = [(q_ij, by_ids[(j, k)], by_ids[(i, k)])
                 for (i, j), q_ij in by_ids.items()
                 for k in sorted(neighbours.get(j, set()) & neighbours.get(i, set()))]  # k > j > i
    confirmed: set[int] = set()
    suspects: set[int] = set()
    if not triangles:
        return suspects
    shift, angle, chi2 = closure_errors(pairs, np.array(triangles, dtype=np.int64))
    closes = ((shift <= max_error_m) & (angle <= max_error_rad)) | (chi2 <= chi2_threshold)
    for tri, ok in zip(triangles, closes, strict=True):
        if ok:
            confirmed.update(tri)
            continue
        kept = max(tri, key=lambda q: (pairs[q].n_inliers, -pairs[q].i, -pairs[q].j))
        suspects.update(set(tri) - {kept})
    return suspects - confirmed
