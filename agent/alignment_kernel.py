"""Compiled (numba) inner loops of the joint alignment solve: the same model as the numpy path.

:mod:`agent.alignment_solver` runs one Levenberg-Marquardt loop over an "ops" object; the
numpy reference (:mod:`agent.alignment_numpy`) works with batched numpy over observations and
a dense landmark-coupling matrix; these kernels loop over observations once per step
(:class:`agent.alignment_kernel_ops.KernelOps` calls them):

* :func:`_exp_and_jacobian`: the corrected poses ``exp(xi) T~`` and the left Jacobians;
* :func:`_evaluate`: residuals ``r = R^T (p - t) - z`` in the body frame, their whitened
  squares, the robust weights and the total cost (priors included);
* :func:`_linearize`: per observation its information in W ``W_o = R Lw R^T`` and weighted
  residual ``eps_o``, accumulated into the landmark blocks ``Hpp``, ``gp``, the pose gradients
  and the diagonals of the pose blocks (the damping scale);
* :func:`_reduce`: per landmark, the 3x3 inverse of its (damped) block; every observation of
  landmark k has the same Jacobian structure ``G = [I, -S(p_k)]`` (over the left increment), so
  the net contribution to the pose blocks of observers a, b, ``G^T (d_ab W_a - W_a Hpp^-1 W_b) G``,
  is formed in 3x3 and expanded once. The Schur complement touches only blocks that exist,
  ``sum_k n_k^2`` of them, instead of a dense ``6N x 3K`` product; then ``S = J^T S J + Lp`` in
  xi coordinates.

All loops run in a fixed order without fast-math, so results are deterministic and equal the
numpy path to rounding (tests: 1e-12 relative on the systems, steps and costs).
"""

from __future__ import annotations

import math

import numpy as np

from agent.alignment_jit import jit

_SERIES_ANGLE = 0.1  # as agent.se3_jacobian: Taylor series below 0.1 rad
LOSS_CODES = {"none": 0, "huber": 1, "cauchy": 2}


@jit()
def _mm3(A, B, out):
    """``out = A @ B`` for 3x3 (no allocation)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@jit()
def _exp_and_jacobian(xi, R0, t0, R, t, J, want_j):
    """``R, t = exp(xi) (R0, t0)`` per agent, and the left Jacobian ``J`` of exp at xi (if ``want_j``).

    The formulas and series of :func:`agent.se3_jacobian.se3_exp_and_left_jacobian`, with 3x3
    work arrays allocated once per call.
    """
    P, PP, Re, Jl = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    Rh, PR, RP, PRP, A1, A2 = (np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)),
                               np.empty((3, 3)), np.empty((3, 3)))
    for n in range(xi.shape[0]):
        rx, ry, rz = xi[n, 0], xi[n, 1], xi[n, 2]
        px, py, pz = xi[n, 3], xi[n, 4], xi[n, 5]
        th = math.sqrt(px * px + py * py + pz * pz)
        if th < _SERIES_ANGLE:
            s2 = th * th
            s4, s6, s8 = s2 * s2, s2 * s2 * s2, s2 * s2 * s2 * s2
            a = 1 - s2 / 6 + s4 / 120 - s6 / 5040 + s8 / 362880
            b = 0.5 - s2 / 24 + s4 / 720 - s6 / 40320 + s8 / 3628800
            c = 1 / 6 - s2 / 120 + s4 / 5040 - s6 / 362880
            d = 1 / 24 - s2 / 720 + s4 / 40320 - s6 / 3628800
            e = 1 / 120 - s2 / 2520 + s4 / 120960 - s6 / 9979200
        else:
            sn, cs = math.sin(th), math.cos(th)
            a, b, c = sn / th, (1 - cs) / th**2, (th - sn) / th**3
            d, e = (th * th + 2 * cs - 2) / (2 * th**4), (2 * th - 3 * sn + th * cs) / (2 * th**5)
        P[0, 0], P[0, 1], P[0, 2] = 0.0, -pz, py
        P[1, 0], P[1, 1], P[1, 2] = pz, 0.0, -px
        P[2, 0], P[2, 1], P[2, 2] = -py, px, 0.0
        _mm3(P, P, PP)
        for i in range(3):
            for j in range(3):
                eye = 1.0 if i == j else 0.0
                Re[i, j] = eye + a * P[i, j] + b * PP[i, j]
                Jl[i, j] = eye + b * P[i, j] + c * PP[i, j]
        for i in range(3):
            te = Jl[i, 0] * rx + Jl[i, 1] * ry + Jl[i, 2] * rz
            t[n, i] = Re[i, 0] * t0[n, 0] + Re[i, 1] * t0[n, 1] + Re[i, 2] * t0[n, 2] + te
            for j in range(3):
                R[n, i, j] = Re[i, 0] * R0[n, 0, j] + Re[i, 1] * R0[n, 1, j] + Re[i, 2] * R0[n, 2, j]
        if want_j:
            Rh[0, 0], Rh[0, 1], Rh[0, 2] = 0.0, -rz, ry
            Rh[1, 0], Rh[1, 1], Rh[1, 2] = rz, 0.0, -rx
            Rh[2, 0], Rh[2, 1], Rh[2, 2] = -ry, rx, 0.0
            _mm3(P, Rh, PR)
            _mm3(Rh, P, RP)
            _mm3(PR, P, PRP)
            J[n] = 0.0
            for i in range(3):
                for j in range(3):
                    J[n, i, j] = Jl[i, j]
                    J[n, 3 + i, 3 + j] = Jl[i, j]
            _mm3(P, PR, A1)  # P P Rh
            _mm3(RP, P, A2)  # Rh P P
            for i in range(3):
                for j in range(3):
                    J[n, i, 3 + j] = (0.5 * Rh[i, j] + c * (PR[i, j] + RP[i, j] + PRP[i, j])
                                      + d * (A1[i, j] + A2[i, j] - 3 * PRP[i, j]))
            _mm3(PRP, P, A1)  # P Rh P P
            _mm3(P, PRP, A2)  # P P Rh P
            for i in range(3):
                for j in range(3):
                    J[n, i, 3 + j] += e * (A1[i, j] + A2[i, j])


@jit()
def _evaluate(R, t, agent, landmark, z, info, p, xi, prior_info, loss, c, r, Lr, s, w):
    """Fill ``r, Lr = info r, s = r^T Lr, w`` (robust weight) per observation; return the cost."""
    cost = 0.0
    for n in range(xi.shape[0]):
        for i in range(6):
            acc = 0.0
            for j in range(6):
                acc += prior_info[n, i, j] * xi[n, j]
            cost += xi[n, i] * acc
    rho_sum = 0.0
    for o in range(agent.shape[0]):
        a, k = agent[o], landmark[o]
        d0, d1, d2 = p[k, 0] - t[a, 0], p[k, 1] - t[a, 1], p[k, 2] - t[a, 2]
        for i in range(3):
            r[o, i] = R[a, 0, i] * d0 + R[a, 1, i] * d1 + R[a, 2, i] * d2 - z[o, i]
        so = 0.0
        for i in range(3):
            Lr[o, i] = info[o, i, 0] * r[o, 0] + info[o, i, 1] * r[o, 1] + info[o, i, 2] * r[o, 2]
            so += r[o, i] * Lr[o, i]
        s[o] = so
        if loss == 0:
            w[o] = 1.0
            rho_sum += so
        elif loss == 1:
            rn = math.sqrt(so)
            if rn <= c:
                w[o] = 1.0
                rho_sum += so
            else:
                w[o] = c / max(rn, 1e-300)
                rho_sum += 2 * c * rn - c * c
        else:
            c2 = c * c
            w[o] = 1.0 / (1.0 + so / c2)
            rho_sum += c2 * math.log1p(so / c2)
    return cost + rho_sum


@jit()
def _linearize(R, agent, landmark, p, info, w, Lr, Dx, gx, Hpp, gp, W_W, eps_W):
    """Per observation its information in W ``W_o = R (w info) R^T`` and weighted residual in W
    ``eps_o = R (w Lr)`` (into ``W_W``, ``eps_W``), accumulated into the landmark blocks ``Hpp``,
    ``gp``, the pose gradients ``gx = -sum G^T eps`` and the diagonals ``Dx`` of the pose blocks
    ``sum G^T W G`` (the damping scale). Outputs are zeroed first."""
    Dx[:] = 0.0
    gx[:] = 0.0
    Hpp[:] = 0.0
    gp[:] = 0.0
    T1 = np.empty((3, 3))
    SW = np.empty((3, 3))
    for o in range(agent.shape[0]):
        a, k = agent[o], landmark[o]
        wo = w[o]
        W = W_W[o]
        eps = eps_W[o]
        for i in range(3):  # T1 = R (w info)
            for j in range(3):
                T1[i, j] = wo * (R[a, i, 0] * info[o, 0, j] + R[a, i, 1] * info[o, 1, j] + R[a, i, 2] * info[o, 2, j])
        for i in range(3):  # W = T1 R^T, eps = R (w Lr)
            for j in range(3):
                W[i, j] = T1[i, 0] * R[a, j, 0] + T1[i, 1] * R[a, j, 1] + T1[i, 2] * R[a, j, 2]
            eps[i] = wo * (R[a, i, 0] * Lr[o, 0] + R[a, i, 1] * Lr[o, 1] + R[a, i, 2] * Lr[o, 2])
        x, y, z = p[k, 0], p[k, 1], p[k, 2]
        for j in range(3):  # S(p) W; S(p) rows: (0, -z, y), (z, 0, -x), (-y, x, 0)
            SW[0, j] = -z * W[1, j] + y * W[2, j]
            SW[1, j] = z * W[0, j] - x * W[2, j]
            SW[2, j] = -y * W[0, j] + x * W[1, j]
        # diag(G^T W G) with G = [I, -S(p)]: W_ii, then diag(-S W S) = -(S W) S.
        Dx[a, 0] += W[0, 0]
        Dx[a, 1] += W[1, 1]
        Dx[a, 2] += W[2, 2]
        Dx[a, 3] -= z * SW[0, 1] - y * SW[0, 2]
        Dx[a, 4] -= -z * SW[1, 0] + x * SW[1, 2]
        Dx[a, 5] -= y * SW[2, 0] - x * SW[2, 1]
        gx[a, 0] -= eps[0]
        gx[a, 1] -= eps[1]
        gx[a, 2] -= eps[2]
        gx[a, 3] -= -z * eps[1] + y * eps[2]
        gx[a, 4] -= z * eps[0] - x * eps[2]
        gx[a, 5] -= -y * eps[0] + x * eps[1]
        for i in range(3):
            gp[k, i] += eps[i]
            for j in range(3):
                Hpp[k, i, j] += W[i, j]


@jit()
def _expand(X, x, y, z, out):
    """``out (6, 6) = G^T X G`` for ``X (3, 3)``, ``G = [I, -S(p)]``: ``[[X, -X S], [S X, -S X S]]``."""
    for i in range(3):
        out[i, 0], out[i, 1], out[i, 2] = X[i, 0], X[i, 1], X[i, 2]
        out[3, i] = -z * X[1, i] + y * X[2, i]  # S X
        out[4, i] = z * X[0, i] - x * X[2, i]
        out[5, i] = -y * X[0, i] + x * X[1, i]
    for i in range(6):  # right half: -(left half) S, column-wise
        l0, l1, l2 = out[i, 0], out[i, 1], out[i, 2]
        out[i, 3] = -(z * l1 - y * l2)
        out[i, 4] = -(-z * l0 + x * l2)
        out[i, 5] = -(y * l0 - x * l1)


@jit()
def _inverse3(H, out):
    """Inverse of a symmetric 3x3 by cofactors (as the numpy path); False if not positive definite."""
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 1], H[1, 2], H[2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    if not (det > 0.0 and np.isfinite(det)):
        return False
    out[0, 0], out[0, 1], out[0, 2] = A / det, B / det, C / det
    out[1, 0], out[1, 1], out[1, 2] = B / det, D / det, E / det
    out[2, 0], out[2, 1], out[2, 2] = C / det, E / det, F / det
    return True


@jit()
def _reduce(W_W, eps_W, p, gp, Hpp, agent, starts, J, prior_info, xi, lam, Dx, Dp, S, b, Hinv, V):
    """Damped Schur complement in xi coordinates into ``S (6N, 6N)``, ``b (6N,)``; False if singular.

    All observations of landmark k share ``G = [I, -S(p_k)]``, so its contribution to the pose
    blocks of observers o1, o2 is ``G^T (d_12 W_1 - W_1 Hpp^-1 W_2) G`` and to the right-hand
    side ``G^T (W_o Hpp^-1 gp - eps_o)``: formed in 3x3 first, expanded once. The two terms
    nearly cancel (a landmark seen by two agents informs only their relative pose), so each
    landmark's small net is summed, which keeps the weakly constrained common-motion
    directions accurate. Also fills ``Dp`` (the landmark damping diagonal), ``Hinv`` (damped
    landmark inverses) and ``V_o = W_o Hinv_k``.
    """
    N, K = J.shape[0], Hpp.shape[0]
    Sd = np.zeros((6 * N, 6 * N))
    bd = np.zeros(6 * N)
    for n in range(N):
        for i in range(6):
            Sd[6 * n + i, 6 * n + i] = lam * Dx[n, i]
    H = np.empty((3, 3))
    X = np.empty((3, 3))
    blk = np.empty((6, 6))
    v = np.empty(3)
    for k in range(K):
        for i in range(3):
            Dp[k, i] = max(Hpp[k, i, i], 1e-12)
            for j in range(3):
                H[i, j] = Hpp[k, i, j]
            H[i, i] += lam * Dp[k, i]
        if not _inverse3(H, Hinv[k]):
            return False
        x, y, z = p[k, 0], p[k, 1], p[k, 2]
        for o in range(starts[k], starts[k + 1]):
            for i in range(3):
                for j in range(3):
                    V[o, i, j] = (W_W[o, i, 0] * Hinv[k, 0, j] + W_W[o, i, 1] * Hinv[k, 1, j]
                                  + W_W[o, i, 2] * Hinv[k, 2, j])
        for o1 in range(starts[k], starts[k + 1]):
            r1 = 6 * agent[o1]
            for i in range(3):
                v[i] = V[o1, i, 0] * gp[k, 0] + V[o1, i, 1] * gp[k, 1] + V[o1, i, 2] * gp[k, 2] - eps_W[o1, i]
            bd[r1], bd[r1 + 1], bd[r1 + 2] = bd[r1] + v[0], bd[r1 + 1] + v[1], bd[r1 + 2] + v[2]
            bd[r1 + 3] += -z * v[1] + y * v[2]  # G^T v = [v; S(p) v]
            bd[r1 + 4] += z * v[0] - x * v[2]
            bd[r1 + 5] += -y * v[0] + x * v[1]
            for o2 in range(o1, starts[k + 1]):  # the blocks (o2, o1) are the transposes
                r2 = 6 * agent[o2]
                for i in range(3):
                    for j in range(3):
                        X[i, j] = -(V[o1, i, 0] * W_W[o2, 0, j] + V[o1, i, 1] * W_W[o2, 1, j]
                                    + V[o1, i, 2] * W_W[o2, 2, j])
                        if o1 == o2:
                            X[i, j] += W_W[o1, i, j]
                _expand(X, x, y, z, blk)
                if o1 == o2:
                    for i in range(6):
                        for j in range(6):
                            Sd[r1 + i, r1 + j] += blk[i, j]
                else:
                    for i in range(6):
                        for j in range(6):
                            Sd[r1 + i, r2 + j] += blk[i, j]
                            Sd[r2 + j, r1 + i] += blk[i, j]
    # S = J^T Sd J + Lp, b = J^T bd + Lp xi (J block-diagonal).
    T = np.empty((6, 6))
    for n1 in range(N):
        for n2 in range(N):
            for i in range(6):
                for j in range(6):
                    acc = 0.0
                    for q in range(6):
                        acc += Sd[6 * n1 + i, 6 * n2 + q] * J[n2, q, j]
                    T[i, j] = acc
            for i in range(6):
                for j in range(6):
                    acc = 0.0
                    for q in range(6):
                        acc += J[n1, q, i] * T[q, j]
                    S[6 * n1 + i, 6 * n2 + j] = acc + (prior_info[n1, i, j] if n1 == n2 else 0.0)
        for i in range(6):
            acc = 0.0
            for q in range(6):
                acc += J[n1, q, i] * bd[6 * n1 + q] + prior_info[n1, i, q] * xi[n1, q]
            b[6 * n1 + i] = acc
    return True
