"""The joint solve: Jacobians, the reduced system, closed forms and an independent scipy solve."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import least_squares

from agent.alignment_numpy import _Evaluation, _Linearization, _reduced_system, _Structure
from agent.alignment_solver import (
    AlignmentProblem,
    RobustLoss,
    SolverConfig,
    SolverStatus,
    robust_rho_and_weight,
    solve_alignment,
)
from agent.geometry import invert_transform, se3_exp, se3_log, skew
from agent.se3_jacobian import _coefficients, _coefficients_small, se3_exp_and_left_jacobian
from launch_scripts.alignment_scenes import make_scene, scipy_solve

PLAIN = SolverConfig(loss=RobustLoss.NONE)


@pytest.mark.parametrize("scale", [1.0, 0.05, 1e-3, 1e-7, 0.0])
def test_exp_and_left_jacobian_match_geometry_and_finite_differences(scale):
    xi = np.array([0.3, -0.2, 0.5, 0.4, -0.7, 0.2]) * np.array([1, 1, 1, scale, scale, scale])
    R, t, J = se3_exp_and_left_jacobian(xi)
    T = se3_exp(xi)
    # geometry's (1 - cos t) / t^2 loses ~1e-10 relative near t = 1e-3 (ours uses the series there).
    assert np.abs(R - T[:3, :3]).max() < 1e-15 and np.abs(t - T[:3, 3]).max() < 2e-13
    # exp(xi + d) exp(xi)^-1 = exp(J d): central differences, with scipy's expm / logm as an
    # independent reference for the exponential and its inverse.
    def hat(x):
        X = np.zeros((4, 4))
        X[:3, :3], X[:3, 3] = skew(x[3:]), x[:3]
        return X

    def vee(X):
        return np.array([X[0, 3], X[1, 3], X[2, 3], X[2, 1], X[0, 2], X[1, 0]])

    Einv = np.linalg.inv(scipy.linalg.expm(hat(xi)))
    num = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-5
        plus = vee(np.real(scipy.linalg.logm(scipy.linalg.expm(hat(xi + d)) @ Einv)))
        minus = vee(np.real(scipy.linalg.logm(scipy.linalg.expm(hat(xi - d)) @ Einv)))
        num[:, k] = (plus - minus) / 2e-5
    assert np.abs(num - J).max() < 1e-9


def test_scalar_and_vector_coefficients_agree():
    theta = np.array([0.0, 1e-8, 1e-3, 0.0999, 0.1, 0.1001, 0.7, 2.0, 3.1])
    for a, b in zip(_coefficients(theta), _coefficients_small(theta), strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=0)


@pytest.mark.parametrize("loss", list(RobustLoss))
def test_robust_weight_is_the_derivative_of_the_loss(loss):
    s = np.array([0.0, 0.3, 2.0, 8.9, 9.1, 50.0, 400.0])
    rho, w = robust_rho_and_weight(s, loss, 3.0)
    h = 1e-6
    num = (robust_rho_and_weight(s + h, loss, 3.0)[0] - robust_rho_and_weight(np.maximum(s - h, 0), loss, 3.0)[0])
    num /= (s + h) - np.maximum(s - h, 0)
    assert np.allclose(w, num, atol=1e-6)
    assert rho[0] == 0.0 and np.all(np.diff(rho) > 0)


def _dense_reference(prob: AlignmentProblem, xi: np.ndarray, p: np.ndarray):
    """Plain-loop Gauss-Newton system in xi coordinates (independent of the vectorised code)."""
    N, K = prob.n_agents, prob.n_landmarks
    n = 6 * N + 3 * K
    H = np.zeros((n, n))
    g = np.zeros(n)
    T = [se3_exp(xi[i]) @ prob.T_W_B[i] for i in range(N)]
    Jl = [se3_exp_and_left_jacobian(xi[i])[2] for i in range(N)]
    for i in range(N):
        H[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] += prob.prior_info[i]
        g[6 * i : 6 * i + 6] += prob.prior_info[i] @ xi[i]
    for o in range(len(prob.obs_agent)):
        i, k = int(prob.obs_agent[o]), int(prob.obs_landmark[o])
        R, t = T[i][:3, :3], T[i][:3, 3]
        r = R.T @ (p[k] - t) - prob.obs_p_B[o]
        A = -R.T @ np.hstack([np.eye(3), -skew(p[k])]) @ Jl[i]
        B = R.T
        Jrow = np.zeros((3, n))
        Jrow[:, 6 * i : 6 * i + 6] = A
        Jrow[:, 6 * N + 3 * k : 6 * N + 3 * k + 3] = B
        H += Jrow.T @ prob.obs_info[o] @ Jrow
        g += Jrow.T @ prob.obs_info[o] @ r
    return H, g


def test_reduced_system_equals_plain_loop_schur_complement(rng):
    scene = make_scene(rng, 3, n_shared=12, n_private=2, drift_m=0.3, drift_yaw_rad=0.1)
    prob = scene.problem
    st = _Structure(prob)
    xi = rng.normal(0, 0.05, (3, 6))
    p = rng.normal(0, 3, (prob.n_landmarks, 3))
    lin = _Linearization(st, _Evaluation(st, PLAIN, xi, p))
    S, b, Hpp_inv, _, _ = _reduced_system(st, lin, 0.0)
    H, g = _dense_reference(prob, xi, p)
    n = 18
    S_ref = H[:n, :n] - H[:n, n:] @ np.linalg.solve(H[n:, n:], H[n:, :n])
    b_ref = g[:n] - H[:n, n:] @ np.linalg.solve(H[n:, n:], g[n:])
    assert np.allclose(S, S_ref, rtol=1e-10, atol=1e-8 * np.abs(S_ref).max())
    assert np.allclose(b, b_ref, rtol=1e-10, atol=1e-8 * np.abs(b_ref).max())
    blocks = np.stack([np.linalg.inv(H[n + 3 * k : n + 3 * k + 3, n + 3 * k : n + 3 * k + 3])
                       for k in range(prob.n_landmarks)])
    assert np.allclose(Hpp_inv, blocks, rtol=1e-10)


def _translation_scene(rng, n_agents, drift_t, prior_sigma_m):
    return make_scene(rng, n_agents, n_shared=200, n_private=0, noise_m=0.0, cov_sigma_m=1e-4,
                      drift_m=np.asarray(drift_t), drift_yaw_rad=np.zeros(n_agents),
                      prior_sigma_m=prior_sigma_m, prior_sigma_rad=1.0)


@pytest.mark.parametrize("n_agents, sigmas", [(2, [1.0, 1.0]), (2, [1.0, 2.0]), (4, [1.0, 1.0, 1.0, 1.0]),
                                              (4, [1.0, 0.5, 2.0, 1.5])])
def test_noise_free_translation_drift_splits_as_the_weighted_closed_form(rng, n_agents, sigmas):
    # With exact matches the measurements fix all relative poses; only the common offset g of
    # the consensus frame is left to the priors. For isotropic translation priors lambda_i I
    # and pure translation drifts d_i (T~_i = T_i + d_i), the corrections are xi_i = [g - d_i, 0]
    # with g minimising sum_i lambda_i |g - d_i|^2: g = sum lambda_i d_i / sum lambda_i. (No
    # rotation enters: the gradient of the prior cost w.r.t. a common rotation at phi = 0 is
    # (sum lambda_i d_i) x g = 0.)
    drift = rng.normal(0, 0.3, (n_agents, 3))
    scene = _translation_scene(rng, n_agents, drift, np.array(sigmas))
    res = solve_alignment(scene.problem, PLAIN)
    assert res.status is SolverStatus.CONVERGED
    lam = 1.0 / np.array(sigmas) ** 2
    g = (lam[:, None] * drift).sum(axis=0) / lam.sum()
    expected = np.concatenate([g - drift, np.zeros((n_agents, 3))], axis=1)
    assert np.abs(res.xi - expected).max() < 1e-7
    for i in range(n_agents):
        for j in range(i + 1, n_agents):
            rel = invert_transform(res.T_W_B[i]) @ res.T_W_B[j]
            rel_true = invert_transform(scene.T_true[i]) @ scene.T_true[j]
            assert np.abs(rel - rel_true).max() < 1e-9


@pytest.mark.parametrize("n_agents", [2, 4])
def test_noise_free_translation_and_yaw_drift_recovers_relative_poses(rng, n_agents):
    drift_t = rng.normal(0, 0.3, (n_agents, 3))
    drift_yaw = rng.uniform(-0.1, 0.1, n_agents)
    scene = make_scene(rng, n_agents, n_shared=150, n_private=0, noise_m=0.0, cov_sigma_m=1e-4,
                       drift_m=drift_t, drift_yaw_rad=drift_yaw, prior_sigma_m=1.0, prior_sigma_rad=0.5)
    res = solve_alignment(scene.problem, PLAIN)
    assert res.status is SolverStatus.CONVERGED
    # One common gauge G = T_i T_true_i^-1 for every agent, i.e. exact relative poses.
    G = res.T_W_B @ invert_transform(scene.T_true)
    assert np.abs(G - G[0]).max() < 1e-9
    # G is the prior-weighted optimum over all common transforms (an independent 6-dof solve).
    D = scene.T_est @ invert_transform(scene.T_true)  # T~_i = D_i T_i
    Lp = np.linalg.cholesky(scene.problem.prior_info)

    def prior_residual(g):
        Gm = se3_exp(g)
        return np.concatenate([Lp[i].T @ se3_log(Gm @ invert_transform(D[i])) for i in range(n_agents)])

    g_ref = least_squares(prior_residual, np.zeros(6), xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    # The consensus offset is fixed by the priors alone, 1e8 x weaker here than the features:
    # rounding in the Schur complement limits it to ~1e-7 (the relative poses above are exact).
    assert np.abs(se3_log(G[0]) - g_ref).max() < 1e-6


@pytest.mark.parametrize("n_agents, layout", [(2, "all"), (4, "ring"), (3, "all")])
def test_solution_equals_independent_scipy_least_squares(rng, n_agents, layout):
    scene = make_scene(rng, n_agents, layout=layout, n_shared=40, n_private=0, noise_m=0.01,
                       drift_m=0.3, drift_yaw_rad=0.05)
    res = solve_alignment(scene.problem, PLAIN)
    xi_ref, p_ref, info = scipy_solve(scene.problem)
    assert res.converged and info["status"] > 0
    assert np.abs(res.xi[:, :3] - xi_ref[:, :3]).max() < 1e-6  # m
    assert np.abs(res.xi[:, 3:] - xi_ref[:, 3:]).max() < 1e-6  # rad
    assert np.abs(res.landmarks_W - p_ref).max() < 1e-6
    assert res.final_cost == pytest.approx(2 * info["cost"], rel=1e-9)


def test_marginal_covariances_are_blocks_of_the_inverse_hessian(rng):
    scene = make_scene(rng, 3, n_shared=15, n_private=0, drift_m=0.1, drift_yaw_rad=0.02)
    res = solve_alignment(scene.problem, PLAIN)
    H, _ = _dense_reference(scene.problem, res.xi, res.landmarks_W)
    C = np.linalg.inv(H)
    for i in range(3):
        assert np.allclose(res.xi_cov[i], C[6 * i : 6 * i + 6, 6 * i : 6 * i + 6], rtol=1e-7, atol=1e-14)
        J = se3_exp_and_left_jacobian(res.xi[i])[2]
        # J here is at the final xi, the solver's at the last linearisation (within the step tolerance).
        assert np.allclose(res.pose_cov[i], J @ res.xi_cov[i] @ J.T, rtol=0, atol=1e-8 * np.abs(res.pose_cov[i]).max())
    for k in range(scene.problem.n_landmarks):
        b = 18 + 3 * k
        assert np.allclose(res.landmark_cov[k], C[b : b + 3, b : b + 3], rtol=1e-7, atol=1e-14)


@pytest.mark.parametrize("loss", [RobustLoss.HUBER, RobustLoss.CAUCHY])
def test_robust_solution_is_a_stationary_point_and_resists_outliers(rng, loss):
    # Three observers per landmark, so a corrupted observation is a clear minority (with two, a
    # 0.5 m disagreement cannot be attributed and a redescending loss may settle either way).
    scene = make_scene(rng, 3, n_shared=60, n_private=0, noise_m=0.01, drift_m=0.2, drift_yaw_rad=0.02)
    prob = scene.problem
    z = prob.obs_p_B.copy()
    bad = rng.choice(len(z), 6, replace=False)
    kick = rng.normal(size=(6, 3))
    z[bad] += 0.5 * kick / np.linalg.norm(kick, axis=1, keepdims=True)  # gross outliers RANSAC would have missed
    prob = AlignmentProblem(prob.T_W_B, prob.prior_info, prob.obs_agent, prob.obs_landmark, z, prob.obs_info,
                            prob.n_landmarks)
    cfg = SolverConfig(loss=loss, loss_scale=3.0)
    res = solve_alignment(prob, cfg)
    assert res.converged
    assert np.all(res.weights[bad] < 0.5)
    # The gradient of the robust cost vanishes at the solution (central differences).
    st = _Structure(prob)
    base = _Evaluation(st, cfg, res.xi, res.landmarks_W).cost
    for i, c in [(0, 0), (1, 2), (1, 5)]:
        h = 1e-6
        xp, xm = res.xi.copy(), res.xi.copy()
        xp[i, c] += h
        xm[i, c] -= h
        grad = (_Evaluation(st, cfg, xp, res.landmarks_W).cost - _Evaluation(st, cfg, xm, res.landmarks_W).cost) / 2e-6
        assert abs(grad) < 1e-3 * max(1.0, base)
    robust_rel = invert_transform(res.T_W_B[0]) @ res.T_W_B[1]
    plain = solve_alignment(prob, PLAIN)
    plain_rel = invert_transform(plain.T_W_B[0]) @ plain.T_W_B[1]
    true_rel = invert_transform(scene.T_true[0]) @ scene.T_true[1]
    assert np.linalg.norm(robust_rel[:3, 3] - true_rel[:3, 3]) < np.linalg.norm(plain_rel[:3, 3] - true_rel[:3, 3])


def test_iteration_cap_and_failure_are_reported(rng):
    scene = make_scene(rng, 2, n_shared=30, n_private=0, drift_m=0.5, drift_yaw_rad=0.1)
    capped = solve_alignment(scene.problem, SolverConfig(loss=RobustLoss.NONE, max_iterations=1))
    assert capped.status is SolverStatus.MAX_ITERATIONS and capped.iterations == 1
    assert capped.final_cost < capped.initial_cost
    prob = scene.problem
    singular = AlignmentProblem(prob.T_W_B, prob.prior_info, prob.obs_agent, prob.obs_landmark, prob.obs_p_B,
                                np.zeros_like(prob.obs_info), prob.n_landmarks)
    failed = solve_alignment(singular, PLAIN)
    assert failed.status is SolverStatus.NUMERICAL_FAILURE and not failed.converged
    assert np.all(failed.xi == 0)
