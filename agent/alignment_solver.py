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
eliminated by the Schur complement, so one iteration solves a 6N x 6N system; all
accumulation is vectorised over observations (``np.add.reduceat`` over landmark-sorted
observations, ``np.bincount`` into agent blocks). Marginal covariances come from the
inverse of the undamped reduced system at the solution.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from agent.alignment_jit import Backend, use_kernels
from agent.alignment_kernel import KernelOps
from agent.geometry import skew
from agent.se3_jacobian import se3_exp_and_left_jacobian
from protocol.config import require

_NEGLIGIBLE_LAMBDA = 1e-9  # below this, damping is dropped (back to pure Gauss-Newton)
_MEASURABLE = 1e-12  # relative cost change below which accept/reject is decided by the model


class RobustLoss(enum.Enum):
    """Loss on the squared whitened norm ``s`` of a measurement residual (scale ``c``)."""

    NONE = "none"  # rho(s) = s
    HUBER = "huber"  # s for sqrt(s) <= c, else 2 c sqrt(s) - c^2
    CAUCHY = "cauchy"  # c^2 log(1 + s / c^2)


class SolverStatus(enum.Enum):
    """Why the iteration stopped."""

    CONVERGED = "converged"  # step norm below the tolerance
    MAX_ITERATIONS = "max_iterations"  # iteration cap reached (the result is still the best so far)
    STALLED = "stalled"  # lambda grew past its cap without an improving step
    NUMERICAL_FAILURE = "numerical_failure"  # singular or non-finite system: nothing solved


@dataclass(frozen=True)
class SolverConfig:
    """Gauss-Newton / Levenberg-Marquardt settings.

    ``loss`` and ``loss_scale`` (in standard deviations of the whitened 3-vector residual):
    the robust loss, quadratic up to ``loss_scale``. ``max_iterations``: cap on linear solves.
    ``step_tolerance``: stop when ``|step| <= tol (|x| + tol)`` over all variables (metres,
    radians). ``cost_tolerance``: also stop when an accepted step lowered the cost by less than
    this fraction of it (0: off). It matters for robust losses: with residuals in Huber's
    linear zone the reweighted Gauss-Newton iteration converges linearly (about 16x in cost
    per step here), and the last iterations before the step tolerance move the solution by
    micrometres. Damping is relative to the diagonal: ``initial_lambda`` (0: start with pure
    Gauss-Newton steps), ``restart_lambda`` (the damping after the first rejected step),
    ``max_lambda`` (give up). Pure GN first matters here: the consensus frame's own motion is
    constrained only by the priors, ~1e-6 of the diagonal, so even slight Marquardt damping
    stalls it.
    """

    loss: RobustLoss = RobustLoss.HUBER
    loss_scale: float = 3.0
    max_iterations: int = 30
    step_tolerance: float = 1e-9
    cost_tolerance: float = 1e-10
    initial_lambda: float = 0.0
    restart_lambda: float = 1e-4
    max_lambda: float = 1e10

    def __post_init__(self) -> None:
        require(self.loss_scale > 0.0, "loss_scale", "must be positive")
        require(self.max_iterations >= 1, "max_iterations", "must be at least 1")
        require(self.step_tolerance > 0.0, "step_tolerance", "must be positive")
        require(0.0 <= self.cost_tolerance < 1.0, "cost_tolerance", "must be within [0, 1)")
        require(self.initial_lambda >= 0.0, "initial_lambda", "must be non-negative")
        require(self.restart_lambda > 0.0, "restart_lambda", "must be positive")
        require(self.max_lambda > self.initial_lambda, "max_lambda", "must exceed initial_lambda")


@dataclass(frozen=True)
class AlignmentProblem:
    """One solve. N agents, K landmarks, M observations (each of one landmark by one agent).

    ``T_W_B (N, 4, 4)``: prior pose estimates. ``prior_info (N, 6, 6)``: inverse prior
    covariances over ``[rho (m), phi (rad)]``. ``obs_agent, obs_landmark (M,)``: indices;
    one agent observes a landmark at most once. ``obs_p_B (M, 3)`` (m): measured position in
    the observer's body frame. ``obs_info (M, 3, 3)`` (1/m^2): inverse covariance of that.
    """

    T_W_B: np.ndarray
    prior_info: np.ndarray
    obs_agent: np.ndarray
    obs_landmark: np.ndarray
    obs_p_B: np.ndarray
    obs_info: np.ndarray
    n_landmarks: int

    @property
    def n_agents(self) -> int:
        return int(self.T_W_B.shape[0])


@dataclass(frozen=True)
class SolverResult:
    """Solution and diagnostics. Shapes as in :class:`AlignmentProblem`.

    ``xi (N, 6)``: corrections; ``T_W_B``: corrected poses; ``landmarks_W (K, 3)``.
    ``xi_cov (N, 6, 6)``: marginal covariance of each ``xi``; ``pose_cov (N, 6, 6)``: the same
    as a left perturbation of the corrected pose (``J xi_cov J^T``); ``xi_cov_joint (6N, 6N)``;
    ``landmark_cov (K, 3, 3)``. ``chi2 (M,)``: squared whitened residual norms at the
    solution, ``weights (M,)`` the robust weights. Costs as in the module docstring.
    """

    xi: np.ndarray
    T_W_B: np.ndarray
    landmarks_W: np.ndarray
    xi_cov: np.ndarray
    pose_cov: np.ndarray
    xi_cov_joint: np.ndarray
    landmark_cov: np.ndarray
    residuals_B: np.ndarray
    chi2: np.ndarray
    weights: np.ndarray
    iterations: int
    initial_cost: float
    final_cost: float
    status: SolverStatus

    @property
    def converged(self) -> bool:
        return self.status is SolverStatus.CONVERGED


# --- the solver ----------------------------------------------------------------------------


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


def _sym3_inverse(H: np.ndarray) -> np.ndarray:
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
        self.prior_block = _block_diag(self.prior_info)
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


def _block_diag(blocks: np.ndarray) -> np.ndarray:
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
        self.Jb = _block_diag(self.J)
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
    Hpp_inv = _sym3_inverse(Hpp)
    Y = lin.Z @ Hpp_inv  # (K, 6N, 3)
    Yr = np.ascontiguousarray(Y.transpose(1, 0, 2)).reshape(6 * N, 3 * st.K)
    Sd = _block_diag(Hxx) - Yr @ lin.Zr.T
    bd = lin.gx.reshape(-1) - Yr @ lin.gp.reshape(-1)
    S = lin.Jb.T @ Sd @ lin.Jb + st.prior_block
    b = lin.Jb.T @ bd + (st.prior_block @ lin.xi.reshape(-1))
    return S, b, Hpp_inv, Y, Dp


def _back_substitute(st: _Structure, lin: _Linearization, Hpp_inv: np.ndarray, ddelta: np.ndarray) -> np.ndarray:
    """Landmark steps ``dp = -Hpp^-1 (gp + Z^T ddelta)`` for pose increments ``ddelta (N, 6)``."""
    rhs = lin.gp + (ddelta.reshape(-1) @ lin.Zr).reshape(st.K, 3)
    return -np.einsum("kij,kj->ki", Hpp_inv, rhs)


def initial_landmarks(prob: AlignmentProblem) -> np.ndarray:
    """Each landmark at the mean of its observations mapped through the prior poses. ``(K, 3)``."""
    T = np.asarray(prob.T_W_B, dtype=float)[prob.obs_agent]
    pw = np.einsum("mij,mj->mi", T[:, :3, :3], prob.obs_p_B) + T[:, :3, 3]
    out = np.zeros((int(prob.n_landmarks), 3))
    np.add.at(out, prob.obs_landmark, pw)
    counts = np.bincount(prob.obs_landmark, minlength=int(prob.n_landmarks))
    return out / np.maximum(counts, 1)[:, None]


class _NumpyOps:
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


def make_ops(prob: AlignmentProblem, config: SolverConfig, backend: Backend = Backend.COMPILED):
    """The solver steps for ``prob``: compiled kernels or the numpy reference."""
    if use_kernels(backend):
        return KernelOps(prob, config.loss.value, config.loss_scale)
    return _NumpyOps(prob, config)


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
    Jb = _block_diag(np.asarray(lin.J))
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
