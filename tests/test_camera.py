"""Pinhole camera and stereo covariance against closed forms and Monte Carlo."""

from __future__ import annotations

import numpy as np

from agent.camera import CameraConfig
from agent.geometry import invert_transform, transform_points


def test_forward_camera_sees_along_body_x():
    cam = CameraConfig()
    T_C_B = invert_transform(cam.T_B_C)
    p_C = transform_points(T_C_B, np.array([[5.0, 0.0, 0.0], [5.0, 1.0, 0.0], [5.0, 0.0, 1.0]]))
    # straight ahead -> principal point; body left -> image left (u smaller); up -> v smaller
    uv = cam.project(p_C)
    np.testing.assert_allclose(uv[0], [cam.cx_px, cam.cy_px])
    assert uv[1, 0] < cam.cx_px and np.isclose(uv[1, 1], cam.cy_px)
    assert uv[2, 1] < cam.cy_px and np.isclose(uv[2, 0], cam.cx_px)
    np.testing.assert_allclose(p_C[0], [0.0, 0.0, 4.9])


def test_frustum_bounds():
    cam = CameraConfig()
    pts = np.array([[0, 0, 1.0], [0, 0, 0.1], [0, 0, 9.0], [-1.1, 0, 1.0], [0.99, 0, 1.0], [0, 0, -1.0]])
    np.testing.assert_array_equal(cam.in_frustum(pts), [True, False, False, False, True, False])


def test_scaled_keeps_field_of_view():
    cam = CameraConfig()
    small = cam.scaled(64, 48)
    p = np.array([0.7, -0.4, 3.0])
    np.testing.assert_allclose(small.project(p) / [64, 48], cam.project(p) / [640, 480])


def test_stereo_covariance_depth_grows_quadratically_and_matches_monte_carlo(rng):
    cam = CameraConfig()
    for z in (1.0, 2.0, 4.0):
        C = cam.stereo_covariance_C(np.array([0.0, 0.0, z]))
        expected = z**2 * cam.sigma_disparity_px / (cam.fx_px * cam.stereo_baseline_m)
        assert np.isclose(np.sqrt(C[2, 2]), expected)
    # Monte Carlo through the exact triangulation at small noise
    p = np.array([0.8, -0.5, 3.0])
    u, v = cam.project(p)
    d = cam.fx_px * cam.stereo_baseline_m / p[2]
    n = 200_000
    uu = u + cam.sigma_pixel_px * rng.normal(size=n)
    vv = v + cam.sigma_pixel_px * rng.normal(size=n)
    dd = d + cam.sigma_disparity_px * rng.normal(size=n)
    z = cam.fx_px * cam.stereo_baseline_m / dd
    samples = np.stack([(uu - cam.cx_px) * z / cam.fx_px, (vv - cam.cy_px) * z / cam.fy_px, z], axis=-1)
    np.testing.assert_allclose(np.cov(samples.T), cam.stereo_covariance_C(p), rtol=0.05, atol=1e-6)


def test_body_covariance_is_rotated_camera_covariance():
    cam = CameraConfig(pitch_down_rad=0.3)
    p_B = np.array([[4.0, 0.5, -0.2]])
    R = cam.T_B_C[:3, :3]
    p_C = (p_B - cam.T_B_C[:3, 3]) @ R
    np.testing.assert_allclose(cam.stereo_covariance_B(p_B)[0], R @ cam.stereo_covariance_C(p_C)[0] @ R.T)


def test_the_camera_pose_is_a_fresh_array_each_time():
    from agent.camera import CameraConfig

    cam = CameraConfig(pitch_down_rad=0.2)
    T = cam.T_B_C
    T[:3, 3] = 7.0  # a caller that writes into it changes nothing the configuration keeps
    assert np.array_equal(cam.T_B_C[:3, 3], [0.1, 0.0, 0.0])
    assert cam.scaled(64, 48).T_B_C.tolist() == cam.T_B_C.tolist()
