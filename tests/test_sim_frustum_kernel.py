"""The compiled frustum tests equal the numpy code bit for bit (sim_world.frustum_kernel)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.camera import CameraConfig
from agent.geometry import make_transform, rot_z
from sim_world import frustum_kernel
from sim_world.depth import DepthRenderer
from sim_world.worlds import load_environment

pytestmark = pytest.mark.skipif(not frustum_kernel.HAVE_NUMBA, reason="numba missing")
CAM = CameraConfig()


def test_in_frustum_equals_the_camera_model_on_random_and_boundary_points():
    rng = np.random.default_rng(0)
    p = rng.uniform([-12, -9, -2], [12, 9, 10], (3, 20000, 3))
    # Points exactly on the image borders and depth limits, behind the camera and at z = 0.
    z = rng.choice([CAM.min_depth_m, CAM.max_depth_m, 1.0, 4.0, 0.0, -1.0], 4000)
    u = rng.choice([0.0, CAM.width_px, CAM.width_px - 1e-9, CAM.cx_px, -1e-12], 4000)
    v = rng.choice([0.0, CAM.height_px, CAM.cy_px, np.nextafter(CAM.height_px, 0)], 4000)
    edge = np.column_stack([(u - CAM.cx_px) * z / CAM.fx_px, (v - CAM.cy_px) * z / CAM.fy_px, z])
    edge[:50, :2] = 0.0  # 0 / 0 at the camera centre
    p[0, :4000] = edge
    got = frustum_kernel.in_frustum(CAM, p)
    want = CAM.in_frustum(p)
    assert got.dtype == bool and got.shape == (3, 20000)
    assert np.array_equal(got, want)
    assert want[0, :4000].any() and not want[0, :4000].all()


@pytest.mark.parametrize("world", ["room", "hallway", "outdoor"])
def test_compiled_pixel_rects_equal_the_numpy_projection(world):
    env = load_environment(world)
    r = DepthRenderer(CAM)
    rng = np.random.default_rng(4)
    lo, hi = env.scene.sphere_c.min(axis=0) - 2.0, env.scene.sphere_c.max(axis=0) + 2.0
    poses = make_transform(rot_z(rng.uniform(-np.pi, np.pi, 200)), rng.uniform(lo, hi, (200, 3)))
    # Some cameras inside or right next to a primitive (corners behind, rectangles clipped).
    poses[:20, :3, 3] = env.scene.sphere_c[rng.integers(0, env.scene.n_primitives, 20)]
    T_W_C = poses @ CAM.T_B_C
    for batch in (T_W_C[:1], T_W_C[:2], T_W_C):
        got = r.pixel_rects(env.scene, batch, compiled=True)
        want = r.pixel_rects(env.scene, batch, compiled=False)
        assert got.dtype == np.int64 and np.array_equal(got, want)
    full = r.pixel_rects(env.scene, T_W_C, compiled=False)
    seen = ~np.all(full == (1, 0, 1, 0), axis=-1)
    assert seen.any() and not seen.all()
