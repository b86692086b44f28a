"""The simulated VIO's drift, health, covariance (NEES) and local feature map against their parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from agent.camera import CameraConfig
from agent.geometry import invert_transform, make_transform, rot_z, se3_exp, yaw_of
from protocol.errors import ConfigError
from protocol.messages import VioHealth
from sim_world.feature_map import LocalFeatureMaps, stereo_jacobian_C
from sim_world.landmarks import Landmarks
from sim_world.vio import DriftModel, VioConfig, VioFrame, initial_T_W_V, nees, pose_error_twist
from sim_world.visibility import Visibility

CFG = VioConfig()
DT = 0.05


def model(n, cfg=CFG, T_W_V=None):
    T_W_V = np.broadcast_to(np.eye(4), (n, 4, 4)) if T_W_V is None else T_W_V
    return DriftModel(cfg, T_W_V, [np.random.default_rng([11, i]) for i in range(n)])


def poses(p, yaw=None):
    p = np.asarray(p, dtype=float)
    yaw = np.zeros(len(p)) if yaw is None else yaw
    return make_transform(rot_z(yaw), p)


def rel_tol(n):
    """A 4-sigma band for a sample variance of n Gaussian draws, relative."""
    return 4.0 * math.sqrt(2.0 / n)


@pytest.mark.parametrize("n_tracked", [80, 20, 10])
def test_hover_drift_variance_grows_at_the_configured_rate(n_tracked):
    N, K = 3000, 100
    m = model(N)
    rng = np.random.default_rng(0)
    p = rng.uniform(-20, 20, (N, 3))  # far from the origin too: yaw must turn about the vehicle
    T = poses(p)
    for _ in range(K + 1):  # the first update has no elapsed time
        m.update(DT if m._p_prev is not None else 0.0, T, np.full(N, n_tracked))
    err = (m.D @ T)[:, :3, 3] - p
    t = K * DT
    g = min(CFG.nominal_features / n_tracked, CFG.max_drift_factor)
    expected = CFG.sigma_pos_time_m_per_sqrt_s**2 * t * g
    for axis in range(3):
        assert np.var(err[:, axis]) == pytest.approx(expected, rel=rel_tol(N))
        assert abs(err[:, axis].mean()) < 4 * math.sqrt(expected / N)
    yaw = np.arctan2(m.D[:, 1, 0], m.D[:, 0, 0])
    assert np.var(yaw) == pytest.approx(CFG.sigma_yaw_time_rad_per_sqrt_s**2 * t * g, rel=rel_tol(N))
    # The reported covariance is the same closed form.
    np.testing.assert_allclose(np.diagonal(m.P, axis1=1, axis2=2)[:, [2, 5]].mean(axis=0),
                               [expected, CFG.sigma_yaw_time_rad_per_sqrt_s**2 * t * g], rtol=1e-9)
    assert set(m.health) == {VioHealth.OK if n_tracked >= CFG.degraded_features else VioHealth.DEGRADED}


def test_distance_drift_follows_the_distance_travelled():
    N, K, speed = 3000, 100, 2.0
    m = model(N)
    for k in range(K + 1):
        p = np.zeros((N, 3))
        p[:, 0] = speed * DT * k
        m.update(DT if k else 0.0, poses(p), np.full(N, CFG.nominal_features))
    err_z = (m.D @ poses(p))[:, 2, 3] - p[:, 2]  # vertical error does not mix with yaw
    t, s = K * DT, speed * K * DT
    expected = CFG.sigma_pos_time_m_per_sqrt_s**2 * t + CFG.sigma_pos_dist_m_per_sqrt_m**2 * s
    assert np.var(err_z) == pytest.approx(expected, rel=rel_tol(N))


def _fly(m, N, K, rng, counts_fn):
    """Vehicles on circles of random radius and phase; returns the final true poses."""
    r = rng.uniform(1, 6, N)
    w = rng.uniform(-0.5, 0.5, N)
    ph = rng.uniform(0, 2 * np.pi, N)
    c = rng.uniform(-10, 10, (N, 3))
    for k in range(K + 1):
        a = ph + w * k * DT
        p = c + np.column_stack([r * np.cos(a), r * np.sin(a), 0.2 * np.sin(a)])
        T = poses(p, a + np.pi / 2)
        m.update(DT if k else 0.0, T, counts_fn(k))
    return T


def test_nees_of_the_reported_covariance_is_within_the_chi_square_bounds():
    N, K = 1500, 200
    rng = np.random.default_rng(1)
    base = rng.integers(0, 150, N)

    def counts(k):
        # Feature counts wander; some vehicles drop below min_features for a while and fail.
        c = base + (40 * np.sin(0.05 * k + np.arange(N))).astype(int)
        c[(np.arange(N) % 7 == 0) & (k > 40) & (k < 120)] = 0
        return np.clip(c, 0, None)

    T_W_V = initial_T_W_V(poses(rng.uniform(-5, 5, (N, 3)), rng.uniform(-3, 3, N)), VioFrame.START)
    m = model(N, T_W_V=T_W_V)
    T = _fly(m, N, K, rng, counts)
    assert m.failures.sum() > 0 and (m.health == VioHealth.OK).any()
    T_est = m.estimate_W(T)
    cov = m.covariance_W(T_est)
    e = pose_error_twist(T, T_est)
    q = nees(e, cov)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * N) / N
    assert lo <= q.mean() <= hi, (q.mean(), lo, hi)
    # Per vehicle, NEES is chi-square with 6 degrees of freedom.
    assert stats.kstest(q, stats.chi2(6).cdf).pvalue > 1e-3
    # The same in the VIO frame: T_V_B with its covariance (the known T_V_W changes nothing).
    T_V_B, cov_V, _ = m.in_vio_frame(T_est, cov, m.velocity_W(np.zeros((N, 3))))
    q_V = nees(pose_error_twist(invert_transform(m.T_W_V) @ T, T_V_B), cov_V)
    np.testing.assert_allclose(q_V, q, rtol=1e-6, atol=1e-9)


def test_health_fails_after_the_delay_and_recovers_keeping_the_error():
    cfg = VioConfig(failure_delay_s=0.5, recovery_s=1.0)
    m = model(1, cfg)
    T = poses(np.zeros((1, 3)))
    seq = [100] * 5 + [20] * 5 + [3] * 20 + [50] * 30
    health = []
    for k, c in enumerate(seq):
        m.update(DT if k else 0.0, T, [c])
        health.append(m.health[0])
    assert health[4] is VioHealth.OK and health[9] is VioHealth.DEGRADED
    first_failed = health.index(VioHealth.FAILED)
    assert first_failed == 10 + 10  # 0.5 s below min_features: the tenth frame at 3 features
    recovered = first_failed + health[first_failed:].index(VioHealth.OK)
    assert recovered == 30 + 19  # 1.0 s (20 frames) of tracking again, counting from the first good frame
    assert m.failures[0] == 1
    P_failed = m.P[0, 0, 0]
    assert P_failed > 20 * cfg.sigma_pos_failed_m_per_sqrt_s**2 * 0.9 * DT  # failure-rate growth kept


def test_failure_drift_rate():
    N = 3000
    m = model(N)
    T = poses(np.zeros((N, 3)))
    for k in range(41):
        m.update(DT if k else 0.0, T, np.zeros(N, dtype=int))
    # Failed after 0.5 s (10 frames) at the degraded rate, then 30 frames at the failure rate.
    g = CFG.max_drift_factor
    expected = CFG.sigma_pos_time_m_per_sqrt_s**2 * 10 * DT * g + CFG.sigma_pos_failed_m_per_sqrt_s**2 * 30 * DT
    assert np.var(m.D[:, 0, 3]) == pytest.approx(expected, rel=rel_tol(N))
    assert set(m.health) == {VioHealth.FAILED}


def test_injected_drift_is_an_offset_the_covariance_does_not_know():
    m = model(2)
    T = poses(np.array([[3.0, -2.0, 1.5], [0.6, 0.0, 1.5]]))
    m.update(0.0, T, [100, 100])
    m.inject(1, [0.5, 0.0, 0.0], 0.3, T[1])
    m.update(DT, T, [100, 100])
    est = m.D_inj @ m.D @ T
    np.testing.assert_allclose(est[1, :3, 3] - T[1, :3, 3], [0.5, 0.0, 0.0], atol=0.01)
    assert math.atan2(est[1, 1, 0], est[1, 0, 0]) == pytest.approx(0.3, abs=0.01)
    T_est = m.estimate_W(T)
    q = nees(pose_error_twist(T, T_est), m.covariance_W(T_est))
    assert q[0] < 50 and q[1] > 1e4


def test_velocity_is_rotated_by_the_yaw_drift_with_the_configured_noise():
    N = 4000
    m = model(N)
    T = poses(np.zeros((N, 3)))
    for k in range(3):
        m.update(DT if k else 0.0, T, np.full(N, 20))
    v = np.tile([1.0, 2.0, 0.5], (N, 1))
    noise = m.velocity_W(v) - np.einsum("nij,nj->ni", m.D[:, :3, :3], v)
    g = CFG.nominal_features / 20
    assert np.std(noise) == pytest.approx(CFG.sigma_vel_mps * math.sqrt(g), rel=0.03)


def test_start_frame_is_the_gravity_aligned_start_pose():
    T0 = make_transform(rot_z(0.7) @ se3_exp(np.array([0, 0, 0, 0.05, -0.02, 0]))[:3, :3], [1.0, 2.0, 0.3])
    T_W_V = initial_T_W_V(T0[None], VioFrame.START)
    np.testing.assert_allclose(T_W_V[0], make_transform(rot_z(yaw_of(T0[:3, :3])), [1.0, 2.0, 0.3]), atol=1e-12)
    assert yaw_of(T0[:3, :3]) == pytest.approx(0.7, abs=0.01)
    np.testing.assert_array_equal(initial_T_W_V(T0[None], VioFrame.WORLD)[0], np.eye(4))
    m = DriftModel(CFG, T_W_V, [np.random.default_rng(0)])
    m.update(0.0, T0[None], [100])
    T_est = m.estimate_W(T0[None])
    T_V_B, _, _ = m.in_vio_frame(T_est, m.covariance_W(T_est), np.zeros((1, 3)))
    np.testing.assert_allclose(T_V_B[0, :3, 3], 0.0, atol=0.02)  # starts at V's origin, up to jitter
    np.testing.assert_allclose(T_W_V[0] @ T_V_B[0], T_est[0], atol=1e-12)


def test_bad_vio_config_is_rejected():
    with pytest.raises(ConfigError, match="degraded_features"):
        VioConfig(min_features=40, degraded_features=30)
    with pytest.raises(ConfigError, match="descriptor_confusion"):
        VioConfig(descriptor_confusion=1.5)


# --- local feature map ------------------------------------------------------------------------

CAM = CameraConfig()


def test_stereo_jacobian_reproduces_the_camera_covariance():
    p_C = np.random.default_rng(0).uniform([-2, -1, 0.5], [2, 1, 8], (50, 3))
    J = stereo_jacobian_C(CAM, p_C)
    s2 = np.array([CAM.sigma_pixel_px, CAM.sigma_pixel_px, CAM.sigma_disparity_px]) ** 2
    np.testing.assert_allclose((J * s2) @ np.swapaxes(J, 1, 2), CAM.stereo_covariance_C(p_C), rtol=1e-12)


def _static_maps(n_vehicles, pts_W, T_W_B, cfg=None):
    lm = Landmarks(pts_W, np.zeros_like(pts_W), np.zeros(len(pts_W), dtype=np.intp),
                   np.random.default_rng(5).integers(0, 256, (len(pts_W), 32), dtype=np.uint8))
    maps = LocalFeatureMaps(cfg or CFG, CAM, lm, [np.random.default_rng([3, i]) for i in range(n_vehicles)])
    T_W_C = T_W_B @ CAM.T_B_C
    p_C = np.matmul(pts_W[None], np.swapaxes(invert_transform(T_W_C)[:, :3, :3], 1, 2)) + \
        invert_transform(T_W_C)[:, None, :3, 3]
    vis = Visibility(CAM.in_frustum(p_C), p_C)
    return maps, vis, T_W_C, lm


def test_feature_noise_has_the_reported_stereo_covariance():
    N = 400
    pts = np.array([[3.0, 0.5, 1.2], [6.0, -1.0, 0.5], [7.5, 2.0, 2.0]])
    T_W_B = np.repeat(make_transform(rot_z(0.1), [0.0, 0.0, 1.0])[None], N, axis=0)
    maps, vis, T_W_C, _ = _static_maps(N, pts, T_W_B)
    assert vis.visible.all()
    maps.observe(0, vis, T_W_C)
    p_true_B = (pts - T_W_B[0, :3, 3]) @ T_W_B[0, :3, :3]
    r = []
    for i in range(N):
        mp = maps.build(i, 0, T_W_B[i])
        np.testing.assert_allclose(mp.point_cov_B, CAM.stereo_covariance_B(p_true_B), rtol=1e-9)
        L = np.linalg.cholesky(mp.point_cov_B)
        r.append(np.linalg.solve(L, (mp.points_B - p_true_B)[..., None])[..., 0])
    r = np.array(r)  # whitened errors: standard normal
    assert np.abs(r.mean(axis=0)).max() < 4 / math.sqrt(N)
    np.testing.assert_allclose(np.cov(r.reshape(-1, 3).T), np.eye(3), atol=5 * math.sqrt(2 / (3 * N)))
    # Depth noise grows as z^2: the farthest point's along-axis sigma is the largest.
    sig_depth = np.sqrt(CAM.stereo_covariance_C(vis.p_C[0])[:, 2, 2])
    assert sig_depth[2] > sig_depth[1] > sig_depth[0]


def test_features_stay_for_the_history_window_and_map_through_the_drift():
    pts = np.array([[3.0, 0.0, 1.0], [4.0, 1.0, 1.0]])
    T_W_B = make_transform(np.eye(3), [0.0, 0.0, 1.0])[None]
    maps, vis, T_W_C, _ = _static_maps(1, pts, T_W_B, VioConfig(point_noise=False))
    maps.observe(0, vis, T_W_C)
    empty = Visibility(np.zeros_like(vis.visible), vis.p_C)
    maps.observe(500_000_000, empty, T_W_C)
    np.testing.assert_array_equal(maps.build(0, 999_999_999, T_W_B[0]).landmark_ids, [0, 1])
    assert maps.build(0, 1_000_000_001, T_W_B[0]).landmark_ids.size == 0
    # Seen again later: through a drifted estimate D T the points land at D p (the drift shows).
    maps.observe(2_000_000_000, vis, T_W_C)
    mp = maps.build(0, 2_000_000_000, T_W_B[0])
    D = make_transform(rot_z(0.05), [0.3, -0.2, 0.1])
    T_est = D @ T_W_B[0]
    mapped = mp.points_B @ T_est[:3, :3].T + T_est[:3, 3]
    np.testing.assert_allclose(mapped, pts @ D[:3, :3].T + D[:3, 3], atol=1e-12)
    # Relative geometry is exact (no noise here).
    assert np.linalg.norm(mp.points_B[0] - mp.points_B[1]) == pytest.approx(np.linalg.norm(pts[0] - pts[1]))


def test_descriptors_flip_a_few_bits_and_confusion_swaps_a_fraction():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(3, 7, 2000), rng.uniform(-2, 2, 2000), rng.uniform(0, 2, 2000)])
    T_W_B = make_transform(np.eye(3), [0.0, 0.0, 1.0])[None]
    cfg = VioConfig(descriptor_flip_bits=6, descriptor_confusion=0.2, max_features=2000)
    maps, vis, T_W_C, lm = _static_maps(1, pts, T_W_B, cfg)
    maps.observe(0, vis, T_W_C)
    mp = maps.build(0, 0, T_W_B[0])
    assert mp.descriptors.shape == (len(mp.landmark_ids), 32)
    dist = np.unpackbits(mp.descriptors ^ lm.descriptors[mp.landmark_ids], axis=1).sum(axis=1)
    own = dist <= 6
    m = len(dist)
    assert (~own).mean() == pytest.approx(0.2, abs=4 * math.sqrt(0.2 * 0.8 / m))
    # Six draws of 256 positions: a collision (flipping back) is rare, so most differ by exactly 6.
    assert np.mean(dist[own] == 6) > 0.9 and np.all(dist[own] % 2 == 0)
    assert dist[~own].min() > 80  # random 256-bit strings differ by about 128 bits


def _descriptors_reference(base, idx, cfg, rng):
    """The descriptor noise as first written (XOR masks accumulated by np.bitwise_xor.at)."""
    m = idx.size
    desc = base[idx].copy()
    if cfg.descriptor_confusion > 0 and m and len(base) > 1:
        wrong = rng.random(m) < cfg.descriptor_confusion
        if wrong.any():
            other = rng.integers(0, len(base) - 1, int(wrong.sum()))
            other += other >= idx[wrong]
            desc[wrong] = base[other]
    if cfg.descriptor_flip_bits and m:
        pos = rng.integers(0, 256, (m, cfg.descriptor_flip_bits))
        mask = np.zeros((m, 32), dtype=np.uint8)
        rows = np.repeat(np.arange(m), cfg.descriptor_flip_bits)
        np.bitwise_xor.at(mask, (rows, (pos >> 3).ravel()), (1 << (pos & 7)).astype(np.uint8).ravel())
        desc ^= mask
    return desc


@pytest.mark.parametrize("flips", [1, 4, 60])
def test_descriptor_noise_equals_the_accumulated_xor_masks(flips):
    # 60 flips per feature repeat byte and bit positions often (a bit drawn twice flips back).
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 1, (300, 3))
    cfg = VioConfig(descriptor_flip_bits=flips, descriptor_confusion=0.3)
    maps, _, _, lm = _static_maps(1, pts, make_transform(np.eye(3), np.zeros(3))[None], cfg)
    idx = np.sort(rng.choice(300, 200, replace=False))
    got = maps._descriptors(idx, np.random.default_rng(9))
    want = _descriptors_reference(lm.descriptors, idx, cfg, np.random.default_rng(9))
    assert got.dtype == np.uint8 and np.array_equal(got, want)


def test_compiled_bit_flips_equal_the_numpy_twin():
    from sim_world.feature_map import flip_bits, flip_bits_numpy

    rng = np.random.default_rng(2)
    desc = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    pos = rng.integers(0, 256, (500, 9))
    pos[:20, 1] = pos[:20, 0]  # drawn twice: flips back
    a, b = desc.copy(), desc.copy()
    flip_bits(a, pos)
    flip_bits_numpy(b, pos)
    assert np.array_equal(a, b) and not np.array_equal(a, desc)
    assert np.array_equal(np.unpackbits(a[:20] ^ desc[:20], axis=1, bitorder="little").sum(axis=1),
                          np.unpackbits(b[:20] ^ desc[:20], axis=1, bitorder="little").sum(axis=1))


def test_drift_jacobian_and_se3_exp_equal_the_reference_bit_for_bit():
    from agent.geometry import se3_exp as se3_exp_reference
    from sim_world.se3_shared import se3_exp
    from sim_world.vio import DriftModel

    rng = np.random.default_rng(8)
    p = rng.normal(0, 20, (400, 3))
    p[:10] = 0.0
    p[10:20] = -0.0
    p[20:30, :2] = [[-0.0, 3.0]] * 10
    G = DriftModel.jacobian(p)
    assert G[:, :3, 3].tobytes() == (-np.cross(np.array([0.0, 0.0, 1.0]), p)).tobytes()
    xi = rng.normal(0, 1, (400, 6)) * rng.choice([1e-9, 1e-6, 1e-3, 1.0, 3.0], (400, 1))
    xi[:5] = 0.0
    for batch in (xi, xi[:2], xi[0]):
        assert se3_exp(batch).tobytes() == se3_exp_reference(batch).tobytes()


def test_compiled_sightings_equal_the_numpy_path():
    # Random visibility over frames with gaps longer than the window (tracks end and restart):
    # the compiled recording leaves the same state and the same maps as the numpy path.
    rng = np.random.default_rng(6)
    pts = rng.uniform([-3, -3, 0], [3, 3, 2], (700, 3))
    lm = Landmarks(pts, np.zeros_like(pts), np.zeros(len(pts), dtype=np.intp),
                   rng.integers(0, 256, (len(pts), 32), dtype=np.uint8))
    maps = [LocalFeatureMaps(CFG, CAM, lm, [np.random.default_rng([3, i]) for i in range(3)], compiled=c)
            for c in (True, False)]
    t = 0
    for _ in range(40):
        t += int(rng.choice([50_000_000, 50_000_000, 700_000_000]))
        T_W_C = make_transform(rot_z(rng.uniform(-3, 3, 3)), rng.uniform(-1, 1, (3, 3)))
        visible = rng.random((3, len(pts))) < rng.uniform(0.0, 0.5)
        p_C = rng.normal(0, 3, (3, len(pts), 3))
        p_C[..., 2] = rng.uniform(0.5, 8.0, (3, len(pts)))
        for m in maps:
            m.observe(t, Visibility(visible, p_C), T_W_C)
        a, b = maps
        for name in ("last_seen_ns", "_z", "_p_C", "_slot", "_ring_R", "_ring_t"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        for i in range(3):
            ma, mb = a.build(i, t, T_W_C[i]), b.build(i, t, T_W_C[i])
            assert all(np.array_equal(getattr(ma, k), getattr(mb, k))
                       for k in ("descriptors", "points_B", "point_cov_B", "landmark_ids"))


def test_map_size_is_capped_most_recent_first():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(3, 7, 600), rng.uniform(-2, 2, 600), rng.uniform(0, 2, 600)])
    T_W_B = make_transform(np.eye(3), [0.0, 0.0, 1.0])[None]
    maps, vis, T_W_C, _ = _static_maps(1, pts, T_W_B, VioConfig(max_features=100))
    first = Visibility(vis.visible & (np.arange(600) < 300), vis.p_C)
    later = Visibility(vis.visible & (np.arange(600) >= 300), vis.p_C)
    maps.observe(0, first, T_W_C)
    maps.observe(100_000_000, later, T_W_C)
    ids = maps.build(0, 100_000_000, T_W_B[0]).landmark_ids
    assert len(ids) == 100 and ids.min() >= 300
