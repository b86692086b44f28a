"""Cycle consistency (agent.alignment_cycles): closures of known triangles, and a rogue map that
coincides with one agent locally while it is 45 degrees off another."""

from __future__ import annotations

import numpy as np

from agent.alignment import align
from agent.alignment_cycles import VerifiedPair, closure_error, closure_errors, contradicted_pairs
from agent.alignment_types import AgentMapInput, AlignmentConfig, AlignmentStatus, EdgeStatus, GateConfig
from agent.descriptors import random_descriptors
from agent.geometry import invert_transform, make_transform, rot_z, se3_adjoint, se3_exp, se3_log, so3_log


def _pair(i, j, D, n, centroid=(0.0, 0.0, 0.0), sigma=1e-3):
    return VerifiedPair(i, j, D[:3, :3], D[:3, 3], n, np.asarray(centroid, dtype=float), sigma**2 * np.eye(6))


def _drift(rng):
    return se3_exp(np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 0.3, 3)]))


def test_relative_corrections_of_any_drifts_close(rng):
    # D_ij relates agent j's drifted estimate E_j p to agent i's E_i p: D_ij = E_i E_j^-1.
    E = [_drift(rng) for _ in range(3)]
    D = {(i, j): E[i] @ invert_transform(E[j]) for i in range(3) for j in range(i + 1, 3)}
    shift, angle, _ = closure_error((_pair(0, 1, D[0, 1], 10), _pair(1, 2, D[1, 2], 10), _pair(0, 2, D[0, 2], 10)))
    assert shift < 1e-12 and angle < 1e-12


def test_closure_error_is_the_perturbation_of_one_edge(rng):
    # Turn D_ik by 0.3 rad about a vertical axis through c: the closure is that turn's inverse, so
    # its angle is 0.3 rad and it leaves c (the pairs' centroid) in place; measured at c + 1 m
    # along x, it moves that point by 2 sin(0.15) m.
    E = [_drift(rng) for _ in range(3)]
    c = np.array([2.0, -1.0, 0.5])
    turn = make_transform(rot_z(0.3), c - rot_z(0.3) @ c)
    ij, jk, ik = (E[a] @ invert_transform(E[b]) for a, b in ((0, 1), (1, 2), (0, 2)))
    shift, angle, _ = closure_error((_pair(0, 1, ij, 10, c), _pair(1, 2, jk, 10, c), _pair(0, 2, turn @ ik, 10, c)))
    assert abs(angle - 0.3) < 1e-12 and shift < 1e-12
    off = c + np.array([1.0, 0.0, 0.0])
    shift, _, _ = closure_error((_pair(0, 1, ij, 10, off), _pair(1, 2, jk, 10, off), _pair(0, 2, turn @ ik, 10, off)))
    assert abs(shift - 2 * np.sin(0.15)) < 1e-12


def _one_closure(ij, jk, ik):
    """The closure of one triangle written out plainly, the reference for the batched form."""
    D_ij, D_jk, D_ik = (make_transform(p.R, p.t) for p in (ij, jk, ik))
    E = D_ij @ D_jk @ invert_transform(D_ik)
    c = 0.5 * (ij.centroid + ik.centroid)
    shift = np.linalg.norm(E[:3, :3] @ c + E[:3, 3] - c)
    A_ij, A_E = se3_adjoint(D_ij), se3_adjoint(E)
    S = ij.cov + A_ij @ jk.cov @ A_ij.T + A_E @ ik.cov @ A_E.T
    xi = se3_log(E)
    return shift, np.linalg.norm(so3_log(E[:3, :3])), xi @ np.linalg.solve(S, xi)


def test_batched_closures_equal_a_loop_over_triangles(rng):
    pairs = []
    for q in range(12):
        A = rng.normal(size=(6, 6))
        pairs.append(VerifiedPair(0, 1, *(lambda D: (D[:3, :3], D[:3, 3]))(_drift(rng)), 10 + q, rng.normal(0, 3, 3),
                                  1e-4 * (A @ A.T + np.eye(6))))
    triangles = rng.integers(0, 12, (40, 3))
    shift, angle, chi2 = closure_errors(pairs, triangles)
    for n, tri in enumerate(triangles):
        ref = _one_closure(*(pairs[q] for q in tri))
        np.testing.assert_allclose([shift[n], angle[n], chi2[n]], ref, rtol=1e-9, atol=1e-12)


def test_a_singular_closure_costs_only_its_own_triangle(rng):
    good = [_pair(0, 1, _drift(rng), 10), _pair(1, 2, _drift(rng), 10), _pair(0, 2, _drift(rng), 10)]
    flat = [_pair(0, 1, _drift(rng), 10, sigma=0.0) for _ in range(3)]
    _, _, chi2 = closure_errors(good + flat, np.array([[0, 1, 2], [3, 4, 5]]))
    assert np.isfinite(chi2[0]) and chi2[0] > 0 and chi2[1] == np.inf


def test_closure_chi2_sums_the_three_fit_covariances():
    # Fits with covariance sigma^2 I each, one of them a pure rotation off: every adjoint is then
    # orthogonal, the closure's covariance is 3 sigma^2 I, and the closure twist xi has
    # chi-square |xi|^2 / (3 sigma^2).
    xi = np.array([0.0, 0.0, 0.0, 0.2, 0.1, -0.3])
    eye = np.eye(4)
    _, _, chi2 = closure_error((_pair(0, 1, eye, 5, sigma=0.1), _pair(1, 2, eye, 5, sigma=0.1),
                                _pair(0, 2, se3_exp(-xi), 5, sigma=0.1)))
    assert abs(chi2 - xi @ xi / (3 * 0.1**2)) < 1e-9


def test_a_triangle_that_does_not_close_keeps_only_its_best_supported_pair():
    eye, turned = np.eye(4), make_transform(rot_z(np.pi / 4), [6.0, -3.0, 0.5])
    pairs = [_pair(0, 1, eye, 185), _pair(0, 2, eye, 22), _pair(1, 2, turned, 363)]  # the observed flight
    assert contradicted_pairs(pairs, 0.75, 0.25, 35.9) == {0, 1}  # (1, 2) failed the gate: the caller keeps it out
    assert contradicted_pairs([_pair(0, 1, eye, 185), _pair(0, 2, eye, 22), _pair(1, 2, eye, 363)],
                              0.75, 0.25, 35.9) == set()
    # A closure within the size bounds passes however significant; one beyond them passes when
    # the fits are too uncertain for it to mean anything (a 0.3 rad error against 0.2 rad fits).
    wobble = make_transform(rot_z(0.2), [0.5, 0.0, 0.0])
    assert contradicted_pairs([_pair(0, 1, eye, 9), _pair(0, 2, eye, 9), _pair(1, 2, wobble, 9)], 0.75, 0.25,
                              35.9) == set()
    swing = make_transform(rot_z(0.3), [0.0, 0.0, 0.0])
    vague = [_pair(0, 1, eye, 9, sigma=0.2), _pair(0, 2, eye, 8, sigma=0.2), _pair(1, 2, swing, 10, sigma=0.2)]
    assert contradicted_pairs(vague, 0.75, 0.25, 35.9) == set()
    sharp = [_pair(0, 1, eye, 9, sigma=0.02), _pair(0, 2, eye, 8, sigma=0.02), _pair(1, 2, swing, 10, sigma=0.02)]
    assert contradicted_pairs(sharp, 0.75, 0.25, 35.9) == {0, 1}
    # Four agents, the rogue 3 (an honest loop 0-1-2, and a rogue that coincides with 0 but is
    # turned against 1 and 2): (0, 1), (0, 2) and (0, 3) are suspects of the failing triangles,
    # whose kept pair is the rogue's strong but rejected one; the honest loop confirms its pairs.
    four = [_pair(0, 1, eye, 100), _pair(0, 2, eye, 100), _pair(1, 2, eye, 100),
            _pair(0, 3, eye, 20), _pair(1, 3, turned, 300), _pair(2, 3, turned, 300)]
    assert contradicted_pairs(four, 0.75, 0.25, 35.9) == {3}  # the loop 0-1-2 confirms its pairs
    assert contradicted_pairs(four[::-1], 0.75, 0.25, 35.9) == {2}  # the same pair, listed in reverse
    without_loop = [four[0], *four[3:]]
    assert contradicted_pairs(without_loop, 0.75, 0.25, 35.9) == {0, 1}  # nothing confirms (0, 1)


def test_a_rogue_that_coincides_with_one_agent_locally_is_contradicted(rng):
    # Landmarks over 20 m. Agent a sees 40 of them; b sees all 200. The rogue copies the map with
    # its first 25 landmarks in place (where a is) and the rest turned 45 degrees and moved 6 m:
    # a's probe finds most of its matches inside the spatial gate, so a and the rogue match gated
    # and agree on a small correction; b and the rogue disagree by 45 degrees.
    L = rng.uniform([-10.0, -10.0, 0.0], [10.0, 10.0, 3.0], (200, 3))
    desc = random_descriptors(200, rng)
    far = make_transform(rot_z(np.pi / 4), [30.0, -3.0, 0.5])
    rogue_pts = np.concatenate([L[:25], L[25:] @ far[:3, :3].T + far[:3, 3]])
    cov = np.broadcast_to(1e-4 * np.eye(3), (200, 3, 3)).copy()

    def agent(name, idx, pts):
        return AgentMapInput(name, np.eye(4), 0.01 * np.eye(6), desc[idx], pts[idx], cov[idx])

    maps = [agent("a", np.arange(40), L), agent("b", np.arange(200), L), agent("rogue", np.arange(200), rogue_pts)]
    off = AlignmentConfig(gate=GateConfig(cycle_chi2=np.inf))
    edges = {e.agents: e for e in align(maps, off).edges}
    assert edges["a", "rogue"].status is EdgeStatus.ACCEPTED and edges["a", "rogue"].n_inliers == 25  # the hole
    assert edges["b", "rogue"].status is EdgeStatus.INCONSISTENT and edges["b", "rogue"].n_inliers == 175

    # The loop a-b-rogue does not close; the rogue's rejected pair with b has the most support, so
    # both a's pairs go for this step: a and b keep their persistent corrections rather than
    # risk one wrong pair.
    res = align(maps)
    edges = {e.agents: e for e in res.edges}
    assert edges["a", "rogue"].status is EdgeStatus.CONTRADICTED
    assert edges["a", "b"].status is EdgeStatus.CONTRADICTED and edges["a", "b"].n_inliers == 40
    assert all(a.status is AlignmentStatus.REJECTED and np.all(a.xi == 0) for a in res.agents)
    # A fourth agent c that sees what b sees: the loop a-b-c closes and confirms a's honest pairs,
    # so only the rogue's goes, and the three honest agents align as they do without it.
    c = agent("c", np.arange(200), L)
    res = align([*maps, c])
    status = {e.agents: e.status for e in res.edges}
    assert status["a", "b"] is status["a", "c"] is status["b", "c"] is EdgeStatus.ACCEPTED
    assert status["a", "rogue"] is EdgeStatus.CONTRADICTED and status["b", "rogue"] is EdgeStatus.INCONSISTENT
    assert res.agent("rogue").status is AlignmentStatus.REJECTED and np.all(res.agent("rogue").xi == 0)
    ref = align([maps[0], maps[1], c])
    for name in ("a", "b", "c"):
        assert res.agent(name).status is AlignmentStatus.ALIGNED
        assert np.abs(res.agent(name).xi - ref.agent(name).xi).max() < 1e-9
