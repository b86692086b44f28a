"""Pairwise feature matching: descriptor matches, then geometric verification by RANSAC.

Two stages, each pure and batched:

1. :func:`match_descriptors`: mutual nearest neighbours in Hamming distance, a ratio test
   (in both directions, so ``match(a, b)`` is ``match(b, a)`` with the roles swapped) and a
   maximum distance. Ties are never matches: the ratio test is strict.
2. :func:`verify_rigid`: the matched points of the two agents, each mapped into W through
   its owner's current pose estimate, must agree up to one rigid transform ``D`` (the
   relative drift of the two estimates): ``p_a^W ~ D p_b^W``. RANSAC draws 3-point samples,
   fits each by Kabsch, scores all hypotheses at once (MSAC) and refines the best on its
   inliers. The inliers are the covisible set of the pair. See :mod:`agent.rigid_fit`.

Randomness comes only through the injected generator; the caller seeds it deterministically
(see :mod:`agent.alignment`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from agent import ransac_kernel
from agent.alignment_jit import Backend, use_kernels
from agent.descriptors import DESCRIPTOR_BITS, hamming_distances
from agent.rigid_fit import (
    fit_information,
    kabsch,
    mahalanobis_sq,
    sample_triples,
    spread_about_line,
    triangle_heights,
)
from protocol.config import require

# chi-square quantiles with 3 degrees of freedom, for reference: 95 % 7.81, 99 % 11.34,
# 99.9 % 16.27.
_CHI2_3_99 = 11.345
_RANSAC_BATCH = 8  # hypotheses scored per batch (the confidence stop is tested after each)


@dataclass(frozen=True)
class MatchingConfig:
    """Descriptor matching thresholds.

    ``max_hamming``: largest accepted distance in bits (of 256); ORB-style descriptors of one
    landmark seen by two cameras typically differ in 20-50 bits, unrelated ones in ~128.
    ``ratio``: best distance must be strictly below ``ratio`` x the second best (both ways).
    ``mutual``: require the match to be the nearest neighbour in both directions.
    """

    max_hamming: int = 64
    ratio: float = 0.8
    mutual: bool = True

    def __post_init__(self) -> None:
        require(0 <= self.max_hamming <= DESCRIPTOR_BITS, "max_hamming", f"must be within [0, {DESCRIPTOR_BITS}]")
        require(0.0 < self.ratio <= 1.0, "ratio", "must be within (0, 1]")


@dataclass(frozen=True)
class VerificationConfig:
    """RANSAC verification of a pair's matches.

    ``ransac_iterations``: most 3-point hypotheses drawn. With 30 % wrong matches a sample is
    clean with probability 0.34, so 200 draws miss a clean one with probability 1e-36.
    ``inlier_chi2``: Mahalanobis bound (3 dof, default 99 %) on ``p_a - D p_b`` under the two
    points' covariances in W. ``min_inliers`` and ``min_inlier_fraction`` (of the matches):
    below either, the pair forms no edge.
    ``min_spread_m``: the inliers' RMS distance from their best-fit line (and a sample
    triangle's smallest height) must reach this, else the rotation about that line is not
    observable and the pair is degenerate. ``refine_rounds``: refit-and-reclassify rounds
    after the best hypothesis. ``ransac_confidence``: stop drawing once a clean sample has been
    seen with this probability, given the best inlier fraction so far (at most
    ``ransac_iterations``; with 30 % outliers about 33 samples, with 3 % a handful).
    """

    ransac_iterations: int = 200
    ransac_confidence: float = 0.999999
    inlier_chi2: float = _CHI2_3_99
    min_inliers: int = 8
    min_inlier_fraction: float = 0.2
    min_spread_m: float = 0.05
    refine_rounds: int = 3

    def __post_init__(self) -> None:
        require(self.ransac_iterations >= 1, "ransac_iterations", "must be at least 1")
        require(0.0 < self.ransac_confidence < 1.0, "ransac_confidence", "must be within (0, 1)")
        require(self.inlier_chi2 > 0.0, "inlier_chi2", "must be positive")
        require(self.min_inliers >= 3, "min_inliers", "must be at least 3 (a rigid fit needs three points)")
        require(0.0 <= self.min_inlier_fraction <= 1.0, "min_inlier_fraction", "must be within [0, 1]")
        require(self.min_spread_m >= 0.0, "min_spread_m", "must be non-negative")
        require(self.refine_rounds >= 0, "refine_rounds", "must be non-negative")


@dataclass(frozen=True)
class DescriptorMatches:
    """Matches between feature sets a and b: ``idx_a[k]`` <-> ``idx_b[k]`` at ``distance[k]`` bits.

    Sorted by ``idx_a``; each index appears at most once on each side.
    """

    idx_a: np.ndarray  # (k,) int64
    idx_b: np.ndarray  # (k,) int64
    distance: np.ndarray  # (k,) int64

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])


# Distance standing for "not a candidate" (excluded by a mask): above any real distance (<= 256).
EXCLUDED = np.iinfo(np.uint16).max


def _second_smallest(d: np.ndarray, axis: int) -> np.ndarray:
    """Second smallest value along ``axis`` (inf where the axis has one candidate)."""
    if d.shape[axis] < 2:
        return np.full(d.shape[1 - axis], np.inf)
    out = np.partition(d, 1, axis=axis).take(1, axis=axis).astype(float)
    out[out >= EXCLUDED] = np.inf
    return out


def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, config: MatchingConfig, allowed: np.ndarray | None = None
) -> DescriptorMatches:
    """Match ``desc_a (m, 32)`` against ``desc_b (n, 32)`` (uint8, 256-bit).

    A pair (i, j) is a match when j is i's nearest neighbour (and, with ``mutual``, i is j's),
    the distance is at most ``max_hamming`` and strictly below ``ratio`` times the second
    best distance of i's row and of j's column. ``allowed (m, n) bool`` (optional) restricts
    the candidates: nearest and second nearest neighbours are taken over the allowed pairs
    only (the definition that :mod:`agent.spatial_matching` computes without the dense
    matrix).
    """
    d = hamming_distances(desc_a, desc_b)
    if allowed is not None:
        d[~np.asarray(allowed, dtype=bool)] = EXCLUDED
    empty = np.zeros(0, dtype=np.int64)
    if d.size == 0:
        return DescriptorMatches(empty, empty.copy(), empty.copy())
    m = d.shape[0]
    best_b = d.argmin(axis=1)  # (m,)
    best_d = d[np.arange(m), best_b].astype(float)
    ok = best_d <= config.max_hamming
    ok &= best_d < config.ratio * _second_smallest(d, axis=1)
    col_second = _second_smallest(d, axis=0)  # (n,)
    ok &= best_d < config.ratio * col_second[best_b]
    if config.mutual:
        best_a = d.argmin(axis=0)  # (n,)
        ok &= best_a[best_b] == np.arange(m)
    idx_a = np.flatnonzero(ok)
    idx_b = best_b[idx_a]
    if not config.mutual and idx_b.size:
        # Without the mutual check two rows may pick one column; keep only unique columns.
        uniq, counts = np.unique(idx_b, return_counts=True)
        keep = np.isin(idx_b, uniq[counts == 1])
        idx_a, idx_b = idx_a[keep], idx_b[keep]
    return DescriptorMatches(idx_a.astype(np.int64), idx_b.astype(np.int64), d[idx_a, idx_b].astype(np.int64))


class VerificationStatus(enum.Enum):
    """Outcome of :func:`verify_rigid`."""

    OK = "ok"
    TOO_FEW_MATCHES = "too_few_matches"  # fewer matches than min_inliers
    TOO_FEW_INLIERS = "too_few_inliers"  # no rigid transform explains enough of them
    DEGENERATE = "degenerate"  # matches (or inliers) nearly collinear: rotation not observable


@dataclass(frozen=True)
class RigidVerification:
    """Result of :func:`verify_rigid`.

    ``inliers (n,) bool`` over the input matches; ``R_ab (3, 3)``, ``t_ab (3,)``: the fitted
    ``D`` with ``p_a ~ R_ab p_b + t_ab`` (identity when no fit); ``fit_cov (6, 6)``:
    covariance of the fit as a left perturbation of D in W (``inf`` diagonal when no fit);
    ``rms_m``: RMS of ``|p_a - D p_b|`` over the inliers.
    """

    status: VerificationStatus
    inliers: np.ndarray
    R_ab: np.ndarray
    t_ab: np.ndarray
    fit_cov: np.ndarray
    rms_m: float

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def _failed(status: VerificationStatus, n: int) -> RigidVerification:
    return RigidVerification(status, np.zeros(n, dtype=bool), np.eye(3), np.zeros(3),
                             np.diag(np.full(6, np.inf)), float("nan"))


def verify_rigid(
    p_a: np.ndarray,
    p_b: np.ndarray,
    cov_a: np.ndarray,
    cov_b: np.ndarray,
    config: VerificationConfig,
    rng: np.random.Generator,
    *,
    lmax_a: np.ndarray | None = None,
    lmax_b: np.ndarray | None = None,
    backend: Backend = Backend.COMPILED,
) -> RigidVerification:
    """RANSAC over 3-point rigid fits between matched points of two agents, both in W.

    ``p_a, p_b (n, 3)`` (m): matched points mapped into W through each agent's pose estimate;
    ``cov_a, cov_b (n, 3, 3)`` (m^2): their covariances in W. Returns the inlier set of the
    best hypothesis after refinement (see :class:`RigidVerification`).

    Hypotheses are scored by a rotation-invariant isotropic bound
    ``|r|^2 / (lmax(cov_a) + lmax(cov_b))``, which never exceeds the true Mahalanobis distance,
    so no true inlier is lost while scoring; the final classification uses the full
    ``cov_a + R cov_b R^T`` under the refined fit. ``lmax_a, lmax_b (n,)``: the largest
    eigenvalues of the covariances, if the caller has them (else computed here).
    ``backend``: the compiled kernel (:mod:`agent.ransac_kernel`) or this numpy reference;
    both draw the same samples and agree to rounding.
    """
    n = p_a.shape[0]
    if n < max(3, config.min_inliers):
        return _failed(VerificationStatus.TOO_FEW_MATCHES, n)
    lmax_a = np.linalg.eigvalsh(cov_a)[:, -1] if lmax_a is None else lmax_a
    lmax_b = np.linalg.eigvalsh(cov_b)[:, -1] if lmax_b is None else lmax_b
    lam = np.maximum(lmax_a + lmax_b, 1e-300)
    thr = config.inlier_chi2

    # All samples are drawn up front (the generator's use does not depend on early stopping),
    # then scored in batches until the standard confidence bound says a clean sample must
    # have been seen: k >= log(1 - confidence) / log(1 - w^3) for inlier fraction w.
    idx = sample_triples(n, config.ransac_iterations, rng)  # (H, 3)
    if use_kernels(backend):
        return _verify_compiled(p_a, p_b, cov_a, cov_b, lam, idx, config)
    sample_b = p_b[idx]
    valid = triangle_heights(sample_b).min(axis=1) >= config.min_spread_m
    if not np.any(valid):
        return _failed(VerificationStatus.DEGENERATE, n)
    idx, sample_b = idx[valid], sample_b[valid]
    best_score, best = np.inf, None
    done = 0
    for start in range(0, idx.shape[0], _RANSAC_BATCH):
        stop = min(idx.shape[0], start + _RANSAC_BATCH)
        R, t = kabsch(sample_b[start:stop], p_a[idx[start:stop]])  # (h, 3, 3), (h, 3)
        pred = np.einsum("hij,nj->hni", R, p_b) + t[:, None, :]
        s = np.sum((p_a[None] - pred) ** 2, axis=-1) / lam[None]  # (h, n)
        score = np.minimum(s, thr).sum(axis=1)  # MSAC: truncated quadratic cost, lower is better
        h = int(np.argmin(score))  # first minimum: deterministic
        if score[h] < best_score:
            best_score, best = score[h], (R[h], t[h], s[h] <= thr)
        done = stop
        w3 = (np.count_nonzero(best[2]) / n) ** 3
        needed = 1.0 if w3 >= 1.0 else (np.inf if w3 <= 0.0 else np.log1p(-config.ransac_confidence) / np.log1p(-w3))
        if done >= needed:
            break
    R_ab, t_ab, inliers = best

    for _ in range(config.refine_rounds):
        if np.count_nonzero(inliers) < 3:
            break
        R_ab, t_ab = kabsch(p_b[inliers], p_a[inliers], weights=1.0 / lam[inliers])
        C = cov_a + R_ab @ cov_b @ R_ab.T
        r = p_a - (p_b @ R_ab.T + t_ab)
        new = mahalanobis_sq(r, C) <= thr
        if np.array_equal(new, inliers):
            break
        inliers = new

    n_in = int(np.count_nonzero(inliers))
    if n_in < config.min_inliers or n_in < config.min_inlier_fraction * n:
        return _failed(VerificationStatus.TOO_FEW_INLIERS, n)
    if spread_about_line(p_b[inliers]) < config.min_spread_m:
        return _failed(VerificationStatus.DEGENERATE, n)
    C = cov_a[inliers] + R_ab @ cov_b[inliers] @ R_ab.T
    info = fit_information(p_b[inliers] @ R_ab.T + t_ab, C)
    try:
        fit_cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return _failed(VerificationStatus.DEGENERATE, n)
    r = p_a[inliers] - (p_b[inliers] @ R_ab.T + t_ab)
    rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    return RigidVerification(VerificationStatus.OK, inliers, R_ab, t_ab, 0.5 * (fit_cov + fit_cov.T), rms)


def _verify_compiled(p_a, p_b, cov_a, cov_b, lam, samples, config: VerificationConfig) -> RigidVerification:
    """:func:`verify_rigid` after sampling, by :func:`agent.ransac_kernel.ransac_kernel`."""
    n = p_a.shape[0]
    inliers, R, t, info = np.zeros(n, dtype=bool), np.empty((3, 3)), np.empty(3), np.empty((6, 6))
    f64 = np.ascontiguousarray
    code, rms = ransac_kernel.ransac_kernel(
        f64(p_a, dtype=float), f64(p_b, dtype=float), f64(cov_a, dtype=float), f64(cov_b, dtype=float), f64(lam),
        samples, _RANSAC_BATCH, float(config.min_spread_m), float(config.inlier_chi2),
        float(np.log1p(-config.ransac_confidence)), int(config.refine_rounds), int(config.min_inliers),
        float(config.min_inlier_fraction), inliers, R, t, info)
    if code == ransac_kernel.TOO_FEW_INLIERS:
        return _failed(VerificationStatus.TOO_FEW_INLIERS, n)
    if code == ransac_kernel.DEGENERATE:
        return _failed(VerificationStatus.DEGENERATE, n)
    try:
        fit_cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return _failed(VerificationStatus.DEGENERATE, n)
    return RigidVerification(VerificationStatus.OK, inliers, R, t, 0.5 * (fit_cov + fit_cov.T), float(rms))
