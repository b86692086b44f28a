"""Rewards: Jacobians by finite differences, information against a plain per-feature sum, culling."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.attitude import sample_poses
from agent.camera import CameraConfig
from agent.geometry import make_transform, rot_z, se3_exp, so3_exp
from agent.information import (
    adjoint_to_world,
    camera_point,
    image_velocity,
    point_jacobian_body,
    pose_jacobian_camera,
    pose_jacobian_world,
)
from agent.information_kernel import HAVE_NUMBA
from agent.primitives import MinJerkTrajectory
from agent.rewards import (
    CameraViews,
    NeighbourViews,
    PerceptionConfig,
    goal_reward,
    information_matrices,
    kernel_information,
    log_det_information,
    perception_scores,
    pose_times,
    reference_information,
)
from protocol.messages import YawPolicy

CAM = CameraConfig()
CFG = PerceptionConfig()
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")


def _pose(rng):
    return make_transform(so3_exp(rng.normal(size=3) * 0.4), rng.normal(size=3) * 4)


def _fd(f, x0, h=1e-6):
    return np.stack([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(x0)], axis=-1)


def test_projection_jacobians_by_finite_differences(rng):
    T_W_C = _pose(rng)
    p_C = np.array([0.7, -0.4, 3.0])
    p_W = (T_W_C @ np.r_[p_C, 1.0])[:3]
    o = rng.normal(size=3) * 3
    Tr = lambda v: make_transform(np.eye(3), v)  # noqa: E731
    # World left perturbation about o (o = 0: the paper's eq. 5) of the camera = of the body.
    num = _fd(lambda xi: CAM.project(camera_point(p_W, Tr(o) @ se3_exp(xi) @ Tr(-o) @ T_W_C)), 6)
    np.testing.assert_allclose(pose_jacobian_world(p_W, T_W_C, CAM, o), num, rtol=1e-6, atol=1e-5)
    num = _fd(lambda xi: CAM.project(camera_point(p_W, T_W_C @ se3_exp(xi))), 6)
    np.testing.assert_allclose(pose_jacobian_camera(p_C, CAM), num, rtol=1e-6, atol=1e-5)
    # Perturbing the body pose on the left moves the camera by the same left perturbation.
    T_W_B = T_W_C @ np.linalg.inv(CAM.T_B_C)
    num = _fd(lambda xi: CAM.project(camera_point(p_W, se3_exp(xi) @ T_W_B @ CAM.T_B_C)), 6)
    np.testing.assert_allclose(pose_jacobian_world(p_W, T_W_C, CAM), num, rtol=1e-6, atol=1e-5)


def test_point_jacobian_eq8_by_finite_differences(rng):
    T_W_B = _pose(rng)
    p_W = rng.normal(size=3) * 5
    num = _fd(lambda xi: camera_point(p_W, se3_exp(xi) @ T_W_B), 6)  # p_B = T_B_W p_W
    np.testing.assert_allclose(point_jacobian_body(p_W, T_W_B), num, rtol=1e-7, atol=1e-7)


def test_image_velocity_by_finite_differences_along_a_trajectory(rng):
    traj = MinJerkTrajectory.from_boundary([0, 0, 1.5], [1.0, 0.5, 0.2], [0.5, -1.0, 0.3], [[4.0, 2.0, 2.0]], 2.0)
    t = np.array([0.3, 0.9, 1.6])
    h = 1e-6
    p_W = np.array([6.0, 1.0, 1.0])

    def b(V):
        return CAM.project(camera_point(p_W, V.T_W_C[0]))

    for policy in YawPolicy:
        views = CameraViews.from_poses(sample_poses(traj, t, policy, 0.2, 0.01), CAM.T_B_C)
        plus = CameraViews.from_poses(sample_poses(traj, t + h, policy, 0.2, 0.01), CAM.T_B_C)
        minus = CameraViews.from_poses(sample_poses(traj, t - h, policy, 0.2, 0.01), CAM.T_B_C)
        num = (b(plus) - b(minus)) / (2 * h)
        got = image_velocity(camera_point(p_W, views.T_W_C[0]), views.v_C[0], views.omega_C[0], CAM)
        np.testing.assert_allclose(got, num, rtol=1e-5, atol=1e-4)
        assert np.abs(views.omega_C).max() > 0.05  # rotational flow is exercised


def _plain_information(p_W, T_W_C, T_W_B, v_C, w_C, nb_T_W_C, cam, cfg, origin):
    """Per feature: J^T Sigma^-1 J with explicit 2x2/3x3 inverses, over xi about ``origin``."""
    lam = np.zeros((6, 6))
    for p in p_W:
        pc = camera_point(p, T_W_C)
        if not cam.in_frustum(pc):
            continue
        J = pose_jacobian_world(p, T_W_C, cam, origin)
        bd = image_velocity(pc, v_C, w_C, cam)
        sp = np.linalg.norm(bd)
        u = bd / sp if sp > 0 else np.zeros(2)
        Sigma = cfg.sigma_px**2 * np.eye(2) + cfg.sigma_blur_sq * (cfg.exposure_s * sp) ** 2 * np.outer(u, u)
        lam += J.T @ np.linalg.inv(Sigma) @ J
        if nb_T_W_C is not None and cam.in_frustum(camera_point(p, nb_T_W_C)):
            Jp = point_jacobian_body(p, T_W_B, origin)
            p_B = camera_point(p, T_W_B)
            lam += Jp.T @ np.linalg.inv(cam.stereo_covariance_B(p_B)) @ Jp
    return lam


def _scene(rng, n=3, k=4, n_feat=400):
    traj = MinJerkTrajectory.from_boundary([0, 0, 1.5], [1.0, 0, 0], [0, 0, 0],
                                           np.c_[rng.uniform(2, 6, n), rng.uniform(-2, 2, n), rng.uniform(1, 2, n)],
                                           rng.uniform(1, 3, n))
    t = pose_times(traj, k)
    poses = sample_poses(traj, t, YawPolicy.VELOCITY, 0.0)
    views = CameraViews.from_poses(poses, CAM.T_B_C)
    pts = np.c_[rng.uniform(1, 9, n_feat), rng.uniform(-4, 4, n_feat), rng.uniform(0, 3, n_feat)]
    nb_traj = MinJerkTrajectory.from_boundary([0, 1.5, 1.5], [1, 0, 0], [0, 0, 0], [[5.0, 1.5, 1.5]], 2.5)
    nb_poses = sample_poses(nb_traj, t.reshape(1, -1), YawPolicy.HOLD, 0.0, clamped=True)
    nb = NeighbourViews(nb_poses.T_W_C(CAM.T_B_C).reshape(n, k, 4, 4), CAM)
    return poses, views, pts, nb


def test_vectorised_information_equals_plain_per_feature_sum(rng):
    poses, views, pts, nb = _scene(rng)
    cfg = replace(CFG, exposure_s=0.03)  # make the blur term matter
    impls = [reference_information] + ([kernel_information] if HAVE_NUMBA else [])
    for impl in impls:
        lam, vis, covis = impl(views, pts, CAM, cfg, [nb])
        assert vis.sum() > 50 and covis.sum() > 10
        for c in range(lam.shape[0]):
            for k in range(lam.shape[1]):
                T_W_C = views.T_W_C[c, k]
                origin = rng.normal(size=3) * 10  # any origin: the information transforms by the adjoint
                plain = _plain_information(pts, T_W_C, poses.T_W_B[c, k], views.v_C[c, k], views.omega_C[c, k],
                                           nb.T_W_C[c, k], CAM, cfg, origin)
                np.testing.assert_allclose(adjoint_to_world(lam[c, k], T_W_C, origin), plain, rtol=1e-9,
                                           atol=1e-9 * np.abs(plain).max())
                # log det does not depend on the parameterisation (det Ad = 1).
                np.testing.assert_allclose(np.linalg.slogdet(plain)[1], np.linalg.slogdet(lam[c, k])[1],
                                           atol=1e-6)


@needs_numba
def test_kernel_culled_equals_unculled_and_reference(rng):
    _, views, _, nb = _scene(rng, n=20, k=10)
    pts = np.c_[rng.uniform(-30, 30, 6000), rng.uniform(-30, 30, 6000), rng.uniform(0, 5, 6000)]
    ref = reference_information(views, pts, CAM, CFG, [nb])
    culled = kernel_information(views, pts, CAM, CFG, [nb], cull=True)
    full = kernel_information(views, pts, CAM, CFG, [nb], cull=False)
    for a, b in ((culled, full), (culled, ref)):
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
        np.testing.assert_allclose(a[0], b[0], rtol=1e-12, atol=1e-12 * np.abs(b[0]).max())
    # Batch == one candidate at a time.
    for c in (0, 7):
        one = CameraViews(views.T_W_C[c:c + 1], views.v_C[c:c + 1], views.omega_C[c:c + 1])
        nb1 = NeighbourViews(nb.T_W_C[c:c + 1], CAM)
        lam1, vis1, _ = kernel_information(one, pts, CAM, CFG, [nb1])
        np.testing.assert_array_equal(vis1[0], culled[1][c])
        np.testing.assert_allclose(lam1[0], culled[0][c], rtol=1e-12, atol=1e-12 * np.abs(lam1).max())


def test_single_feature_straight_ahead_constrains_only_its_projection():
    T_W_C = np.eye(4)
    views = CameraViews.static(T_W_C[None, None])
    lam, vis, _ = reference_information(views, np.array([[0.0, 0.0, 4.0]]), CAM, CFG)
    L = lam[0, 0]
    assert vis[0, 0] == 1
    w = np.linalg.eigvalsh(L)
    assert np.sum(w > 1e-9 * w.max()) == 2
    # Unconstrained: moving along the ray, turning about it, and moving sideways while turning
    # to keep the point centred (x translation with a yaw of the camera about its y axis).
    for xi in ([0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 1], [1, 0, 0, 0, -0.25, 0], [0, 1, 0, 0.25, 0, 0]):
        xi = np.array(xi, float)
        assert xi @ L @ xi < 1e-9 * w.max() * (xi @ xi)
    # Constrained: sideways translation alone shifts the image point.
    e = np.array([1.0, 0, 0, 0, 0, 0])
    assert e @ L @ e > 1.0
    # With eps, log det is finite; one feature scores below three.
    three = np.array([[0.0, 0.0, 4.0], [1.0, 0.5, 3.0], [-1.0, 0.8, 5.0]])
    one = perception_scores(views, three[:1], CAM, CFG).r_perc[0]
    all3 = perception_scores(views, three, CAM, CFG).r_perc[0]
    assert np.isfinite(one) and all3 > one + 10.0


def test_motion_blur_lowers_the_reward_as_speed_grows(rng):
    pts = np.c_[rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), rng.uniform(2, 7, 300)]
    speeds = np.array([0.0, 1.0, 2.0, 4.0, 8.0])
    T = np.broadcast_to(np.eye(4), (len(speeds), 1, 4, 4))
    v_C = np.zeros((len(speeds), 1, 3))
    v_C[:, 0, 0] = speeds  # sideways translation: translational flow
    w_C = np.zeros_like(v_C)
    cfg = replace(CFG, kernel=CFG.kernel)
    r = perception_scores(CameraViews(T, v_C, w_C), pts, CAM, cfg).r_perc
    assert np.all(np.diff(r) < 0)
    w_C[:, 0, 1] = speeds / 4  # add rotation: rotational flow blurs more
    r2 = perception_scores(CameraViews(T, v_C, w_C), pts, CAM, cfg).r_perc
    assert np.all(r2[1:] < r[1:]) and np.all(np.diff(r2) < 0)
    # Without exposure time there is no blur.
    flat = perception_scores(CameraViews(T, v_C, w_C), pts, CAM, replace(CFG, exposure_s=0.0)).r_perc
    np.testing.assert_allclose(flat, flat[0])


def test_goal_reward_hand_computed():
    # From the origin, goal 10 m ahead: 3 m closer in 2 s -> 1.5 m/s.
    tr = MinJerkTrajectory.from_boundary([0, 0, 0], [0, 0, 0], [0, 0, 0], [[3, 0, 0], [0, 4, 0], [-2, 0, 0]],
                                         [2.0, 1.0, 4.0])
    r = goal_reward(tr, [10, 0, 0])
    np.testing.assert_allclose(r, [1.5, (10 - np.hypot(10, 4)) / 1.0, -2 / 4.0])


def test_reward_does_not_depend_on_where_the_origin_is(rng):
    _, views, pts, nb = _scene(rng)
    shift = make_transform(rot_z(0.7), [120.0, -80.0, 3.0])
    moved = CameraViews(shift @ views.T_W_C, views.v_C, views.omega_C)
    moved_pts = pts @ shift[:3, :3].T + shift[:3, 3]
    nbm = NeighbourViews(shift @ nb.T_W_C, CAM)
    a = perception_scores(views, pts, CAM, CFG, [nb])
    b = perception_scores(moved, moved_pts, CAM, CFG, [nbm])
    np.testing.assert_array_equal(a.visible, b.visible)
    np.testing.assert_allclose(a.r_perc, b.r_perc, rtol=1e-9)


def test_log_det_and_dispatch(rng):
    _, views, pts, nb = _scene(rng)
    lam, _, _ = information_matrices(views, pts, CAM, replace(CFG, kernel=CFG.kernel.NUMPY), [nb])
    s = perception_scores(views, pts, CAM, replace(CFG, kernel=CFG.kernel.NUMPY), [nb])
    np.testing.assert_allclose(s.log_det, log_det_information(lam, CFG.epsilon))
    np.testing.assert_allclose(s.r_perc, s.log_det.mean(axis=1))
    np.testing.assert_allclose(log_det_information(np.zeros((6, 6)), 1e-2), 6 * np.log(1e-2))


def test_grid_counting_sort_equals_argsort_and_bounds_its_points(rng, monkeypatch):
    import agent.feature_grid as K

    pts = np.c_[rng.uniform(-20, 20, 3000), rng.uniform(-20, 20, 3000), rng.uniform(0, 5, 3000)]
    fast = K.build_grid(pts, 2.0)
    monkeypatch.setattr(K, "_MAX_GRID_KEYS", 0)  # force the argsort path
    slow = K.build_grid(pts, 2.0)
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    sorted_pts, centre, radius, start, count = fast
    assert count.sum() == len(pts) and np.all(count > 0)
    np.testing.assert_array_equal(np.sort(sorted_pts, axis=0), np.sort(pts, axis=0))
    owner = np.repeat(np.arange(len(start)), count)
    assert np.all(np.linalg.norm(sorted_pts - centre[owner], axis=1) <= radius[owner] + 1e-12)


def test_log_det_by_cholesky_equals_lu(rng):
    A = rng.normal(size=(50, 6, 9))
    lam = A @ np.swapaxes(A, 1, 2) * 1e3
    lam[3] = 0.0  # blind pose
    lam[7] = np.diag([-1.0, 1, 1, 1, 1, 1])  # not positive definite, negative determinant: -inf
    lam[8] = -np.eye(6)  # not positive definite, positive determinant: the LU value
    sign, ref = np.linalg.slogdet(lam + 1e-2 * np.eye(6))
    got = log_det_information(lam, 1e-2)
    ok = sign > 0
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-12, atol=1e-12)
    assert got[3] == pytest.approx(6 * np.log(1e-2)) and np.isneginf(got[7]) and ok[8]


def test_non_finite_points_are_left_out_of_the_grid(rng):
    """A NaN in the map must not reach the compiled counting sort (its cell index is undefined)."""
    from agent.feature_grid import build_grid

    pts = np.c_[rng.uniform(-5, 5, 200), rng.uniform(-5, 5, 200), rng.uniform(0, 3, 200)]
    bad = pts.copy()
    bad[[3, 50, 120], 1] = np.nan
    bad[7, 0] = np.inf
    sorted_pts, _, _, _, count = build_grid(bad, 1.0)
    assert count.sum() == 196 and np.isfinite(sorted_pts).all()
    keep = np.isfinite(bad).all(axis=1)
    np.testing.assert_array_equal(np.sort(sorted_pts, axis=0), np.sort(pts[keep], axis=0))
