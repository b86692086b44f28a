"""The persistent VIO-to-consensus correction and its uncertainty model, in closed loop with align()."""

from __future__ import annotations

import numpy as np
import pytest

from agent.alignment import align
from agent.alignment_types import AgentMapInput
from agent.descriptors import flip_bits, random_descriptors
from agent.geometry import invert_transform, make_transform, rot_z, se3_adjoint, se3_exp, transform_points
from agent.persistent_correction import CorrectionConfig, PersistentCorrection, floor_covariance, psd_part
from protocol.config import config_from_dict
from protocol.errors import ConfigError


def _spd(rng, n=6, scale=1e-3):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


def test_pose_in_world_composes_and_transports_the_vio_covariance(rng):
    T_W_V = make_transform(rot_z(0.4), [1.0, -2.0, 0.3])
    corr = PersistentCorrection(CorrectionConfig(initial_sigma_m=0.02, initial_sigma_rad=0.003), T_W_V)
    T_V_B = make_transform(rot_z(-1.1), [3.0, 0.5, 1.5])
    S = _spd(rng)
    T, C = corr.pose_in_world(T_V_B, S)
    assert np.allclose(T, T_W_V @ T_V_B)
    Ad = se3_adjoint(T_W_V)
    P0 = np.diag([0.02**2] * 3 + [0.003**2] * 3)
    assert np.allclose(C, P0 + Ad @ S @ Ad.T)
    # Why the adjoint: T_W_V exp(eta) T_V_B = exp(Ad eta) T_W_V T_V_B, exactly.
    eta = rng.normal(0, 0.1, 6)
    assert np.allclose(T_W_V @ se3_exp(eta) @ T_V_B, se3_exp(Ad @ eta) @ T)


def test_update_accumulates_and_counts_only_the_vio_increment(rng):
    corr = PersistentCorrection()
    T_V_B = make_transform(rot_z(0.2), [1.0, 2.0, 1.5])
    S1 = _spd(rng)
    xi = np.array([0.1, -0.05, 0.02, 0.0, 0.0, 0.01])
    post = _spd(rng, scale=1e-3)
    T_before, _ = corr.pose_in_world(T_V_B, S1)
    corr.update(xi, post, vio_cov=S1, stamp_ns=100)
    T_after, C_after = corr.pose_in_world(T_V_B, S1)
    assert np.allclose(T_after, se3_exp(xi) @ T_before)
    assert np.allclose(C_after, post)  # floor below post: the drift at the solve was removed, not re-added
    S2 = S1 + np.diag([1e-3, 2e-3, 0, 0, 0, 1e-4])
    _, C2 = corr.pose_in_world(T_V_B, S2)
    Ad = se3_adjoint(corr.T_W_V)
    assert np.allclose(C2, post + Ad @ (S2 - S1) @ Ad.T)
    _, C3 = corr.pose_in_world(T_V_B, 0.5 * S1)  # a VIO whose covariance shrank adds nothing
    assert np.allclose(C3, post)
    # A second solve composes on the first.
    xi2 = np.array([0.0, 0.02, 0.0, 0.01, 0.0, 0.0])
    corr.update(xi2, post, vio_cov=S2, stamp_ns=200)
    assert np.allclose(corr.pose_in_world(T_V_B, S2)[0], se3_exp(xi2) @ se3_exp(xi) @ T_before)
    assert corr.n_updates == 2 and corr.stamp_ns == 200


def test_floor_and_psd_helpers(rng):
    tiny = 1e-12 * np.eye(6)
    floored = floor_covariance(tiny, 0.01, 0.002)
    assert np.allclose(floored, np.diag([1e-4] * 3 + [4e-6] * 3))
    big = _spd(rng, scale=1.0)
    assert np.allclose(floor_covariance(big, 0.01, 0.002), big)
    mixed = np.diag([1e-8, 1.0, 1.0, 1e-12, 1.0, 1.0])
    assert np.allclose(np.diag(floor_covariance(mixed, 0.01, 0.002)), [1e-4, 1, 1, 4e-6, 1, 1])
    C = np.diag([1.0, -2.0, 3.0])
    assert np.allclose(psd_part(C), np.diag([1.0, 0.0, 3.0]))


def test_process_noise_and_config_validation():
    cfg = CorrectionConfig(process_noise_m_per_sqrt_s=0.1, process_noise_rad_per_sqrt_s=0.01)
    corr = PersistentCorrection(cfg)
    corr.update(np.zeros(6), np.zeros((6, 6)), vio_cov=np.zeros((6, 6)), stamp_ns=1_000_000_000)
    _, C = corr.pose_in_world(np.eye(4), np.zeros((6, 6)), stamp_ns=3_000_000_000)
    floor = np.diag([cfg.floor_sigma_m**2] * 3 + [cfg.floor_sigma_rad**2] * 3)
    assert np.allclose(C, floor + 2.0 * np.diag([0.01] * 3 + [1e-4] * 3))
    assert config_from_dict(CorrectionConfig, {"floor_sigma_m": 0.05}).floor_sigma_m == 0.05
    with pytest.raises(ConfigError, match="floor_sigma_rad"):
        CorrectionConfig(floor_sigma_rad=0.0)
    with pytest.raises(ValueError, match="xi"):
        corr.update(np.full(6, np.nan), np.eye(6), vio_cov=np.eye(6), stamp_ns=5)


class _Hover:
    """Two agents hovering 0.6 m apart along x, looking at one landmark cloud, at 10 Hz."""

    def __init__(self, rng, n_shared=120, n_private=30, noise_m=0.01):
        self.rng = rng
        self.T_true = np.stack([make_transform(np.eye(3), [0.0, 0, 1.5]), make_transform(np.eye(3), [0.6, 0, 1.5])])
        shared = rng.uniform([2.0, -2.5, 0.0], [6.0, 2.5, 3.0], (n_shared, 3))
        priv = [rng.uniform([2.0, -2.5, 0.0], [6.0, 2.5, 3.0], (n_private, 3)) for _ in range(2)]
        self.points = [np.vstack([shared, priv[i]]) for i in range(2)]
        desc = random_descriptors(n_shared + 2 * n_private, rng)
        self.desc = [np.vstack([desc[:n_shared], desc[n_shared + i * n_private: n_shared + (i + 1) * n_private]])
                     for i in range(2)]
        self.noise = noise_m

    def maps(self, corr, T_V_B, vio_cov, stamp_ns, resample=True):
        out = []
        for i in range(2):
            T_W_B, cov = corr[i].pose_in_world(T_V_B[i], vio_cov[i], stamp_ns)
            p_B = transform_points(invert_transform(self.T_true[i]), self.points[i])
            p_B = p_B + self.rng.normal(0, self.noise, p_B.shape)
            m = p_B.shape[0]
            out.append(AgentMapInput(agent=f"uav{i}", T_W_B=T_W_B, pose_cov=cov,
                                     descriptors=flip_bits(self.desc[i], 8, self.rng), points_B=p_B,
                                     point_cov_B=np.broadcast_to(self.noise**2 * np.eye(3), (m, 3, 3)).copy(),
                                     seq=stamp_ns, stamp_ns=stamp_ns))
        return out


@pytest.mark.parametrize("injection", ["step", "ramp"])
def test_closed_loop_hover_reduces_separation_error_by_ninety_percent(rng, injection):
    # The Table II protocol in miniature: 0.5 m of drift injected into agent 1's VIO along x.
    hover = _Hover(rng)
    corr = [PersistentCorrection(), PersistentCorrection()]
    steps = 100  # 10 s at 10 Hz
    err_raw, err_aligned, common = [], [], []
    for k in range(steps):
        t = k * 0.1
        drift = 0.5 if injection == "step" else 0.5 * (k + 1) / steps
        T_V_B = [hover.T_true[0], make_transform(np.eye(3), [drift, 0, 0]) @ hover.T_true[1]]
        s = 0.02 + 0.01 * t  # the VIO's own (growing) uncertainty
        vio_cov = [np.diag([s**2] * 3 + [(s / 10) ** 2] * 3)] * 2
        res = align(hover.maps(corr, T_V_B, vio_cov, int(t * 1e9)))
        for i in range(2):
            corr[i].apply(res, f"uav{i}", vio_cov=vio_cov[i], stamp_ns=int(t * 1e9))
        est = [corr[i].pose_in_world(T_V_B[i], vio_cov[i])[0][:3, 3] for i in range(2)]
        err_aligned.append(np.linalg.norm(est[1] - est[0]) - 0.6)
        err_raw.append(np.linalg.norm(T_V_B[1][:3, 3] - T_V_B[0][:3, 3]) - 0.6)
        common.append(0.5 * (est[0] + est[1]) - 0.5 * (hover.T_true[0][:3, 3] + hover.T_true[1][:3, 3]))
    rmse_raw = np.sqrt(np.mean(np.square(err_raw)))
    rmse_aligned = np.sqrt(np.mean(np.square(err_aligned)))
    assert 1.0 - rmse_aligned / rmse_raw >= 0.9
    # The consensus frame takes the priors' weighted mean: with equal priors the shared offset
    # is about half the injected drift (the paper's collective drift). After a step it holds
    # still rather than wandering with the repeated solves.
    common = np.array(common)
    assert np.abs(common[-1, 0] - 0.25) < 0.05
    if injection == "step":
        assert np.abs(common[-20:] - common[-1]).max() < 0.01


def test_repeated_solves_on_the_same_features_stay_responsive(rng):
    hover = _Hover(rng, noise_m=0.005)
    corr = [PersistentCorrection(), PersistentCorrection()]
    vio_cov = [np.diag([1e-4] * 3 + [1e-6] * 3)] * 2
    T_V_B = [hover.T_true[0], hover.T_true[1]]
    fixed = hover.maps(corr, T_V_B, vio_cov, 0)
    for k in range(40):  # the same measurements again and again
        maps = [AgentMapInput(**{**m.__dict__, "T_W_B": corr[i].pose_in_world(T_V_B[i], vio_cov[i])[0],
                                 "pose_cov": corr[i].pose_in_world(T_V_B[i], vio_cov[i])[1]})
                for i, m in enumerate(fixed)]
        res = align(maps)
        for i in range(2):
            assert corr[i].apply(res, f"uav{i}", vio_cov=vio_cov[i], stamp_ns=k)
    cfg = corr[0].config
    floor = np.diag([cfg.floor_sigma_m**2] * 3 + [cfg.floor_sigma_rad**2] * 3)
    for c in corr:
        assert np.linalg.eigvalsh(c.covariance - floor).min() > -1e-12  # never below the floor
    # New relative drift of 5 cm: one solve removes at least 95 % of it.
    T_V_B = [hover.T_true[0], make_transform(np.eye(3), [0.05, 0, 0]) @ hover.T_true[1]]
    before = [corr[i].pose_in_world(T_V_B[i], vio_cov[i])[0][:3, 3] for i in range(2)]
    res = align(hover.maps(corr, T_V_B, vio_cov, 100))
    for i in range(2):
        corr[i].apply(res, f"uav{i}", vio_cov=vio_cov[i], stamp_ns=100)
    after = [corr[i].pose_in_world(T_V_B[i], vio_cov[i])[0][:3, 3] for i in range(2)]
    sep_before = abs(np.linalg.norm(before[1] - before[0]) - 0.6)
    sep_after = abs(np.linalg.norm(after[1] - after[0]) - 0.6)
    assert sep_before > 0.04 and sep_after < 0.05 * sep_before


def test_apply_ignores_results_that_did_not_align_the_agent():
    corr = PersistentCorrection()
    lone = align([AgentMapInput("uav0", np.eye(4), np.eye(6), np.zeros((0, 32), np.uint8), np.zeros((0, 3)),
                                np.zeros((0, 3, 3)))])
    assert not corr.apply(lone, "uav0", vio_cov=np.eye(6), stamp_ns=1)
    assert not corr.apply(lone, "nobody", vio_cov=np.eye(6), stamp_ns=1)
    assert corr.n_updates == 0 and np.array_equal(corr.T_W_V, np.eye(4))


def _frozen(a):
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def test_pose_in_world_keeps_a_frames_answer_and_never_a_stale_one(rng):
    """The agent asks for one VIO frame's pose several times: the answer is kept only while the
    correction, the frame's (read-only) arrays and the stamp are the same ones."""
    config = CorrectionConfig(process_noise_m_per_sqrt_s=0.01)
    corr, fresh = PersistentCorrection(config), PersistentCorrection(config)
    T_V_B, S = _frozen(make_transform(rot_z(0.3), [1.0, 2.0, 1.5])), _frozen(_spd(rng))
    first = corr.pose_in_world(T_V_B, S, 10)
    again = corr.pose_in_world(T_V_B, S, 10)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    again[0][0, 3] = 99.0  # a caller's copy: writing to it changes nothing kept
    assert corr.pose_in_world(T_V_B, S, 10)[0][0, 3] == first[0][0, 3]
    post = _spd(rng)
    corr.update(np.array([0.1, 0, 0, 0, 0, 0]), post, vio_cov=S, stamp_ns=5)
    fresh.update(np.array([0.1, 0, 0, 0, 0, 0]), post, vio_cov=S, stamp_ns=5)
    moved = corr.pose_in_world(T_V_B, S, 10)
    assert moved[0][0, 3] == pytest.approx(first[0][0, 3] + 0.1)  # the new correction, not the kept answer
    later = corr.pose_in_world(T_V_B, S, 2_000_000_000)  # another stamp: more process noise
    assert later[1][0, 0] > moved[1][0, 0]
    # Writable arrays are not kept by identity: changed in place, they give the new answer.
    T_w = make_transform(rot_z(0.3), [1.0, 2.0, 1.5])
    corr.pose_in_world(T_w, S, 10)
    T_w[0, 3] += 1.0
    assert corr.pose_in_world(T_w, S, 10)[0][0, 3] == pytest.approx(moved[0][0, 3] + 1.0)
    # Kept answers equal computed ones bit for bit.
    corr.pose_in_world(T_V_B, S, 10)
    for T, C in zip(corr.pose_in_world(T_V_B, S, 10), fresh.pose_in_world(T_V_B.copy(), S.copy(), 10), strict=True):
        assert np.array_equal(T, C)
