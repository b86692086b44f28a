"""Compiled kernels == their numpy reference paths: solver steps, RANSAC, tracks, feature checks, union map."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.alignment import align
from agent.alignment_inputs import check_features
from agent.alignment_jit import HAVE_NUMBA, Backend
from agent.alignment_outputs import map_features
from agent.alignment_solver import AlignmentProblem, RobustLoss, SolverConfig, make_ops, solve_alignment
from agent.alignment_types import AgentMapInput, AlignmentConfig, AlignmentStatus
from agent.geometry import make_transform, rot_z
from agent.matching import VerificationConfig, VerificationStatus, verify_rigid
from agent.se3_jacobian import se3_exp_and_left_jacobian
from agent.tracks import PairMatches, build_tracks
from launch_scripts.alignment_scenes import make_scene, make_swarm_scene

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: only the numpy path exists")


def _close(a, b, rel=1e-12):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = max(np.abs(b).max(initial=0.0), 1e-300)
    return a.shape == b.shape and np.abs(a - b).max(initial=0.0) <= rel * scale


def _problems(rng):
    for n, layout in ((2, "all"), (4, "ring"), (3, "all")):
        scene = make_scene(rng, n, layout=layout, n_shared=30, n_private=0, drift_m=0.3, drift_yaw_rad=0.1)
        prob = scene.problem
        # Anisotropic, different information per observation: exercises every term of the blocks.
        A = rng.normal(size=(len(prob.obs_agent), 3, 3))
        info = 1e4 * (A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(3))
        yield AlignmentProblem(prob.T_W_B, prob.prior_info, prob.obs_agent, prob.obs_landmark, prob.obs_p_B, info,
                               prob.n_landmarks)


@pytest.mark.parametrize("loss", list(RobustLoss))
def test_solver_steps_equal_the_numpy_path(rng, loss):
    cfg = SolverConfig(loss=loss, loss_scale=1.5)
    for prob in _problems(rng):
        ref, ker = make_ops(prob, cfg, Backend.NUMPY), make_ops(prob, cfg, Backend.COMPILED)
        xi = rng.normal(0, 0.05, (prob.n_agents, 6))
        p = rng.normal(0, 3, (prob.n_landmarks, 3))
        e_ref, e_ker = ref.evaluate(xi, p), ker.evaluate(xi, p)
        assert e_ker.cost == pytest.approx(e_ref.cost, rel=1e-12)
        assert _close(e_ker.R, e_ref.R) and _close(e_ker.t, e_ref.t)
        for name in ("r", "s", "w"):
            assert _close(getattr(e_ker, name), getattr(e_ref, name))
        l_ref, l_ker = ref.linearize(e_ref), ker.linearize(e_ker)
        assert _close(l_ker.J, l_ref.J) and _close(l_ker.gx, l_ref.gx) and _close(l_ker.gp, l_ref.gp)
        assert _close(l_ker.Dx, l_ref.Dx) and _close(l_ker.Hpp, l_ref.Hpp)
        for lam in (0.0, 1e-3):
            S_ref, b_ref, r_ref = ref.reduce(l_ref, lam)
            S_ker, b_ker, r_ker = ker.reduce(l_ker, lam)
            assert _close(S_ker, S_ref) and _close(b_ker, b_ref)
            assert _close(r_ker[0], r_ref[0]) and _close(r_ker[2], r_ref[2])  # Hpp^-1 and the damping diagonal
            dxi = np.linalg.solve(S_ref, -b_ref).reshape(-1, 6)
            dd_ref, dp_ref = ref.back_substitute(l_ref, r_ref, dxi)
            dd_ker, dp_ker = ker.back_substitute(l_ker, r_ker, dxi)
            assert _close(dd_ker, dd_ref) and _close(dp_ker, dp_ref)
            st_ref = ref.step_statistics(e_ref, l_ref, r_ref, dxi, dd_ref, dp_ref, lam)
            st_ker = ker.step_statistics(e_ker, l_ker, r_ker, dxi, dd_ker, dp_ker, lam)
            assert np.allclose(st_ker[:3], st_ref[:3], rtol=1e-12, atol=0) and st_ker[3] == st_ref[3]
            cov_d = np.linalg.inv(S_ref)
            assert _close(ker.landmark_cov(l_ker, r_ker, cov_d), ref.landmark_cov(l_ref, r_ref, cov_d), rel=1e-10)


def test_exp_and_jacobian_kernel_equals_the_numpy_coefficients(rng):
    from agent.alignment_kernel import _exp_and_jacobian

    xi = np.concatenate([rng.normal(0, 0.5, (40, 3)), rng.normal(0, 1.0, (40, 3)) * np.logspace(-9, 0, 40)[:, None]],
                        axis=1)
    R0 = rot_z(rng.uniform(-3, 3, 40))
    t0 = rng.normal(size=(40, 3))
    R, t, J = np.empty((40, 3, 3)), np.empty((40, 3)), np.empty((40, 6, 6))
    _exp_and_jacobian(xi, R0, t0, R, t, J, True)
    Re, te, Je = se3_exp_and_left_jacobian(xi)
    assert np.abs(R - Re @ R0).max() < 1e-14 and np.abs(t - (np.einsum("nij,nj->ni", Re, t0) + te)).max() < 1e-14
    assert np.abs(J - Je).max() < 1e-14


def test_full_solves_agree_and_take_the_same_path(rng):
    for loss in (RobustLoss.NONE, RobustLoss.HUBER):
        cfg = SolverConfig(loss=loss)
        for prob in _problems(rng):
            a = solve_alignment(prob, cfg, backend=Backend.NUMPY)
            b = solve_alignment(prob, cfg, backend=Backend.COMPILED)
            assert a.status is b.status and a.iterations == b.iterations
            assert np.abs(a.xi - b.xi).max() < 1e-10 and np.abs(a.landmarks_W - b.landmarks_W).max() < 1e-10
            assert _close(b.pose_cov, a.pose_cov, rel=1e-8) and _close(b.landmark_cov, a.landmark_cov, rel=1e-8)
            assert b.final_cost == pytest.approx(a.final_cost, rel=1e-10)


def _pair(rng, n_true, n_wrong, noise):
    p_b = rng.uniform(-3, 3, (n_true + n_wrong, 3))
    R, t = rot_z(rng.uniform(-0.3, 0.3)), rng.normal(0, 0.3, 3)
    p_a = p_b @ R.T + t + rng.normal(0, noise, p_b.shape)
    p_a[n_true:] = rng.uniform(-3, 3, (n_wrong, 3))
    A = rng.normal(size=(n_true + n_wrong, 3, 3))
    cov = noise**2 * (0.3 * A @ np.swapaxes(A, 1, 2) + np.eye(3))  # anisotropic
    return p_a, p_b, cov


def test_ransac_kernel_equals_the_numpy_path(rng):
    statuses = set()
    for trial in range(120):
        p_a, p_b, cov = _pair(rng, int(rng.integers(3, 90)), int(rng.integers(0, 60)),
                              float(rng.choice([0.002, 0.01, 0.05])))
        if trial % 10 == 0:  # nearly collinear matches: the spread tests
            p_b = np.outer(rng.uniform(0, 3, p_b.shape[0]), [1.0, 0.5, 0.2]) + rng.normal(0, 0.01, p_b.shape)
            p_a = p_b + 0.3
        cfg = VerificationConfig(refine_rounds=int(rng.integers(0, 4)), ransac_iterations=int(rng.integers(1, 200)))
        seed = int(rng.integers(1 << 31))
        a = verify_rigid(p_a, p_b, cov, cov, cfg, np.random.default_rng(seed), backend=Backend.NUMPY)
        b = verify_rigid(p_a, p_b, cov, cov, cfg, np.random.default_rng(seed), backend=Backend.COMPILED)
        statuses.add(a.status)
        assert a.status is b.status and np.array_equal(a.inliers, b.inliers)
        if a.status is VerificationStatus.OK:
            assert np.abs(a.R_ab - b.R_ab).max() < 1e-12 and np.abs(a.t_ab - b.t_ab).max() < 1e-12
            assert a.rms_m == pytest.approx(b.rms_m, rel=1e-10) and _close(b.fit_cov, a.fit_cov, rel=1e-9)
    assert {VerificationStatus.OK, VerificationStatus.TOO_FEW_INLIERS, VerificationStatus.DEGENERATE} <= statuses


def test_tracks_kernel_equals_scipy_components(rng):
    for _ in range(300):
        A = int(rng.integers(1, 7))
        counts = rng.integers(0, 25, A)
        matches = []
        for a in range(A):
            for b in range(a + 1, A):
                if counts[a] and counts[b] and rng.random() < 0.7:
                    k = int(rng.integers(0, min(counts[a], counts[b]) + 1))
                    matches.append(PairMatches(a, b, rng.choice(counts[a], k, replace=False),
                                               rng.choice(counts[b], k, replace=False)))
        x, y = build_tracks(counts, matches, Backend.NUMPY), build_tracks(counts, matches, Backend.COMPILED)
        for name in ("obs_agent", "obs_feature", "obs_track", "track_start"):
            assert np.array_equal(getattr(x, name), getattr(y, name))
        assert x.n_conflicts == y.n_conflicts
        assert all(np.array_equal(u, v) for u, v in zip(x.node_track, y.node_track, strict=True))


def test_feature_checks_equal_the_numpy_path(rng):
    m = 400
    A = rng.normal(size=(m, 3, 3))
    C = A @ np.swapaxes(A, 1, 2) * rng.uniform(1e-6, 1.0, (m, 1, 1)) + rng.normal(0, 1e-9, (m, 3, 3))
    C[:20] = np.diag(rng.uniform(1e-4, 1.0, 3))  # diagonal (the closed form's special case)
    C[20:40] *= 0.0  # singular without the floor
    C[40] = -np.eye(3)  # negative definite
    C[41, 0, 1] = np.nan
    p = rng.normal(size=(m, 3))
    p[42, 2] = np.inf
    for floor2 in (0.0, 1e-6):
        c_ref, l_ref, ok_ref = check_features(p, C, floor2, Backend.NUMPY)
        c_ker, l_ker, ok_ker = check_features(p, C, floor2, Backend.COMPILED)
        assert np.array_equal(c_ref[ok_ref], c_ker[ok_ref]) and np.array_equal(ok_ref, ok_ker)
        assert np.allclose(l_ker[ok_ref], l_ref[ok_ref], rtol=1e-12, atol=0)
        assert not ok_ker[40] and not ok_ker[41] and not ok_ker[42] and ok_ker[20] == (floor2 > 0)


def test_union_map_kernel_equals_the_numpy_path(rng):
    N, S = 4, 300
    R = rot_z(rng.uniform(-3, 3, N)) @ rot_z(rng.uniform(-1, 1, N))
    t = rng.normal(size=(N, 3))
    Q = rng.normal(size=(N, 6, 6))
    P = Q @ np.swapaxes(Q, 1, 2) * 1e-3
    agent = rng.integers(0, N, S)
    p_B = rng.normal(0, 3, (S, 3))
    B = rng.normal(size=(S, 3, 3))
    cov_B = B @ np.swapaxes(B, 1, 2) * 1e-4
    p_ref, c_ref = map_features(R, t, P, agent, p_B, cov_B, Backend.NUMPY)
    p_ker, c_ker = map_features(R, t, P, agent, p_B, cov_B, Backend.COMPILED)
    assert _close(p_ker, p_ref) and _close(c_ker, c_ref, rel=1e-11)


def test_align_backends_agree_end_to_end(rng):
    scene = make_swarm_scene(rng, 4, features=200, drift_m=0.3, drift_yaw_rad=0.02)
    a = align(scene.maps, AlignmentConfig(backend=Backend.NUMPY))
    b = align(scene.maps)
    assert [x.status for x in a.agents] == [x.status for x in b.agents]
    assert [(e.status, e.n_matches, e.n_inliers, e.n_candidates) for e in a.edges] == [
        (e.status, e.n_matches, e.n_inliers, e.n_candidates) for e in b.edges]
    assert max(np.abs(x.xi - y.xi).max() for x, y in zip(a.agents, b.agents, strict=True)) < 1e-10
    assert np.array_equal(a.union.feature_index, b.union.feature_index)
    assert np.abs(a.union.points_W - b.union.points_W).max() < 1e-9
    assert _close(b.union.cov_W, a.union.cov_W, rel=1e-7)


def test_frozen_message_arrays_compile_no_second_kernel_version(rng):
    from agent import alignment_inputs, alignment_kernel, alignment_outputs, ransac_kernel, spatial_matching, tracks
    from protocol.messages import FeatureMap

    scene = make_swarm_scene(rng, 3, features=120)
    align(scene.maps)  # writable inputs (what a warm-up passes)
    kernels = [spatial_matching._match_kernel, spatial_matching._probe_kernel, alignment_inputs._check_features,
               ransac_kernel.ransac_kernel, tracks._tracks_kernel, alignment_outputs._map_features,
               alignment_kernel._evaluate, alignment_kernel._linearize, alignment_kernel._reduce]
    before = [len(k.signatures) for k in kernels]
    msgs = [FeatureMap(agent=m.agent, seq=1, stamp_ns=1, T_W_B=m.T_W_B, pose_cov=m.pose_cov,
                       descriptors=m.descriptors, points_B=m.points_B, point_cov_B=m.point_cov_B,
                       landmark_ids=m.landmark_ids) for m in scene.maps]
    assert not msgs[0].points_B.flags.writeable and not msgs[0].descriptors.flags.writeable
    res = align([AgentMapInput.from_feature_map(m) for m in msgs])
    assert res.any_aligned
    assert [len(k.signatures) for k in kernels] == before  # nothing compiled in flight


def test_absurd_positions_are_dropped_before_the_grid(rng):
    scene = make_swarm_scene(rng, 2, features=120)
    a, b = scene.maps
    pts = np.array(b.points_B, copy=True)
    pts[:3] = [[2e6, 0.0, 0.0], [0.0, -1e300, 0.0], [0.0, 0.0, 1.5e6]]
    far = AgentMapInput("uav09", make_transform(np.eye(3), [2e9, 0.0, 0.0]), a.pose_cov, a.descriptors, a.points_B,
                        a.point_cov_B)
    res = align([a, dataclasses.replace(b, points_B=pts), far])
    assert res.agent("uav01").n_dropped == 3 and res.agent("uav01").status is AlignmentStatus.ALIGNED
    assert res.agent("uav09").status is AlignmentStatus.INVALID_INPUT and "translation" in res.agent("uav09").reason
