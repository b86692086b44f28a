"""Descriptor matching, rigid fits, RANSAC verification and track building."""

from __future__ import annotations

import numpy as np
import pytest

from agent.descriptors import flip_bits, random_descriptors
from agent.geometry import rot_x, rot_z, skew
from agent.matching import (
    MatchingConfig,
    VerificationConfig,
    VerificationStatus,
    match_descriptors,
    verify_rigid,
)
from agent.rigid_fit import fit_information, kabsch, sample_triples, spread_about_line, triangle_heights
from agent.tracks import PairMatches, build_tracks
from protocol.config import config_from_dict
from protocol.errors import ConfigError

CFG = MatchingConfig()


def test_matches_recover_a_permutation_and_are_symmetric(rng):
    base = random_descriptors(300, rng)
    perm = rng.permutation(300)
    a = flip_bits(base, 15, rng)
    b = flip_bits(base[perm], 15, rng)
    m = match_descriptors(a, b, CFG)
    assert len(m) == 300
    assert np.array_equal(perm[m.idx_b], m.idx_a)  # b[j] is base[perm[j]]
    assert np.all(m.distance <= 30) and np.all(np.diff(m.idx_a) > 0)
    back = match_descriptors(b, a, CFG)
    assert sorted(zip(back.idx_b.tolist(), back.idx_a.tolist(), strict=True)) == sorted(
        zip(m.idx_a.tolist(), m.idx_b.tolist(), strict=True))


def test_ratio_test_max_distance_and_ties(rng):
    base = random_descriptors(3, rng)
    a = base[:1]
    twin = np.vstack([flip_bits(a, 10, rng), flip_bits(a, 11, rng), base[1:]])  # two near-equal candidates
    assert len(match_descriptors(a, twin, CFG)) == 0  # 10 < 0.8 * 11 fails
    assert len(match_descriptors(a, twin, MatchingConfig(ratio=1.0))) == 1
    far = flip_bits(a, 70, rng)
    assert len(match_descriptors(a, far, CFG)) == 0  # beyond max_hamming
    assert len(match_descriptors(a, far, MatchingConfig(max_hamming=80))) == 1  # single candidate: no ratio
    tie = np.vstack([a, a])
    assert len(match_descriptors(a, tie, MatchingConfig(ratio=1.0))) == 0  # exact tie is never a match
    assert len(match_descriptors(a[:0], tie, CFG)) == 0


def test_non_mutual_matching_keeps_unique_columns(rng):
    a = random_descriptors(5, rng)
    b = a[:1]
    m = match_descriptors(a, b, MatchingConfig(mutual=False, ratio=1.0, max_hamming=256))
    assert len(set(m.idx_b.tolist())) == len(m)


def test_matching_config_validates_and_loads():
    assert config_from_dict(MatchingConfig, {"max_hamming": 50}).max_hamming == 50
    with pytest.raises(ConfigError, match="ratio"):
        MatchingConfig(ratio=1.5)
    with pytest.raises(ConfigError, match="min_inliers"):
        VerificationConfig(min_inliers=2)


def test_kabsch_recovers_a_transform_and_batches_equal_the_loop(rng):
    R = rot_z(0.7) @ rot_x(-0.3)
    t = np.array([0.5, -1.0, 2.0])
    P = rng.normal(size=(4, 10, 3))
    Q = P @ R.T + t
    Rb, tb = kabsch(P, Q)
    assert np.allclose(Rb, R, atol=1e-12) and np.allclose(tb, t, atol=1e-12)
    W = rng.random((4, 10))
    Qn = Q + rng.normal(0, 0.01, Q.shape)
    Rw, tw = kabsch(P, Qn, W)
    for h in range(4):
        Rl, tl = kabsch(P[h], Qn[h], W[h])
        assert np.allclose(Rw[h], Rl, atol=1e-14) and np.allclose(tw[h], tl, atol=1e-14)
    # A mirrored target still yields a proper rotation.
    Rm, _ = kabsch(P[0], P[0] * [1, 1, -1])
    assert np.linalg.det(Rm) == pytest.approx(1.0)


def test_sampling_and_degeneracy_measures(rng):
    idx = sample_triples(5, 4000, rng)
    assert np.all((idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2]))
    counts = np.bincount(idx.ravel(), minlength=5)
    assert np.all(np.abs(counts / counts.sum() - 0.2) < 0.02)
    tri = np.array([[[0.0, 0, 0], [4, 0, 0], [0, 3, 0]]])
    assert np.allclose(triangle_heights(tri), [[2.4, 4.0, 3.0]])  # to the opposite sides
    line = np.outer(np.linspace(0, 1, 20), [1.0, 2.0, 0.5])
    assert spread_about_line(line) < 1e-12
    ring = np.stack([np.cos(np.linspace(0, 2 * np.pi, 400, endpoint=False)),
                     np.sin(np.linspace(0, 2 * np.pi, 400, endpoint=False)), np.zeros(400)], axis=1)
    assert spread_about_line(ring) == pytest.approx(np.sqrt(0.5), rel=1e-9)


def test_fit_information_matches_a_numerical_jacobian(rng):
    p = rng.normal(size=(7, 3))
    C = np.stack([np.diag(rng.uniform(0.5, 2.0, 3)) for _ in range(7)])
    J = np.concatenate([np.broadcast_to(np.eye(3), (7, 3, 3)), -skew(p)], axis=2)
    ref = sum(J[k].T @ np.linalg.inv(C[k]) @ J[k] for k in range(7))
    assert np.allclose(fit_information(p, C), ref, rtol=1e-12)


def _pair(rng, n_true=80, n_wrong=30, noise=0.01):
    p_b = rng.uniform(-3, 3, (n_true + n_wrong, 3))
    R, t = rot_z(0.2), np.array([0.4, -0.2, 0.1])
    p_a = p_b @ R.T + t + rng.normal(0, noise, p_b.shape)
    p_a[n_true:] = rng.uniform(-3, 3, (n_wrong, 3))
    cov = np.broadcast_to(noise**2 * np.eye(3), (*p_b.shape, 3)).copy()
    return p_a, p_b, cov, R, t


def test_verification_finds_exactly_the_true_matches(rng):
    p_a, p_b, cov, R, t = _pair(rng)
    ver = verify_rigid(p_a, p_b, cov, cov, VerificationConfig(), rng)
    assert ver.status is VerificationStatus.OK
    assert ver.n_inliers >= 78 and not np.any(ver.inliers[80:])
    assert np.allclose(ver.R_ab, R, atol=2e-3) and np.allclose(ver.t_ab, t, atol=1e-2)
    assert np.all(np.isfinite(ver.fit_cov)) and np.all(np.linalg.eigvalsh(ver.fit_cov) > 0)


def test_verification_rejects_few_degenerate_or_inconsistent_matches(rng):
    p_a, p_b, cov, _, _ = _pair(rng)
    cfg = VerificationConfig()
    assert verify_rigid(p_a[:5], p_b[:5], cov[:5], cov[:5], cfg, rng).status is VerificationStatus.TOO_FEW_MATCHES
    line = np.outer(np.linspace(0, 3, 40), [1.0, 0.5, 0.2])
    ver = verify_rigid(line + 0.3, line, cov[:40], cov[:40], cfg, rng)
    assert ver.status is VerificationStatus.DEGENERATE and ver.n_inliers == 0
    junk = rng.uniform(-3, 3, (40, 3))
    assert verify_rigid(junk, p_b[:40], cov[:40], cov[:40], cfg, rng).status is VerificationStatus.TOO_FEW_INLIERS


def test_tracks_merge_transitively_and_drop_conflicts():
    # Agent 0 feature 2 ~ agent 1 feature 0 ~ agent 2 feature 4: one landmark seen three times.
    # Agent 0 features 0 and 1 both reach agent 1 feature 3 through agent 2: a conflict.
    matches = [PairMatches(0, 1, np.array([2, 0]), np.array([0, 3])),
               PairMatches(1, 2, np.array([0, 3]), np.array([4, 1])),
               PairMatches(0, 2, np.array([1, 5]), np.array([1, 0]))]
    tr = build_tracks([6, 5, 6], matches)
    assert tr.n_conflicts == 1
    # Surviving tracks: {(0,2),(1,0),(2,4)} and {(0,5),(2,0)}, ordered by their smallest node.
    assert tr.n_tracks == 2
    assert tr.obs_agent.tolist() == [0, 1, 2, 0, 2]
    assert tr.obs_feature.tolist() == [2, 0, 4, 5, 0]
    assert tr.track_start.tolist() == [0, 3, 5]
    assert tr.node_track[0].tolist() == [-1, -1, 0, -1, -1, 1]
    empty = build_tracks([3, 0], [])
    assert empty.n_tracks == 0 and empty.obs_agent.size == 0
