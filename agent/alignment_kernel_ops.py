"""The compiled steps of the joint solve as the solver loop sees them: :class:`KernelOps`.

The back-substitution, step statistics and landmark-marginal kernels, and the adapter that
calls :mod:`agent.alignment_kernel` with the arrays of one problem (the compiled twin of
:class:`agent.alignment_numpy.NumpyOps`).
"""

from __future__ import annotations

import math

import numpy as np

from agent.alignment_jit import jit
from agent.alignment_kernel import LOSS_CODES, _evaluate, _exp_and_jacobian, _linearize, _reduce


@jit()
def _step_statistics(J, dxi, ddelta, dp, xi, p, gx, gp, prior_info, Dx, Dp, lam):
    """``|step|``, ``|x|``, the decrease predicted by the damped model and whether the step is
    finite, in one loop (the numpy path's expressions in :func:`agent.alignment_solver.solve_alignment`)."""
    step2, size2, lin_term, damp, finite = 0.0, 0.0, 0.0, 0.0, True
    for n in range(J.shape[0]):
        for i in range(6):
            g = 0.0  # gradient in xi: J^T gx + Lp xi
            for q in range(6):
                g += J[n, q, i] * gx[n, q]
            for q in range(6):
                g += prior_info[n, i, q] * xi[n, q]
            step2 += dxi[n, i] * dxi[n, i]
            size2 += xi[n, i] * xi[n, i]
            lin_term += g * dxi[n, i]
            damp += Dx[n, i] * ddelta[n, i] * ddelta[n, i]
            finite = finite and np.isfinite(dxi[n, i])
    for k in range(dp.shape[0]):
        for i in range(3):
            step2 += dp[k, i] * dp[k, i]
            size2 += p[k, i] * p[k, i]
            lin_term += gp[k, i] * dp[k, i]
            damp += Dp[k, i] * dp[k, i] * dp[k, i]
            finite = finite and np.isfinite(dp[k, i])
    return math.sqrt(step2), math.sqrt(size2), -lin_term + lam * damp, finite


@jit()
def _back_substitute(Hinv, gp, W_W, p, agent, starts, J, dxi, ddelta, dp):
    """Pose increments ``ddelta = J dxi`` and landmark steps ``dp_k = -Hinv_k (gp_k - sum_o W_o G ddelta_a)``
    (``Hxp_o^T = -W_o G``; ``G ddelta = d_rho - p x d_phi``)."""
    for n in range(J.shape[0]):
        for i in range(6):
            acc = 0.0
            for q in range(6):
                acc += J[n, i, q] * dxi[n, q]
            ddelta[n, i] = acc
    rhs = np.empty(3)
    for k in range(Hinv.shape[0]):
        x, y, z = p[k, 0], p[k, 1], p[k, 2]
        for j in range(3):
            rhs[j] = gp[k, j]
        for o in range(starts[k], starts[k + 1]):
            a = agent[o]
            g0 = ddelta[a, 0] - (y * ddelta[a, 5] - z * ddelta[a, 4])
            g1 = ddelta[a, 1] - (z * ddelta[a, 3] - x * ddelta[a, 5])
            g2 = ddelta[a, 2] - (x * ddelta[a, 4] - y * ddelta[a, 3])
            for j in range(3):
                rhs[j] -= W_W[o, j, 0] * g0 + W_W[o, j, 1] * g1 + W_W[o, j, 2] * g2
        for i in range(3):
            dp[k, i] = -(Hinv[k, i, 0] * rhs[0] + Hinv[k, i, 1] * rhs[1] + Hinv[k, i, 2] * rhs[2])


@jit()
def _landmark_covariances(Hinv, V, p, agent, starts, cov_d, out):
    """``out_k = Hinv_k + sum_{o1, o2} V_o1^T G C_12 G^T V_o2`` with ``C_12 = cov_d[a1, a2]``: the
    landmark marginals (``Y_o = Hxp_o Hinv = -G^T V_o``)."""
    CG = np.empty((6, 3))
    M3 = np.empty((3, 3))
    T = np.empty((3, 3))
    for k in range(Hinv.shape[0]):
        x, y, z = p[k, 0], p[k, 1], p[k, 2]
        for i in range(3):
            for j in range(3):
                out[k, i, j] = Hinv[k, i, j]
        for o1 in range(starts[k], starts[k + 1]):
            c1 = 6 * agent[o1]
            for o2 in range(starts[k], starts[k + 1]):
                c2 = 6 * agent[o2]
                for i in range(6):  # CG = C_12 G^T; G^T columns: rows of G = [I, -S(p)]
                    c = cov_d[c1 + i, c2:c2 + 6]
                    CG[i, 0] = c[0] + z * c[4] - y * c[5]
                    CG[i, 1] = c[1] - z * c[3] + x * c[5]
                    CG[i, 2] = c[2] + y * c[3] - x * c[4]
                for j in range(3):  # M3 = G CG
                    M3[0, j] = CG[0, j] + z * CG[4, j] - y * CG[5, j]
                    M3[1, j] = CG[1, j] - z * CG[3, j] + x * CG[5, j]
                    M3[2, j] = CG[2, j] + y * CG[3, j] - x * CG[4, j]
                for i in range(3):  # T = M3 V_o2
                    for j in range(3):
                        T[i, j] = M3[i, 0] * V[o2, 0, j] + M3[i, 1] * V[o2, 1, j] + M3[i, 2] * V[o2, 2, j]
                for i in range(3):  # out += V_o1^T T
                    for j in range(3):
                        out[k, i, j] += V[o1, 0, i] * T[0, j] + V[o1, 1, i] * T[1, j] + V[o1, 2, i] * T[2, j]


class _KernelEvaluation:
    """Residuals and cost at one point (the kernel twin of ``alignment_solver._Evaluation``)."""

    __slots__ = ("Lr", "R", "cost", "p", "r", "s", "t", "w", "xi")


class _KernelLinearization:
    __slots__ = ("Dx", "Hpp", "J", "W", "eps", "gp", "gx", "p", "xi")


class KernelOps:
    """The solver's steps for one problem, each one kernel call (see the module docstring).

    Observations are sorted by landmark once (``order``); ``starts (K + 1,)`` delimit each
    landmark's observations.
    """

    def __init__(self, prob, loss: str, loss_scale: float):
        landmark = np.asarray(prob.obs_landmark, dtype=np.int64)
        self.order = np.argsort(landmark, kind="stable")
        self.agent = np.ascontiguousarray(np.asarray(prob.obs_agent, dtype=np.int64)[self.order])
        self.landmark = np.ascontiguousarray(landmark[self.order])
        self.z = np.ascontiguousarray(np.asarray(prob.obs_p_B, dtype=float)[self.order])
        self.info = np.ascontiguousarray(np.asarray(prob.obs_info, dtype=float)[self.order])
        self.N, self.K, self.M = prob.n_agents, int(prob.n_landmarks), int(self.agent.shape[0])
        counts = np.bincount(self.landmark, minlength=self.K)
        if self.K and counts.min() == 0:
            raise ValueError("obs_landmark: every landmark needs at least one observation")
        self.starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        T0 = np.asarray(prob.T_W_B, dtype=float)
        self.prior_R, self.prior_t = np.ascontiguousarray(T0[:, :3, :3]), np.ascontiguousarray(T0[:, :3, 3])
        self.prior_info = np.ascontiguousarray(np.asarray(prob.prior_info, dtype=float))
        self.loss, self.loss_scale = LOSS_CODES[loss], float(loss_scale)
        self._J_unused = np.empty((self.N, 6, 6))

    def evaluate(self, xi: np.ndarray, p: np.ndarray) -> _KernelEvaluation:
        ev = _KernelEvaluation()
        ev.xi, ev.p = xi, np.ascontiguousarray(p)
        ev.R, ev.t = np.empty((self.N, 3, 3)), np.empty((self.N, 3))
        _exp_and_jacobian(np.ascontiguousarray(xi), self.prior_R, self.prior_t, ev.R, ev.t, self._J_unused, False)
        M = self.M
        ev.r, ev.Lr, ev.s, ev.w = np.empty((M, 3)), np.empty((M, 3)), np.empty(M), np.empty(M)
        ev.cost = float(_evaluate(ev.R, ev.t, self.agent, self.landmark, self.z, self.info, ev.p,
                                  np.ascontiguousarray(xi), self.prior_info, self.loss, self.loss_scale,
                                  ev.r, ev.Lr, ev.s, ev.w))
        return ev

    def linearize(self, ev: _KernelEvaluation) -> _KernelLinearization:
        N, K, M = self.N, self.K, self.M
        lin = _KernelLinearization()
        lin.xi, lin.p = ev.xi, ev.p
        lin.J = np.empty((N, 6, 6))
        R, t = np.empty((N, 3, 3)), np.empty((N, 3))
        _exp_and_jacobian(np.ascontiguousarray(ev.xi), self.prior_R, self.prior_t, R, t, lin.J, True)
        lin.Dx, lin.gx = np.empty((N, 6)), np.empty((N, 6))
        lin.Hpp, lin.gp, lin.W = np.empty((K, 3, 3)), np.empty((K, 3)), np.empty((M, 3, 3))
        lin.eps = np.empty((M, 3))
        _linearize(ev.R, self.agent, self.landmark, ev.p, self.info, ev.w, ev.Lr, lin.Dx, lin.gx, lin.Hpp, lin.gp,
                   lin.W, lin.eps)
        np.maximum(lin.Dx, 1e-12, out=lin.Dx)
        return lin

    def reduce(self, lin: _KernelLinearization, lam: float):
        """``S, b`` of the damped reduced system and what back-substitution needs."""
        N, K = self.N, self.K
        S, b = np.empty((6 * N, 6 * N)), np.empty(6 * N)
        Dp, Hinv, V = np.empty((K, 3)), np.empty((K, 3, 3)), np.empty((self.M, 3, 3))
        ok = _reduce(lin.W, lin.eps, lin.p, lin.gp, lin.Hpp, self.agent, self.starts, lin.J, self.prior_info,
                     np.ascontiguousarray(lin.xi), float(lam), lin.Dx, Dp, S, b, Hinv, V)
        if not ok:
            raise np.linalg.LinAlgError("landmark block is singular")
        return S, b, (Hinv, V, Dp)

    def back_substitute(self, lin: _KernelLinearization, red, dxi: np.ndarray):
        """Pose increments ``ddelta = J dxi`` and the landmark steps."""
        ddelta, dp = np.empty((self.N, 6)), np.empty((self.K, 3))
        _back_substitute(red[0], lin.gp, lin.W, lin.p, self.agent, self.starts, lin.J, np.ascontiguousarray(dxi),
                         ddelta, dp)
        return ddelta, dp

    def step_statistics(self, ev: _KernelEvaluation, lin: _KernelLinearization, red, dxi, ddelta, dp, lam: float):
        """``(|step|, |x|, predicted decrease, finite)``."""
        return _step_statistics(lin.J, np.ascontiguousarray(dxi), ddelta, dp, np.ascontiguousarray(ev.xi), ev.p,
                                lin.gx, lin.gp, self.prior_info, lin.Dx, red[2], float(lam))

    def landmark_cov(self, lin: _KernelLinearization, red, cov_d: np.ndarray) -> np.ndarray:
        out = np.empty((self.K, 3, 3))
        _landmark_covariances(red[0], red[1], lin.p, self.agent, self.starts, np.ascontiguousarray(cov_d), out)
        return out


def warm_up_solver() -> None:
    """Compile (or load) the solver kernels on a one-landmark problem."""
    from types import SimpleNamespace

    prob = SimpleNamespace(
        obs_agent=np.array([0, 1]), obs_landmark=np.array([0, 0]), obs_p_B=np.ones((2, 3)),
        obs_info=np.broadcast_to(np.eye(3), (2, 3, 3)).copy(), n_agents=2, n_landmarks=1,
        T_W_B=np.broadcast_to(np.eye(4), (2, 4, 4)).copy(), prior_info=np.broadcast_to(np.eye(6), (2, 6, 6)).copy())
    for loss in LOSS_CODES:
        ops = KernelOps(prob, loss, 1.0)
        lin = ops.linearize(ops.evaluate(np.full((2, 6), 0.2), np.zeros((1, 3))))
        _, _, red = ops.reduce(lin, 0.1)
        ddelta, dp = ops.back_substitute(lin, red, np.zeros((2, 6)))
        ops.step_statistics(ops.evaluate(np.zeros((2, 6)), np.zeros((1, 3))), lin, red, np.zeros((2, 6)), ddelta, dp,
                            0.1)
        ops.landmark_cov(lin, red, np.eye(12))
