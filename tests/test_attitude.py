"""Attitude along trajectories: the fast per-component frame equals the vector construction and
finite differences; derivatives in one pass equal separate evaluations."""

from __future__ import annotations

import numpy as np
import pytest

from agent.attitude import attitude_from_thrust, body_rates, camera_poses, sample_poses, yaw_along
from agent.feasibility import GRAVITY_W
from agent.geometry import unskew
from agent.primitives import MinJerkTrajectory
from protocol.errors import InputError
from protocol.messages import YawPolicy


def _batch(rng, n=12):
    return MinJerkTrajectory.from_boundary(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                                           rng.normal(size=(n, 3)) * 3, rng.uniform(0.8, 3.0, n))


@pytest.mark.parametrize("policy", list(YawPolicy))
def test_sampled_frame_equals_the_vector_construction(rng, policy):
    traj = _batch(rng)
    t = traj.duration_s[:, None] * np.linspace(0.05, 1.0, 9)
    poses = sample_poses(traj, t, policy, 0.4, 0.2)
    psi, psi_dot = yaw_along(traj, t, policy, 0.4, 0.2)
    R, R_dot = attitude_from_thrust(traj.acceleration(t) - GRAVITY_W, psi, traj.jerk(t), psi_dot)
    np.testing.assert_allclose(poses.R_W_B, R, atol=1e-13)
    np.testing.assert_allclose(poses.omega_B, body_rates(R, R_dot), atol=1e-10)
    np.testing.assert_allclose(poses.yaw_rad, psi)
    # Rotations are orthonormal and right-handed.
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize("policy", list(YawPolicy))
def test_body_rates_by_finite_differences(rng, policy):
    traj = _batch(rng, n=6)
    t = traj.duration_s[:, None] * np.array([0.2, 0.5, 0.8])
    h = 1e-6
    poses = sample_poses(traj, t, policy, -0.3, 0.05)
    plus, minus = (sample_poses(traj, t + s, policy, -0.3, 0.05).R_W_B for s in (h, -h))
    R_dot = (plus - minus) / (2 * h)
    np.testing.assert_allclose(poses.omega_B, unskew(np.swapaxes(poses.R_W_B, -1, -2) @ R_dot), atol=2e-5)


def test_clamped_sampling_holds_after_the_end(rng):
    traj = _batch(rng, n=3)
    T = traj.duration_s[:, None]
    t = T * np.array([-0.2, 0.5, 1.0, 1.5])
    poses = sample_poses(traj, t, YawPolicy.VELOCITY, 0.1, clamped=True)
    np.testing.assert_allclose(poses.p_W, traj.sample_clamped(t)[0])
    np.testing.assert_allclose(poses.v_W[:, 3], 0.0)
    np.testing.assert_allclose(poses.omega_B[:, 3], 0.0, atol=1e-12)  # at rest, hovering: no rates
    np.testing.assert_allclose(poses.R_W_B[:, 3, :, 2], np.broadcast_to([0, 0, 1.0], (3, 3)), atol=1e-12)
    np.testing.assert_allclose(poses.yaw_rad[:, 3], poses.yaw_rad[:, 2])  # the heading at the end is held
    np.testing.assert_allclose(poses.p_W[:, 0], traj.p0)


def test_derivatives_in_one_pass(rng):
    traj = _batch(rng)
    t = traj.duration_s[:, None] * np.linspace(0.0, 1.2, 7)
    got = traj.derivatives(t, 4)
    for order, (value, f) in enumerate(zip(got, (traj.position, traj.velocity, traj.acceleration, traj.jerk,
                                                 traj.snap), strict=True)):
        np.testing.assert_allclose(value, f(t), rtol=1e-12, atol=1e-12, err_msg=str(order))
    # Scalar and shared times.
    np.testing.assert_allclose(traj.derivatives(0.0, 1)[1], traj.v0)
    C = traj.power_coefficients(2)
    assert C.shape == (traj.n, 4, 3)
    np.testing.assert_allclose(C[:, 0], traj.a0)
    np.testing.assert_allclose(C[:, 3], traj.alpha / 6.0)
    with pytest.raises(InputError, match="order"):
        traj.power_coefficients(6)


def test_camera_poses_equal_clamped_sample_poses(rng):
    from agent.camera import CameraConfig

    traj = _batch(rng, n=1)
    T_B_C = CameraConfig(pitch_down_rad=0.2).T_B_C
    t = traj.duration_s[:, None] * np.linspace(-0.3, 1.6, 25)[None, :]
    for policy in YawPolicy:
        want = sample_poses(traj, t, policy, 0.7, 0.3, clamped=True).T_W_C(T_B_C)
        np.testing.assert_allclose(camera_poses(traj, t, policy, 0.7, T_B_C, 0.3), want, atol=1e-12)
