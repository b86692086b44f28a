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
    ij, jk, ik = pairs
    D_ij, D_jk, D_ik = (make_transform(p.R, p.t) for p in pairs)
    E = D_ij @ D_jk @ invert_transform(D_ik)
    c = 0.5 * (ij.centroid + ik.centroid)
    shift = float(np.linalg.norm(E[:3, :3] @ c + E[:3, 3] - c))
    angle = float(np.linalg.norm(so3_log(E[:3, :3])))
    A_ij, A_E = se3_adjoint(D_ij), se3_adjoint(E)
    S = ij.cov + A_ij @ jk.cov @ A_ij.T + A_E @ ik.cov @ A_E.T
    xi = se3_log(E)
    try:
        chi2 = float(xi @ np.linalg.solve(S, xi))
    except np.linalg.LinAlgError:
        chi2 = float("inf")
    chi2 = chi2 if np.isfinite(chi2) else float("inf")
    return shift, angle, chi2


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
    confirmed: set[int] = set()
    suspects: set[int] = set()
    for (i, j), q_ij in by_ids.items():
        for k in sorted(neighbours.get(j, set()) & neighbours.get(i, set())):  # k > j > i
            tri = (q_ij, by_ids[(j, k)], by_ids[(i, k)])
            shift, angle, chi2 = closure_error(tuple(pairs[q] for q in tri))
            if (shift <= max_error_m and angle <= max_error_rad) or chi2 <= chi2_threshold:
                confirmed.update(tri)
                continue
            kept = max(tri, key=lambda q: (pairs[q].n_inliers, -pairs[q].i, -pairs[q].j))
            suspects.update(set(tri) - {kept})
    return suspects - confirmed
