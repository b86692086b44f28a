"""The joint alignment solve (paper eq. 4-8): pose corrections and shared landmarks.

Variables: one twist ``xi_i = [rho, phi]`` per agent (the correction, applied on the left:
``T_W_B_i = exp(xi_i) @ T~_W_B_i``) and one position ``p_k`` in W per landmark. Cost::

    sum_i xi_i^T Lp_i xi_i  +  sum_obs rho( r^T Lm r ),   r = R_i^T (p_k - t_i) - p~_B   (in B_i)

with ``Lp_i = Sigma_p,i^-1`` and ``Lm = Sigma_m^-1`` (the per-feature covariance in the body
frame, so its weight does not change with the pose), ``rho`` the identity or a robust loss on
the squared whitened norm of each 3-vector residual. (This is twice scipy's ``cost``.)

Jacobians, at the current estimate (``J`` is the SE(3) left Jacobian of ``xi_i``, because the
variable is the twist itself and the prior residual ``r_p = xi_i`` is then exactly linear)::

    dr/dxi_i = -R_i^T [I, -S(p_k)] J(xi_i)          dr/dp_k = R_i^T

Gauss-Newton with Levenberg-Marquardt damping (Marquardt's diagonal scaling, Nielsen's
update of lambda), robust losses by iteratively reweighting. Each landmark's 3x3 block is
eliminated by the Schur complement, so one iteration solves a 6N x 6N system. Marginal
covariances come from the inverse of the undamped reduced system at the solution.

One loop (:func:`solve_alignment`) drives either implementation of the steps: the compiled
kernels (:mod:`agent.alignment_kernel`, default) or the numpy reference
(:mod:`agent.alignment_numpy`); the types live in :mod:`agent.alignment_problem`.
"""

from __future__ import annotations

import numpy as np

from agent.alignment_jit import Backend, use_kernels
from agent.alignment_kernel_ops import KernelOps
from agent.alignment_numpy import NumpyOps, block_diag, robust_rho_and_weight, symmetric3_inverse
from agent.alignment_problem import AlignmentProblem, RobustLoss, SolverConfig, SolverResult, SolverStatus

__all__ = ["AlignmentProblem", "RobustLoss", "SolverConfig", "SolverResult", "SolverStatus", "initial_landmarks",
           "make_ops", "robust_rho_and_weight", "solve_alignment", "symmetric3_inverse"]

_NEGLIGIBLE_LAMBDA = 1e-9  # below this, damping is dropped (back to pure Gauss-Newton)
_MEASURABLE = 1e-12  # relative cost change below which accept/reject is decided by the model


def initial_landmarks(prob: AlignmentProblem) -> np.ndarray:
    """Each landmark at the mean of its observations mapped through the prior poses. ``(K, 3)``."""
    T = np.asarray(prob.T_W_B, dtype=float)[prob.obs_agent]
    pw = np.einsum("mij,mj->mi", T[:, :3, :3], prob.obs_p_B) + T[:, :3, 3]
    out = np.zeros((int(prob.n_landmarks), 3))
    np.add.at(out, prob.obs_landmark, pw)
    counts = np.bincount(prob.obs_landmark, minlength=int(prob.n_landmarks))
    return out / np.maximum(counts, 1)[:, None]


def make_ops(prob: AlignmentProblem, config: SolverConfig, backend: Backend = Backend.COMPILED):
    """The solver steps for ``prob``: compiled kernels or the numpy reference."""
    if use_kernels(backend):
        return KernelOps(prob, config.loss.value, config.loss_scale)
    return NumpyOps(prob, config)


def solve_alignment(
    prob: AlignmentProblem, config: SolverConfig, landmarks0: np.ndarray | None = None, *,
    backend: Backend = Backend.COMPILED,
) -> SolverResult:
    """Solve ``prob`` from ``xi = 0`` and ``landmarks0`` (default :func:`initial_landmarks`).

    ``backend``: the compiled kernels (default) or the numpy reference; one loop drives both.
    """
    ops = make_ops(prob, config, backend)
    N = ops.N
    p0 = initial_landmarks(prob) if landmarks0 is None else np.array(landmarks0, dtype=float)
    ev = ops.evaluate(np.zeros((N, 6)), p0)
    initial_cost = ev.cost
    lam, nu = config.initial_lambda, 2.0
    status = SolverStatus.MAX_ITERATIONS
    iterations = 0
    lin = None
    last = None
    try:
        while iterations < config.max_iterations:
            if lin is None:
                lin = ops.linearize(ev)
            iterations += 1
            S, b, red = ops.reduce(lin, lam)
            last = (lin, S, red) if lam == 0.0 else None
            dxi = np.linalg.solve(S, -b).reshape(N, 6)
            ddelta, dp = ops.back_substitute(lin, red, dxi)
            step, size, pred, finite = ops.step_statistics(ev, lin, red, dxi, ddelta, dp, lam)
            if not finite:
                raise np.linalg.LinAlgError("non-finite step")
            small = step <= config.step_tolerance * (size + config.step_tolerance)
            trial = ops.evaluate(ev.xi + dxi, ev.p + dp)
            actual = ev.cost - trial.cost
            # Below ~1e-12 of the cost, the change is lost in rounding: the ratio cannot judge
            # such a step, and the model (exact Jacobians) can be trusted for it.
            unmeasurable = pred <= _MEASURABLE * max(ev.cost, 1e-300)
            if np.isfinite(trial.cost) and (actual > 0 or unmeasurable or (small and actual >= 0)):
                ratio = actual / pred if pred > 0 and not unmeasurable else 1.0
                ev, lin = trial, None
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
                lam = 0.0 if lam < _NEGLIGIBLE_LAMBDA else lam
                nu = 2.0
                if not small and abs(actual) <= config.cost_tolerance * trial.cost:
                    small, last = True, None  # converged, but the last system is one step away: relinearise
            else:
                lam = max(lam * nu, config.restart_lambda)
                nu *= 2.0
            if small:
                status = SolverStatus.CONVERGED
                break
            if lam > config.max_lambda:
                status = SolverStatus.STALLED
                break
        # After a converged undamped step the last system is the one at the solution to within
        # the step tolerance: reuse it for the covariances instead of linearising once more.
        reuse = last if status is SolverStatus.CONVERGED else None
        return _finish(ops, ev, initial_cost, iterations, status, reuse)
    except np.linalg.LinAlgError:
        return _failure(ops, prob, p0, initial_cost, iterations)


def _finish(ops, ev, initial_cost: float, iterations: int, status: SolverStatus, reuse=None):
    """Marginal covariances from the undamped reduced system at the solution."""
    N = ops.N
    if reuse is None:
        lin = ops.linearize(ev)
        S, _, red = ops.reduce(lin, 0.0)
    else:
        lin, S, red = reuse
    L = np.linalg.cholesky(S)  # raises LinAlgError if S is not positive definite
    Linv = np.linalg.solve(L, np.eye(6 * N))
    cov = Linv.T @ Linv
    cov = 0.5 * (cov + cov.T)
    Jb = block_diag(np.asarray(lin.J))
    cov_d = Jb @ cov @ Jb.T  # over delta: the left perturbation of the corrected pose
    blocks = cov.reshape(N, 6, N, 6).transpose(0, 2, 1, 3)
    blocks_d = cov_d.reshape(N, 6, N, 6).transpose(0, 2, 1, 3)
    xi_cov = blocks[np.arange(N), np.arange(N)].copy()
    pose_cov = blocks_d[np.arange(N), np.arange(N)].copy()
    # Landmark marginals: Hpp^-1 + Y_k^T cov_delta Y_k (the landmark follows the poses through
    # dp = -Hpp^-1 Z^T ddelta).
    lm_cov = ops.landmark_cov(lin, red, cov_d)
    inv_order = np.argsort(ops.order)
    T = np.zeros((N, 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = ev.R, ev.t, 1.0
    return SolverResult(
        xi=ev.xi, T_W_B=T, landmarks_W=ev.p, xi_cov=xi_cov, pose_cov=0.5 * (pose_cov + np.swapaxes(pose_cov, 1, 2)),
        xi_cov_joint=cov, landmark_cov=0.5 * (lm_cov + np.swapaxes(lm_cov, 1, 2)),
        residuals_B=ev.r[inv_order], chi2=ev.s[inv_order], weights=ev.w[inv_order],
        iterations=iterations, initial_cost=initial_cost, final_cost=ev.cost, status=status,
    )


def _failure(ops, prob: AlignmentProblem, p0: np.ndarray, initial_cost: float, iterations: int):
    N, K, M = ops.N, ops.K, ops.M
    nan6 = np.full((N, 6, 6), np.nan)
    return SolverResult(
        xi=np.zeros((N, 6)), T_W_B=np.array(prob.T_W_B, dtype=float), landmarks_W=p0, xi_cov=nan6, pose_cov=nan6.copy(),
        xi_cov_joint=np.full((6 * N, 6 * N), np.nan), landmark_cov=np.full((K, 3, 3), np.nan),
        residuals_B=np.full((M, 3), np.nan), chi2=np.full(M, np.nan), weights=np.ones(M),
        iterations=iterations, initial_cost=initial_cost, final_cost=float("nan"),
        status=SolverStatus.NUMERICAL_FAILURE,
    )
