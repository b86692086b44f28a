"""The lockstep World: determinism, frames, flight, perception-VIO coupling, external poses, faults."""

from __future__ import annotations

import numpy as np
import pytest

from agent.geometry import make_transform
from protocol.messages import DepthImage, GroundTruth, VioEstimate, VioHealth
from sim_world.dynamics import Setpoint
from sim_world.vio import VioConfig, VioFrame, nees, pose_error_twist
from sim_world.world import SimConfig, World, hover_setpoint

AIR = SimConfig(start_airborne=True)


def _fly_two(seed, steps=30):
    w = World("room", 2, seed=seed, config=AIR)
    frames = []
    for k in range(steps):
        for i in range(2):
            x, y, z, yaw = w.starts[i]
            w.command(i, Setpoint(p_W=[x + 0.05 * k, y, z], yaw_rad=yaw), True)
        frames += w.step(0.05)
    return w, frames


def test_the_same_seed_gives_the_same_run_and_another_seed_another():
    _, a = _fly_two(3)
    _, b = _fly_two(3)
    _, c = _fly_two(4)
    assert len(a) == len(b) == 30
    for fa, fb in zip(a, b, strict=True):
        assert fa.vio == fb.vio and fa.depth == fb.depth
        np.testing.assert_array_equal(fa.truth.T_W_B, fb.truth.T_W_B)
        np.testing.assert_array_equal(fa.truth.visible, fb.truth.visible)
    assert a[-1].vio[0] != c[-1].vio[0]
    np.testing.assert_array_equal(a[-1].truth.T_W_B, c[-1].truth.T_W_B)  # no wind: same flight, other noise


def test_frames_come_at_the_camera_rate_with_valid_messages():
    w = World("wall", 2, seed=0, config=AIR, epoch_ns=1_000_000_000)
    assert w.step(0.02) == []
    frames = w.step(0.98)
    assert [f.t_ns for f in frames] == [50_000_000 * k for k in range(1, 21)]
    f = frames[-1]
    assert f.stamp_ns == 2_000_000_000 and f.seq == 19
    assert [m.agent for m in f.vio] == ["a0", "a1"] == [m.agent for m in f.depth]
    assert all(isinstance(m, VioEstimate) for m in f.vio) and all(isinstance(m, DepthImage) for m in f.depth)
    assert f.depth[0].depth_m.shape == (48, 64)
    m = f.vio[0]
    assert m.feature_count == len(m.landmark_ids) > 30 and m.health is VioHealth.OK
    # The reported features are the landmarks seen within the last second.
    assert set(f.truth.visible[0].nonzero()[0]) <= set(m.landmark_ids)
    gt = w.ground_truth(f)
    assert isinstance(gt, GroundTruth) and gt.agents == ("a0", "a1")
    np.testing.assert_array_equal(gt.T_W_B, f.truth.T_W_B)
    assert w.capture().t_ns == w.t_ns


def test_vehicles_take_off_from_the_ground_and_fly_with_a_consistent_vio():
    w = World("room", 2, seed=1)
    assert all(w.on_ground(i) for i in range(2))
    for i in range(2):
        w.command(i, hover_setpoint(w.starts[i]), True)
    frames = w.step(6.0)
    for i in range(2):
        np.testing.assert_allclose(w.vehicle_state(i).p_W, w.starts[i, :3], atol=0.05)
    f = frames[-1]
    q = nees(f.truth.error, w.drift.covariance_W(f.truth.T_W_B_est))
    assert np.all(q < 40)  # a sane NEES per vehicle; the distribution is tested in test_sim_vio
    # The estimate in W is what the agent gets: T_W_V (from the launcher) times T_V_B.
    T_W_B_est = w.initial_T_W_V(0) @ f.vio[0].T_V_B
    np.testing.assert_allclose(T_W_B_est, f.truth.T_W_B_est[0], atol=1e-12)
    np.testing.assert_allclose(f.truth.error[0], pose_error_twist(f.truth.T_W_B[0], T_W_B_est), atol=1e-9)


def test_vio_frame_start_and_world():
    w = World("room", 1, seed=0, config=AIR)
    x, y, z, _ = w.starts[0]
    np.testing.assert_allclose(w.initial_T_W_V(0)[:3, 3], [x, y, z])
    f = w.step(0.05)[0]
    np.testing.assert_allclose(f.vio[0].T_V_B[:3, 3], 0.0, atol=0.05)
    ww = World("room", 1, seed=0, config=SimConfig(start_airborne=True, vio=VioConfig(frame=VioFrame.WORLD)))
    np.testing.assert_array_equal(ww.initial_T_W_V(0), np.eye(4))
    np.testing.assert_allclose(ww.step(0.05)[0].vio[0].T_V_B[:3, 3], [x, y, z], atol=0.05)


def test_sparse_world_featureless_flight_ends_with_larger_error_over_20_seeds():
    # Two vehicles fly the same 18 m straight line at 3 m/s: one over the textured north half,
    # one over the featureless south half. Poses are fed in (set_true_state) so that only the
    # perception differs.
    cfg = SimConfig(start_airborne=True, render_depth=False)
    errors = []
    for seed in range(20):
        w = World("sparse", 2, seed=seed, config=cfg)

        def place(t, w=w):
            for i, y in enumerate((6.0, -6.0)):
                w.set_true_state(i, make_transform(np.eye(3), [-9.0 + 3.0 * t, y, 1.2]), [3.0, 0.0, 0.0])

        place(0.0)
        for k in range(120):
            frames = w.step(0.05)
            place((k + 1) * 0.05)
        f = frames[-1]
        assert f.truth.n_tracked[0] > 100 and f.truth.n_tracked[1] == 0
        assert f.truth.health == (VioHealth.OK, VioHealth.FAILED)
        errors.append(f.truth.position_error_m)
    errors = np.array(errors)
    assert np.all(errors[:, 1] > errors[:, 0]), errors
    assert errors[:, 1].mean() > 3 * errors[:, 0].mean()


def test_external_poses_replace_the_dynamics():
    w = World("room", 2, seed=0)
    T = make_transform(np.eye(3), [1.0, 3.0, 1.5])
    w.set_true_state(1, T, [0.5, 0.0, 0.0])
    np.testing.assert_allclose(w.initial_T_W_V(1)[:3, 3], [1.0, 3.0, 1.5])  # re-anchored before frame 0
    w.command(0, hover_setpoint(w.starts[0]), True)
    f = w.step(1.0)[-1]
    np.testing.assert_array_equal(f.truth.T_W_B[1], T)
    np.testing.assert_allclose(w.vehicle_state(1).v_W, [0.5, 0.0, 0.0])
    assert w.vehicle_state(0).p_W[2] > 0.5  # the other one still flies on its dynamics


def test_injected_drift_shows_in_the_estimate_and_features_but_not_the_covariance():
    w = World("room", 2, seed=2, config=AIR)
    w.step(0.5)
    w.inject_drift(1, [0.0, 0.5, 0.0])
    f = w.step(0.05)[0]
    offset = f.truth.T_W_B_est[:, :3, 3] - f.truth.T_W_B[:, :3, 3]
    assert np.linalg.norm(offset[0]) < 0.05
    np.testing.assert_allclose(offset[1], [0.0, 0.5, 0.0], atol=0.05)
    q = nees(f.truth.error, w.drift.covariance_W(f.truth.T_W_B_est))
    assert q[0] < 40 and q[1] > 100  # chi-square(6) exceeds 28 with probability 1e-4
    # The local map seen through the agent's own estimate is shifted by the fault as well.
    m = f.vio[1]
    T_W_B_est = w.initial_T_W_V(1) @ m.T_V_B
    mapped = m.points_B @ T_W_B_est[:3, :3].T + T_W_B_est[:3, 3]
    shift = (mapped - w.env.landmarks.positions_W[m.landmark_ids]).mean(axis=0)
    np.testing.assert_allclose(shift, [0.0, 0.5, 0.0], atol=0.05)


def test_flying_into_the_block_is_a_collision_and_a_crash():
    w = World("room", 1, seed=0, config=AIR)
    w.command(0, Setpoint(p_W=[0.0, 0.0, 1.2]), True)  # the middle of the central block
    w.step(8.0)
    assert w.collided[0] and w.crashed[0] and w.collision_t_ns[0] > 0
    assert w.on_ground(0)  # motors off after the crash: it fell
    p = w.vehicle_state(0).p_W
    x0, y0 = w.starts[0, :2]
    assert -1.25 < p[0] < -1.0  # beside the block's west face, where it hit ...
    assert p[1] == pytest.approx(y0 * p[0] / x0, abs=0.1)  # ... on its straight path from the start


def test_bad_arguments():
    from protocol.errors import ConfigError

    with pytest.raises(ConfigError, match="agents"):
        World("room", 0)
    with pytest.raises(ConfigError, match="camera_rate_hz"):
        SimConfig(camera_rate_hz=0.0)


def test_nees_of_the_published_estimates_over_many_seeds():
    # What an agent receives (T_V_B and pose_cov in its VIO frame) against the truth mapped into V.
    from scipy import stats

    from agent.geometry import invert_transform

    cfg = SimConfig(start_airborne=True, render_depth=False)
    q = []
    for seed in range(60):
        w = World("room", 1, seed=seed, config=cfg)
        x, y, z, _ = w.starts[0]
        for k in range(40):  # 2 s along a curve across the textured room, poses fed in
            t = k * 0.05
            w.set_true_state(0, make_transform(np.eye(3), [x + 1.5 * t, y + 0.3 * t * t, z]), [1.5, 0.6 * t, 0.0])
            frames = w.step(0.05)
        m, truth = frames[-1].vio[0], frames[-1].truth
        T_V_B_true = invert_transform(w.initial_T_W_V(0)) @ truth.T_W_B[0]
        q.append(nees(pose_error_twist(T_V_B_true, m.T_V_B), m.pose_cov))
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * len(q)) / len(q)
    assert lo <= np.mean(q) <= hi, (np.mean(q), lo, hi)


def test_a_scheduled_drift_fault_switches_on_at_its_time():
    w = World("wall", 1, seed=0, config=SimConfig(start_airborne=True, render_depth=False))
    w.inject_drift(0, [0.0, 0.0, 0.5], at_s=0.5)
    frames = w.step(1.0)
    dz = np.array([f.truth.T_W_B_est[0, 2, 3] - f.truth.T_W_B[0, 2, 3] for f in frames])
    t = np.array([f.t_ns for f in frames]) * 1e-9
    assert np.all(np.abs(dz[t < 0.5 - 1e-9]) < 0.05)
    np.testing.assert_allclose(dz[t >= 0.5 - 1e-9], 0.5, atol=0.05)


def test_custom_placements_for_the_hover_experiment():
    # Issue 8's alignment protocol: two agents hovering 0.6 m apart along x.
    starts = np.array([[0.0, 0.0, 1.5, 0.0], [0.6, 0.0, 1.5, 0.0]])
    w = World("wall", 2, seed=0, config=SimConfig(start_airborne=True), starts=starts, goals=starts[:, :3])
    for i in range(2):
        w.command(i, hover_setpoint(starts[i]), True)
    f = w.step(2.0)[-1]
    np.testing.assert_allclose(f.truth.T_W_B[:, :3, 3], starts[:, :3], atol=0.01)
    assert f.truth.min_separation_m == pytest.approx(0.6, abs=0.02)
    assert len(f.truth.covisible(0, 1)) > 20  # side by side, they see much of the same wall


@pytest.mark.parametrize("world", ["room", "hallway", "outdoor"])
def test_collision_checks_skipped_on_clearance_find_every_collision(world, monkeypatch):
    # Vehicles on external random walks that graze and enter obstacles: the world (which skips
    # distance evaluations while every vehicle is certified clear) flags the same collisions at
    # the same times as evaluating the distance at every step.
    from sim_world.scene import Scene

    calls = []
    original = Scene.signed_distance

    def counted(self, *args, **kw):
        calls.append(1)
        return original(self, *args, **kw)

    monkeypatch.setattr(Scene, "signed_distance", counted)
    w = World(world, 3, seed=2, config=SimConfig(start_airborne=True, render_depth=False, landmark_count=0))
    rng = np.random.default_rng(5)
    p = w.starts[:, :3].copy()
    heading = rng.uniform(-np.pi, np.pi, 3)
    first_hit = np.full(3, -1)
    steps = 600
    for _ in range(steps):
        heading += rng.normal(0.0, 0.3, 3)
        speed = rng.uniform(0.0, 0.12, 3)  # up to 6 m/s at 50 Hz
        p[:, :2] += speed[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        p[:, 2] = np.clip(p[:, 2] + rng.normal(0.0, 0.05, 3), 0.3, 2.5)
        for i in range(3):
            w.set_true_state(i, make_transform(np.eye(3), p[i]), np.zeros(3))
        t_before = w.t_ns
        w.step(0.02)
        d = original(w.env.scene, p, cutoff_m=w.config.vehicle_radius_m + 0.1)
        new = (d < w.config.vehicle_radius_m) & (first_hit < 0)
        # (The world checks at each advance: at a camera frame inside the step, or at its end.)
        assert np.all((w.collision_t_ns[new] > t_before) & (w.collision_t_ns[new] <= w.t_ns))
        first_hit[new] = w.collision_t_ns[new]
        assert np.array_equal(w.collided, first_hit >= 0)
    np.testing.assert_array_equal(w.collision_t_ns, first_hit)
    assert (first_hit > 0).any()  # some collide ...
    assert len(calls) - steps < steps  # ... and the world skipped evaluations on the way
