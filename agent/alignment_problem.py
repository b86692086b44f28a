"""Types of the joint alignment solve: the problem, its settings, its result and their enums.

See :mod:`agent.alignment_solver` for the model and the iteration.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from protocol.config import require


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
