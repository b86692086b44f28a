"""Compiled (numba) RANSAC verification of one pair: the kernel twin of :func:`agent.matching.verify_rigid`.

The same algorithm and the same arithmetic order as the numpy path, written as loops so that a
pair costs tens of microseconds instead of hundreds (the numpy path is ~100 array calls per
pair, each a few microseconds, whatever the match count):

1. the pre-drawn 3-point samples (the generator is used outside, exactly as on the numpy path)
   are screened by their smallest triangle height;
2. each sample is fitted by Kabsch (LAPACK SVD through numba, as numpy's) and scored over all
   matches (MSAC with the isotropic bound), in batches of ``batch`` with the confidence stop
   tested after each batch, so the same hypotheses are drawn and compared;
3. refinement rounds (weighted Kabsch, full Mahalanobis reclassification), the count and
   spread tests, and the fit's information matrix.

Status codes: :data:`OK`, :data:`TOO_FEW_INLIERS`, :data:`DEGENERATE`.
"""

from __future__ import annotations

import math

import numpy as np

from agent.alignment_jit import jit

OK, TOO_FEW_INLIERS, DEGENERATE = 0, 1, 2


@jit()
def _kabsch(P, Q, idx, w, R, t):
    """Weighted Kabsch of rows ``idx`` (``Q ~ R P + t``), arithmetic as :func:`agent.rigid_fit.kabsch`."""
    wsum = 0.0
    for s in idx:
        wsum += w[s]
    if not wsum > 0:
        wsum = 1.0
    cp = np.zeros(3)
    cq = np.zeros(3)
    for s in idx:
        wn = w[s] / wsum
        for c in range(3):
            cp[c] += wn * P[s, c]
            cq[c] += wn * Q[s, c]
    H = np.zeros((3, 3))
    for s in idx:
        wn = w[s] / wsum
        for i in range(3):
            qi = wn * (Q[s, i] - cq[i])
            for j in range(3):
                H[i, j] += qi * (P[s, j] - cp[j])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    if d == 0:
        d = 1.0
    for i in range(3):
        U[i, 2] *= d
    Rn = U @ Vt
    for i in range(3):
        for j in range(3):
            R[i, j] = Rn[i, j]
        t[i] = cq[i] - (Rn[i, 0] * cp[0] + Rn[i, 1] * cp[1] + Rn[i, 2] * cp[2])


@jit()
def _min_height(P, i0, i1, i2):
    """Smallest height of the triangle ``P[i0], P[i1], P[i2]`` (as :func:`agent.rigid_fit.triangle_heights`)."""
    ux, uy, uz = P[i1, 0] - P[i0, 0], P[i1, 1] - P[i0, 1], P[i1, 2] - P[i0, 2]
    vx, vy, vz = P[i2, 0] - P[i0, 0], P[i2, 1] - P[i0, 1], P[i2, 2] - P[i0, 2]
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    area2 = math.sqrt(cx * cx + cy * cy + cz * cz)
    out = np.inf
    for a, b in ((i1, i2), (i2, i0), (i0, i1)):  # the side opposite each vertex
        dx, dy, dz = P[b, 0] - P[a, 0], P[b, 1] - P[a, 1], P[b, 2] - P[a, 2]
        out = min(out, area2 / max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-300))
    return out


@jit()
def _covariance_in_a(cov_a, cov_b, k, R, C):
    """``C = cov_a[k] + R cov_b[k] R^T`` (the residual covariance of match k under D = (R, t))."""
    for i in range(3):
        r0 = R[i, 0] * cov_b[k, 0, 0] + R[i, 1] * cov_b[k, 1, 0] + R[i, 2] * cov_b[k, 2, 0]
        r1 = R[i, 0] * cov_b[k, 0, 1] + R[i, 1] * cov_b[k, 1, 1] + R[i, 2] * cov_b[k, 2, 1]
        r2 = R[i, 0] * cov_b[k, 0, 2] + R[i, 1] * cov_b[k, 1, 2] + R[i, 2] * cov_b[k, 2, 2]
        for j in range(3):
            C[i, j] = cov_a[k, i, j] + (r0 * R[j, 0] + r1 * R[j, 1] + r2 * R[j, 2])


@jit()
def _inverse3(C, out):
    """Inverse of a 3x3 by cofactors (symmetrised input); False unless its determinant is positive."""
    a, b, c = C[0, 0], 0.5 * (C[0, 1] + C[1, 0]), 0.5 * (C[0, 2] + C[2, 0])
    d, e, f = C[1, 1], 0.5 * (C[1, 2] + C[2, 1]), C[2, 2]
    A, B, Cc = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * Cc
    if not (det > 0.0 and np.isfinite(det)):
        return False
    out[0, 0], out[0, 1], out[0, 2] = A / det, B / det, Cc / det
    out[1, 0], out[1, 1], out[1, 2] = B / det, D / det, E / det
    out[2, 0], out[2, 1], out[2, 2] = Cc / det, E / det, F / det
    return True


@jit()
def _classify(p_a, p_b, cov_a, cov_b, R, t, thr, out):
    """``out[k] = (r^T (cov_a + R cov_b R^T)^-1 r <= thr)`` with ``r = p_a - (R p_b + t)``; returns the count."""
    n_in = 0
    C = np.empty((3, 3))
    Ci = np.empty((3, 3))
    r = np.empty(3)
    for k in range(p_a.shape[0]):
        _covariance_in_a(cov_a, cov_b, k, R, C)
        for i in range(3):
            r[i] = p_a[k, i] - (R[i, 0] * p_b[k, 0] + R[i, 1] * p_b[k, 1] + R[i, 2] * p_b[k, 2] + t[i])
        inside = False
        if _inverse3(C, Ci):  # a non-invertible covariance is never an inlier (as mahalanobis_sq)
            m2 = 0.0
            for i in range(3):
                m2 += r[i] * (Ci[i, 0] * r[0] + Ci[i, 1] * r[1] + Ci[i, 2] * r[2])
            inside = m2 <= thr
        out[k] = inside
        n_in += inside
    return n_in


@jit()
def ransac_kernel(p_a, p_b, cov_a, cov_b, lam, samples, batch, min_spread, thr, log_miss, refine_rounds,
                  min_inliers, min_fraction, inliers, R, t, info):
    """Verify one pair (module docstring). Fills ``inliers (n,) bool``, ``R``, ``t``, ``info (6, 6)``.

    ``lam (n,)``: isotropic variance bound per match; ``samples (H, 3)``: the drawn triples;
    ``log_miss = log(1 - confidence)``. Returns ``(status, rms_m)``.
    """
    n = p_a.shape[0]
    valid = np.empty(samples.shape[0], np.int64)
    n_valid = 0
    for h in range(samples.shape[0]):
        if _min_height(p_b, samples[h, 0], samples[h, 1], samples[h, 2]) >= min_spread:
            valid[n_valid] = h
            n_valid += 1
    if n_valid == 0:
        return DEGENERATE, np.nan
    ones = np.ones(n)
    Rh = np.empty((3, 3))
    th = np.empty(3)
    best_score = np.inf
    best_count = 0
    done = 0
    for q in range(n_valid):
        h = valid[q]
        _kabsch(p_b, p_a, samples[h], ones, Rh, th)
        score = 0.0
        for k in range(n):
            s = 0.0
            for i in range(3):
                e = p_a[k, i] - (Rh[i, 0] * p_b[k, 0] + Rh[i, 1] * p_b[k, 1] + Rh[i, 2] * p_b[k, 2] + th[i])
                s += e * e
            score += min(s / lam[k], thr)
        if score < best_score:  # strict: the first minimum wins, as batch argmins compared in order
            best_score = score
            for i in range(3):
                t[i] = th[i]
                for j in range(3):
                    R[i, j] = Rh[i, j]
        done = q + 1
        if done % batch == 0 or done == n_valid:  # the confidence stop, after each batch
            best_count = 0
            for k in range(n):
                s = 0.0
                for i in range(3):
                    e = p_a[k, i] - (R[i, 0] * p_b[k, 0] + R[i, 1] * p_b[k, 1] + R[i, 2] * p_b[k, 2] + t[i])
                    s += e * e
                inliers[k] = s / lam[k] <= thr
                best_count += inliers[k]
            w3 = (best_count / n) ** 3
            if w3 >= 1.0:
                needed = 1.0
            elif w3 <= 0.0:
                needed = np.inf
            else:
                needed = log_miss / math.log1p(-w3)
            if done >= needed:
                break

    new = np.empty(n, np.bool_)
    wts = 1.0 / lam
    for _ in range(refine_rounds):
        if best_count < 3:
            break
        _kabsch(p_b, p_a, np.flatnonzero(inliers), wts, R, t)
        count = _classify(p_a, p_b, cov_a, cov_b, R, t, thr, new)
        same = True
        for k in range(n):
            if new[k] != inliers[k]:
                same = False
                break
        if same:
            break
        inliers[:] = new
        best_count = count

    if best_count < min_inliers or best_count < min_fraction * n:
        return TOO_FEW_INLIERS, np.nan
    sel = np.flatnonzero(inliers)
    X = np.empty((sel.size, 3))
    for c in range(3):
        mean = 0.0
        for s in sel:
            mean += p_b[s, c]
        mean /= sel.size
        for q in range(sel.size):
            X[q, c] = p_b[sel[q], c] - mean
    sv = np.linalg.svd(X, False)[1]
    if math.sqrt((sv[1] ** 2 + sv[2] ** 2) / sel.size) < min_spread:
        return DEGENERATE, np.nan
    # Information of the fit (agent.rigid_fit.fit_information) and the inlier RMS.
    info[:] = 0.0
    J = np.zeros((3, 6))
    C = np.empty((3, 3))
    Ci = np.empty((3, 3))
    p = np.empty(3)
    sq = 0.0
    for s in sel:
        for i in range(3):
            p[i] = R[i, 0] * p_b[s, 0] + R[i, 1] * p_b[s, 1] + R[i, 2] * p_b[s, 2] + t[i]
            e = p_a[s, i] - p[i]
            sq += e * e
        _covariance_in_a(cov_a, cov_b, s, R, C)
        if not _inverse3(C, Ci):
            return DEGENERATE, np.nan
        J[0, 0] = J[1, 1] = J[2, 2] = 1.0  # J = [I, -S(p)]
        J[0, 4], J[0, 5] = p[2], -p[1]
        J[1, 3], J[1, 5] = -p[2], p[0]
        J[2, 3], J[2, 4] = p[1], -p[0]
        for i in range(6):
            c0 = Ci[0, 0] * J[0, i] + Ci[0, 1] * J[1, i] + Ci[0, 2] * J[2, i]
            c1 = Ci[1, 0] * J[0, i] + Ci[1, 1] * J[1, i] + Ci[1, 2] * J[2, i]
            c2 = Ci[2, 0] * J[0, i] + Ci[2, 1] * J[1, i] + Ci[2, 2] * J[2, i]
            for j in range(6):
                info[i, j] += c0 * J[0, j] + c1 * J[1, j] + c2 * J[2, j]
    return OK, math.sqrt(sq / sel.size)
