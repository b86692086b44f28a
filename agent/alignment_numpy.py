"""The numpy reference path of the joint alignment solve (the steps that :mod:`agent.alignment_kernel` compiles).

Batched numpy over observations: residuals and robust weights (:class:`_Evaluation`), the
normal-equation blocks (:class:`_Linearization`), and the Schur complement on the landmarks
with the landmark-pose coupling kept densely per landmark (:func:`_reduced_system`: one
batched 3x3 product and one BLAS product over ``3K``), then the back-substitution.
:class:`NumpyOps` presents them to the solver loop of :mod:`agent.alignment_solver`.
"""

from __future__ import annotations

import numpy as np

from agent.alignment_problem import AlignmentProblem, RobustLoss, SolverConfig
from agent.geometry import skew
from agent.se3_jacobian import se3_exp_and_left_jacobian


def robust_rho_and_weight(s: np.ndarray, loss: RobustLoss, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Loss ``rho(s)`` and IRLS weight ``rho'(s)`` of squared whitened norms ``s``."""
    if loss is RobustLoss.NONE:
        return s, np.ones_like(s)
    if loss is RobustLoss.HUBER:
        r = np.sqrt(s)
        inside = r <= c
        return np.where(inside, s, 2 * c * r - c * c), np.where(inside, 1.0, c / np.maximum(r, 1e-300))
    c2 = c * c
    return c2 * np.log1p(s / c2), 1.0 / (1.0 + s / c2)


def symmetric3_inverse(H: np.ndarray) -> np.ndarray:
    """Inverse of symmetric ``(K, 3, 3)`` matrices by cofactors (several times faster than LAPACK here).

    Raises ``LinAlgError`` if any is singular or not positive definite.
    """
    a, b, c = H[:, 0, 0], H[:, 0, 1], H[:, 0, 2]
    d, e, f = H[:, 1, 1], H[:, 1, 2], H[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    if det.size and not (np.all(det > 0) and np.all(np.isfinite(det))):
        raise np.linalg.LinAlgError("landmark block is singular")
    out = np.stack([A, B, C, B, D, E, C, E, F], axis=-1).reshape(-1, 3, 3)
    return out / det[:, None, None]


class _Structure:
    """Index bookkeeping of a problem that stays fixed across iterations.

    Observations are sorted by landmark (segment sums with ``np.add.reduceat``). The
    landmark-pose coupling blocks are kept densely per landmark, ``Z (K, 6N, 3)`` with zeros
    for agents that do not observe it, so that eliminating all landmarks is one batched 3x3
    product and one matrix product over ``3K`` (BLAS), instead of many small scattered ones.
    """

    def __init__(self, prob: AlignmentProblem):
        order = np.argsort(prob.obs_landmark, kind="stable")
        self.order = order
        self.agent = np.asarray(prob.obs_agent, dtype=np.int64)[order]
        self.landmark = np.asarray(prob.obs_landmark, dtype=np.int64)[order]
        self.z = np.asarray(prob.obs_p_B, dtype=float)[order]
        self.info = np.ascontiguousarray(np.asarray(prob.obs_info, dtype=float)[order])
        self.N, self.K, self.M = prob.n_agents, int(prob.n_landmarks), int(self.agent.shape[0])
        counts = np.bincount(self.landmark, minlength=self.K)
        if self.K and counts.min() == 0:
            raise ValueError("obs_landmark: every landmark needs at least one observation")
        self.starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.slot = self.landmark * self.N + self.agent  # row of Z's (K*N, 6, 3) view
        T0 = np.asarray(prob.T_W_B, dtype=float)
        self.prior_R, self.prior_t = np.ascontiguousarray(T0[:, :3, :3]), np.ascontiguousarray(T0[:, :3, 3])
        self.prior_info = np.asarray(prob.prior_info, dtype=float)
        self.prior_block = block_diag(self.prior_info)
        e36, e6 = np.arange(36), np.arange(6)
        self.agent_idx36 = (self.agent[:, None] * 36 + e36).ravel()
        self.agent_idx6 = (self.agent[:, None] * 6 + e6).ravel()
        self.eye_m = np.broadcast_to(np.eye(3), (self.M, 3, 3))


def _sum_by_agent(st: _Structure, X: np.ndarray) -> np.ndarray:
    """Sum per-observation ``(M, 6, 6)`` or ``(M, 6)`` arrays into agent blocks."""
    if X.ndim == 3:
        return np.bincount(st.agent_idx36, weights=X.reshape(-1), minlength=st.N * 36).reshape(st.N, 6, 6)
    return np.bincount(st.agent_idx6, weights=X.reshape(-1), minlength=st.N * 6).reshape(st.N, 6)


def _sum_by_landmark(st: _Structure, X: np.ndarray) -> np.ndarray:
    if st.M == 0:
        return np.zeros((st.K, *X.shape[1:]))
    return np.add.reduceat(X, st.starts, axis=0)


def block_diag(blocks: np.ndarray) -> np.ndarray:
    """``(N, 6, 6) -> (6N, 6N)`` block-diagonal matrix."""
    N = blocks.shape[0]
    out = np.zeros((N, 6, N, 6))
    out[np.arange(N), :, np.arange(N), :] = blocks
    return out.reshape(6 * N, 6 * N)


class _Evaluation:
    """Residuals and cost at one point (kept to linearise there if the step is accepted)."""

    def __init__(self, st: _Structure, cfg: SolverConfig, xi: np.ndarray, p: np.ndarray):
        self.xi, self.p = xi, p
        Re, te, _ = se3_exp_and_left_jacobian(xi, jacobian=False)
        self.R = Re @ st.prior_R  # (N, 3, 3): T = exp(xi) T~
        self.t = np.einsum("nij,nj->ni", Re, st.prior_t) + te
        self.Ra = self.R[st.agent]
        self.pl = p[st.landmark]
        self.r = np.einsum("mji,mj->mi", self.Ra, self.pl - self.t[st.agent]) - st.z
        self.Lr = np.einsum("mij,mj->mi", st.info, self.r)
        self.s = np.einsum("mi,mi->m", self.r, self.Lr)
        rho, self.w = robust_rho_and_weight(self.s, cfg.loss, cfg.loss_scale)
        self.unit_weights = cfg.loss is RobustLoss.NONE
        self.cost = float(np.einsum("ni,nij,nj->", xi, st.prior_info, xi) + rho.sum())


class _Linearization:
    """Normal-equation blocks at one point, pose blocks over the left increment delta.

    A landmark observation moves by ``[I, -S(p)] delta`` under ``T <- exp(delta) T``; the
    variable ``xi`` relates to delta by ``delta = J(xi) dxi``, applied on the reduced system.
    """

    def __init__(self, st: _Structure, ev: _Evaluation):
        Ra = ev.Ra
        RaT = np.ascontiguousarray(np.swapaxes(Ra, 1, 2))
        Cw = st.info if ev.unit_weights else ev.w[:, None, None] * st.info
        CW = Ra @ Cw @ RaT  # observation information in W (= its landmark block)
        wLr = ev.Lr if ev.unit_weights else ev.w[:, None] * ev.Lr
        eps = np.einsum("mij,mj->mi", Ra, wLr)  # weighted residual in W
        Sp = skew(ev.pl)
        Hxp = np.empty((st.M, 6, 3))  # H_delta,p = -G^T CW with G = [I, -S(p)]: -[CW; S CW]
        np.negative(CW, out=Hxp[:, :3])
        np.matmul(Sp, Hxp[:, :3], out=Hxp[:, 3:])
        Hxx_o = np.empty((st.M, 6, 6))  # G^T CW G = -Hxp G = [-Hxp, Hxp S(p)]
        np.negative(Hxp, out=Hxx_o[:, :, :3])
        np.matmul(Hxp, Sp, out=Hxx_o[:, :, 3:])
        self.Hxx = _sum_by_agent(st, Hxx_o)  # (N, 6, 6)
        self.Dx = np.maximum(np.diagonal(self.Hxx, axis1=1, axis2=2), 1e-12)
        gx_o = np.empty((st.M, 6))  # -G^T eps = -[eps; S eps]
        np.negative(eps, out=gx_o[:, :3])
        gx_o[:, 3:] = np.einsum("mij,mj->mi", Sp, gx_o[:, :3])
        self.gx = _sum_by_agent(st, gx_o)
        self.Hpp = _sum_by_landmark(st, CW)
        self.gp = _sum_by_landmark(st, eps)
        Z = np.zeros((st.K * st.N, 6, 3))
        Z[st.slot] = Hxp
        self.Z = Z.reshape(st.K, st.N * 6, 3)
        self.Zr = np.ascontiguousarray(self.Z.transpose(1, 0, 2)).reshape(st.N * 6, st.K * 3)
        if np.any(ev.xi):
            _, _, self.J = se3_exp_and_left_jacobian(ev.xi)
        else:
            self.J = np.broadcast_to(np.eye(6), (st.N, 6, 6))
        self.Jb = block_diag(self.J)
        self.xi = ev.xi


def _reduced_system(st: _Structure, lin: _Linearization, lam: float):
    """Damped Schur complement on the landmarks, in xi coordinates.

    ``S = J^T (Hxx + lam D - sum_k Z_k Hpp_k^-1 Z_k^T) J + Lp`` and the matching ``b``;
    damping ``lam diag(.)`` is applied to the delta pose blocks and to the landmark blocks
    before elimination. Returns ``S, b, Hpp_inv, Y`` (``Y_k = Z_k Hpp_k^-1``) and the landmark
    damping diagonal.
    """
    N = st.N
    Dp = np.maximum(np.diagonal(lin.Hpp, axis1=1, axis2=2), 1e-12)
    Hpp = lin.Hpp
    Hxx = lin.Hxx
    if lam:
        Hpp = Hpp.copy()
        Hpp[:, [0, 1, 2], [0, 1, 2]] += lam * Dp
        Hxx = Hxx.copy()
        Hxx[:, np.arange(6), np.arange(6)] += lam * lin.Dx
    Hpp_inv = symmetric3_inverse(Hpp)
    Y = lin.Z @ Hpp_inv  # (K, 6N, 3)
    Yr = np.ascontiguousarray(Y.transpose(1, 0, 2)).reshape(6 * N, 3 * st.K)
    Sd = block_diag(Hxx) - Yr @ lin.Zr.T
    bd = lin.gx.reshape(-1) - Yr @ lin.gp.reshape(-1)
    S = lin.Jb.T @ Sd @ lin.Jb + st.prior_block
    b = lin.Jb.T @ bd + (st.prior_block @ lin.xi.reshape(-1))
    return S, b, Hpp_inv, Y, Dp


def _back_substitute(st: _Structure, lin: _Linearization, Hpp_inv: np.ndarray, ddelta: np.ndarray) -> np.ndarray:
    """Landmark steps ``dp = -Hpp^-1 (gp + Z^T ddelta)`` for pose increments ``ddelta (N, 6)``."""
    rhs = lin.gp + (ddelta.reshape(-1) @ lin.Zr).reshape(st.K, 3)
    return -np.einsum("kij,kj->ki", Hpp_inv, rhs)


class NumpyOps:
    """The solver's steps on the numpy reference path (the same interface as
    :class:`agent.alignment_kernel.KernelOps`)."""

    def __init__(self, prob: AlignmentProblem, config: SolverConfig):
        self.st = _Structure(prob)
        self.cfg = config
        self.order, self.prior_info = self.st.order, self.st.prior_info
        self.N, self.K, self.M = self.st.N, self.st.K, self.st.M

    def evaluate(self, xi: np.ndarray, p: np.ndarray) -> _Evaluation:
        return _Evaluation(self.st, self.cfg, xi, p)

    def linearize(self, ev: _Evaluation) -> _Linearization:
        return _Linearization(self.st, ev)

    def reduce(self, lin: _Linearization, lam: float):
        S, b, Hpp_inv, Y, Dp = _reduced_system(self.st, lin, lam)
        return S, b, (Hpp_inv, Y, Dp)

    def back_substitute(self, lin: _Linearization, red, dxi: np.ndarray):
        """Pose increments ``ddelta = J dxi`` and the landmark steps."""
        ddelta = np.einsum("nij,nj->ni", lin.J, dxi)
        return ddelta, _back_substitute(self.st, lin, red[0], ddelta)

    def step_statistics(self, ev: _Evaluation, lin: _Linearization, red, dxi, ddelta, dp, lam: float):
        """``(|step|, |x|, predicted decrease, finite)``; the decrease is that of the damped
        quadratic model (cost = 2 x scipy's, gradient 2 g)."""
        step = np.sqrt(np.sum(dxi * dxi) + np.sum(dp * dp))
        size = np.sqrt(np.sum(ev.xi * ev.xi) + np.sum(ev.p * ev.p))
        g_xi = np.einsum("nji,nj->ni", lin.J, lin.gx) + np.einsum("nij,nj->ni", self.prior_info, ev.xi)
        pred = -(np.sum(g_xi * dxi) + np.sum(lin.gp * dp)) + lam * (
            np.sum(lin.Dx * ddelta * ddelta) + np.sum(red[2] * dp * dp)
        )
        return step, size, pred, bool(np.all(np.isfinite(dxi)) and np.all(np.isfinite(dp)))

    def landmark_cov(self, lin: _Linearization, red, cov_d: np.ndarray) -> np.ndarray:
        Hpp_inv, Y = red[0], red[1]
        return Hpp_inv + np.swapaxes(Y, 1, 2) @ cov_d @ Y
