"""Visibility (frustum, range, occlusion), depth images and landmark sampling against known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from agent.camera import CameraConfig
from agent.geometry import make_transform, rot_y, rot_z
from sim_world.depth import DepthConfig, DepthRenderer
from sim_world.landmarks import Texture, sample_landmarks, surface_area
from sim_world.scene import Box, Cylinder, HeightField, Scene
from sim_world.visibility import visible_landmarks, visible_landmarks_naive

CAM = CameraConfig()


def camera_at(p, yaw=0.0, pitch_down=0.0):
    """T_W_C of the default camera on a body at ``p`` with heading ``yaw`` (body pitched down)."""
    return make_transform(rot_z(yaw) @ rot_y(pitch_down), p) @ CAM.T_B_C


# --- visibility -------------------------------------------------------------------------------


def test_a_landmark_behind_a_box_is_not_visible():
    box = Box("b", (3.0, 0.0, 1.0), (1.0, 1.0, 2.0))
    T_W_C = camera_at([0.0, 0.0, 1.0])
    pts = np.array([
        [6.0, 0.0, 1.0],  # behind the box
        [2.5, 0.2, 1.2],  # on its front face
        [3.5, 0.0, 1.0],  # on its back face
        [6.0, 2.5, 1.0],  # beside it, in view
        [-3.0, 0.0, 1.0],  # behind the camera
        [9.5, 0.0, 1.0],  # beyond the depth range
        [2.0, 4.0, 1.0],  # outside the field of view
    ])
    vis = visible_landmarks(Scene([box]), CAM, T_W_C[None], pts)
    np.testing.assert_array_equal(vis.visible[0], [False, True, False, True, False, False, False])
    vis_free = visible_landmarks(Scene([]), CAM, T_W_C[None], pts)
    np.testing.assert_array_equal(vis_free.visible[0], [True, True, True, True, False, False, False])
    np.testing.assert_allclose(vis.p_C[0, 1], [-0.2, -0.2, 2.5 - 0.1])


def test_occlusion_by_cylinders_walls_and_terrain():
    tree = Cylinder("tree", (4.0, 0.0), 0.3, 0.0, 5.0)
    wall = Box("wall", (5.0, 3.0, 1.0), (0.2, 2.0, 2.0))
    hill = HeightField("t", (-10.0, -10.0), 0.5, np.fromfunction(
        lambda i, j: 2.0 * np.exp(-((j * 0.5 - 10.0 - 4.0) ** 2 + (i * 0.5 - 10.0 + 3.0) ** 2) / 2.0) - 0.5, (41, 41)))
    scene = Scene([wall], [tree], hill)
    T_W_C = camera_at([0.0, 0.0, 1.0])
    pts = np.array([[3.7, 0.0, 1.0], [4.3, 0.0, 1.0], [7.0, 0.05, 1.5], [4.9, 3.0, 1.0], [6.0, 3.5, 1.0],
                    [6.0, -3.0, 0.0], [3.0, -1.5, hill.height(np.array([[3.0, -1.5]]))[0]]])
    vis = visible_landmarks(scene, CAM, T_W_C[None], pts)
    # near side of the trunk yes, far side no, behind the trunk no, wall front yes, behind wall no,
    # behind the hill no, on the hill's near slope yes.
    np.testing.assert_array_equal(vis.visible[0], [True, False, False, True, False, False, True])


def test_vectorised_visibility_equals_the_naive_loop():
    from sim_world.worlds import load_environment

    env = load_environment("room")
    rng = np.random.default_rng(2)
    T_W_C = np.stack([camera_at([rng.uniform(-5, 5), rng.uniform(-4, 4), rng.uniform(0.5, 2.5)],
                                rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 0.3)) for _ in range(4)])
    pts = env.landmarks.positions_W[rng.choice(len(env.landmarks), 250, replace=False)]
    fast = visible_landmarks(env.scene, CAM, T_W_C, pts).visible
    np.testing.assert_array_equal(fast, visible_landmarks_naive(env.scene, CAM, T_W_C, pts))
    assert 0 < fast.sum() < fast.size


# --- depth images -----------------------------------------------------------------------------


def test_depth_of_a_wall_facing_the_camera_is_its_distance():
    wall = Box("wall", (4.1, 0.0, 1.5), (0.2, 40.0, 40.0))
    r = DepthRenderer(CAM)
    T_W_C = camera_at([0.0, 0.0, 1.5])
    img = r.render(Scene([wall]), T_W_C[None])[0]
    assert img.shape == (48, 64) and img.dtype == np.float32
    np.testing.assert_allclose(img, 4.0 - 0.1, atol=1e-5)  # z-depth, the same at every pixel


def test_depth_of_the_floor_matches_the_plane_closed_form():
    floor = Box("floor", (0.0, 0.0, -0.5), (100.0, 100.0, 1.0), ground=True)
    r = DepthRenderer(CAM, DepthConfig(max_range_m=10.0))
    h = 1.3
    T_W_C = camera_at([0.0, 0.0, h], pitch_down=0.3)
    img = r.render(Scene([floor]), T_W_C[None])[0].astype(float)
    rays_C = r.camera.ray_directions_C()
    d_W = rays_C @ T_W_C[:3, :3].T
    with np.errstate(divide="ignore"):
        t = np.where(d_W[..., 2] < 0, -T_W_C[2, 3] / d_W[..., 2], np.inf)
    z = t * rays_C[..., 2]
    expected = np.where(z <= 10.0, z, 10.0)
    np.testing.assert_allclose(img, expected, atol=1e-4)
    assert (img < 10.0).any() and (img == 10.0).any()  # both returns and "no return" pixels


def test_depth_of_a_cylinder_matches_the_quadric():
    cyl = Cylinder("c", (3.0, 0.4), 0.5, -10.0, 10.0)
    r = DepthRenderer(CAM)
    T_W_C = camera_at([0.0, 0.0, 1.0])
    img = r.render(Scene(cylinders=[cyl]), T_W_C[None])[0].astype(float)
    rays = r.camera.ray_directions_C().reshape(-1, 3)
    d = rays @ T_W_C[:3, :3].T
    o = T_W_C[:3, 3]
    ex, ey = o[0] - 3.0, o[1] - 0.4
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ex * d[:, 0] + ey * d[:, 1])
    c = ex**2 + ey**2 - 0.25
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t = np.where(disc >= 0, (-b - np.sqrt(disc)) / (2 * a), np.inf)
    expected = np.minimum(t * rays[:, 2], 10.0).reshape(img.shape)
    np.testing.assert_allclose(img, expected, atol=1e-4)
    assert (img < 10.0).sum() > 20


def test_depth_culling_equals_unculled_casting_in_a_cluttered_world():
    from sim_world.worlds import load_environment

    env = load_environment("outdoor")
    r = DepthRenderer(CAM)
    starts = env.starts(3)
    T_W_C = make_transform(rot_z(starts[:, 3]), starts[:, :3]) @ CAM.T_B_C
    img = r.render(env.scene, T_W_C)
    rays = r.camera.ray_directions_C().reshape(-1, 3)
    for i in range(3):
        d = rays @ T_W_C[i, :3, :3].T
        t = env.scene.cast(np.repeat(T_W_C[i, None, :3, 3], len(d), axis=0), d, 10.0 / rays[:, 2])
        z = np.where(np.isfinite(t), t * rays[:, 2], 10.0).reshape(48, 64)
        np.testing.assert_allclose(img[i], z, atol=1e-5)


def test_depth_images_do_not_depend_on_the_camera_count_seen_before():
    # The per-ray tables are built once per camera count; images of the same poses are the same.
    from sim_world.worlds import load_environment

    env = load_environment("room")
    starts = env.starts(3)
    T_W_C = make_transform(rot_z(starts[:, 3]), starts[:, :3]) @ CAM.T_B_C
    warm = DepthRenderer(CAM)
    for T in (T_W_C[:1], T_W_C, T_W_C[1:], T_W_C[:1]):
        assert np.array_equal(warm.render(env.scene, T), DepthRenderer(CAM).render(env.scene, T))
        assert np.array_equal(warm.render(env.scene, T), DepthRenderer(CAM).render(env.scene, T, compiled=False))


def test_depth_message_carries_the_image_intrinsics():
    r = DepthRenderer(CAM, DepthConfig(width_px=32, height_px=24, max_range_m=6.0))
    img = r.render(Scene([]), camera_at([0.0, 0.0, 1.0])[None])
    np.testing.assert_array_equal(img, 6.0)
    msg = r.message("a0", 3, 123, CAM.T_B_C, img[0])
    assert (msg.fx_px, msg.cx_px, msg.cy_px, msg.max_range_m) == (16.0, 16.0, 12.0, 6.0)
    assert msg.depth_m.shape == (24, 32)


def test_depth_noise_follows_the_stereo_law():
    wall = Box("wall", (5.0, 0.0, 1.5), (0.2, 40.0, 40.0))
    r = DepthRenderer(CAM, DepthConfig(noise_scale=1.0))
    T_W_C = np.repeat(camera_at([0.0, 0.0, 1.5])[None], 20, axis=0)
    img = r.render(Scene([wall]), T_W_C, rngs=[np.random.default_rng(i) for i in range(20)]).astype(float)
    z = 4.8  # the wall face at 4.9 m, the camera 0.1 m ahead of the body
    sigma = z**2 * CAM.sigma_disparity_px / (r.camera.fx_px * CAM.stereo_baseline_m)
    assert img.mean() == pytest.approx(z, abs=4 * sigma / math.sqrt(img.size))
    assert img.std() == pytest.approx(sigma, rel=0.03)


# --- landmarks --------------------------------------------------------------------------------


def test_landmark_counts_are_poisson_and_positions_uniform():
    box = Box("b", (0.0, 0.0, 1.0), (4.0, 2.0, 2.0))
    scene = Scene([box])
    tex = Texture("b", 10.0, faces=("+x",))
    assert surface_area(scene, tex) == pytest.approx(4.0)
    counts = [len(sample_landmarks(scene, [tex], np.random.default_rng(s))) for s in range(200)]
    # Poisson(40): mean 40 and variance 40.
    assert np.mean(counts) == pytest.approx(40.0, abs=4 * math.sqrt(40.0 / 200))
    assert np.var(counts) == pytest.approx(40.0, rel=0.35)
    lm = sample_landmarks(scene, [Texture("b", 500.0, faces=("+x",))], np.random.default_rng(0))
    np.testing.assert_allclose(lm.positions_W[:, 0], 2.0)
    np.testing.assert_allclose(lm.normals_W, np.tile([1.0, 0.0, 0.0], (len(lm), 1)))
    assert stats.kstest((lm.positions_W[:, 1] + 1.0) / 2.0, "uniform").pvalue > 1e-3
    assert stats.kstest(lm.positions_W[:, 2] / 2.0, "uniform").pvalue > 1e-3


def test_landmarks_are_seeded_and_descriptors_fixed():
    scene = Scene([Box("b", (0.0, 0.0, 1.0), (2.0, 2.0, 2.0))])
    a = sample_landmarks(scene, [Texture("b", 20.0)], np.random.default_rng(7))
    b = sample_landmarks(scene, [Texture("b", 20.0)], np.random.default_rng(7))
    c = sample_landmarks(scene, [Texture("b", 20.0)], np.random.default_rng(8))
    np.testing.assert_array_equal(a.positions_W, b.positions_W)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    assert a.descriptors.dtype == np.uint8 and a.descriptors.shape == (len(a), 32)
    assert len(a) != len(c) or not np.array_equal(a.positions_W, c.positions_W)


def test_covered_surfaces_regions_stripes_and_exact_counts():
    room = Box("room", (0.0, 0.0, 1.5), (10.0, 10.0, 3.0), inverted=True, ground=True)
    block = Box("block", (0.0, 0.0, 1.5), (2.0, 2.0, 3.0))
    scene = Scene([room, block])
    lm = sample_landmarks(scene, [Texture("room", 20.0, faces=("-z",))], np.random.default_rng(0))
    np.testing.assert_allclose(lm.positions_W[:, 2], 0.0)
    np.testing.assert_allclose(lm.normals_W, np.tile([0.0, 0.0, 1.0], (len(lm), 1)))  # into the room
    assert not np.any((np.abs(lm.positions_W[:, 0]) < 1) & (np.abs(lm.positions_W[:, 1]) < 1))  # not under the block
    clipped = sample_landmarks(scene, [Texture("room", 20.0, faces=("-z",), region_min_m=(-5, 2, -1),
                                               region_max_m=(5, 5, 1))], np.random.default_rng(0))
    assert clipped.positions_W[:, 1].min() >= 2.0
    striped = sample_landmarks(scene, [Texture("room", 50.0, faces=("+y",), stripe_axis="x", stripe_period_m=2.0,
                                               stripe_width_m=0.5)], np.random.default_rng(0))
    assert np.all(np.mod(striped.positions_W[:, 0], 2.0) < 0.5)
    exact = sample_landmarks(scene, [Texture("room", 1.0), Texture("block", 1.0)], np.random.default_rng(0),
                             count=5000)
    assert len(exact) == 5000


def test_terrain_landmarks_are_uniform_by_area():
    s = 0.5
    x = np.arange(0.0, 10.5, 0.5)
    X, _ = np.meshgrid(x, x)
    hf = HeightField("t", (0.0, 0.0), 0.5, s * X)
    scene = Scene(heightfield=hf)
    tex = Texture("t", 20.0)
    assert surface_area(scene, tex) == pytest.approx(100.0 * math.sqrt(1 + s * s), rel=1e-6)
    lm = sample_landmarks(scene, [tex], np.random.default_rng(1))
    np.testing.assert_allclose(lm.positions_W[:, 2], s * lm.positions_W[:, 0], atol=1e-9)
    assert len(lm) == pytest.approx(2000 * math.sqrt(1 + s * s), abs=5 * math.sqrt(2236))
    assert stats.kstest(lm.positions_W[:, 0] / 10.0, "uniform").pvalue > 1e-3
