"""The compiled ray caster (sim_world.cast_kernel) against the numpy reference of sim_world.obstacles."""

import numpy as np
import pytest

from agent.camera import CameraConfig
from agent.geometry import make_transform, rot_z
from sim_world import cast_kernel
from sim_world.depth import DepthRenderer
from sim_world.obstacles import Box, Cylinder, HeightField
from sim_world.scene import Scene, SceneGround
from sim_world.visibility import relevant_primitives

pytestmark = pytest.mark.skipif(not cast_kernel.HAVE_NUMBA, reason="numba missing")


def _scene(rng) -> Scene:
    boxes = [Box("room", (0.0, 0.0, 1.0), (30.0, 30.0, 8.0), inverted=True, ground=True)]
    boxes += [Box(f"b{i}", tuple(rng.uniform(-8, 8, 3)), tuple(rng.uniform(0.3, 2, 3)),
                  rpy_rad=tuple(rng.uniform(-1, 1, 3)) if i % 2 else (0.0, 0.0, 0.0)) for i in range(6)]
    cyls = [Cylinder(f"c{i}", tuple(rng.uniform(-8, 8, 2)), 0.3, -1.0, 3.0) for i in range(4)]
    x = np.arange(0.0, 20.5, 0.5) - 10.0
    X, Y = np.meshgrid(x, x)
    return Scene(boxes, cyls, HeightField("t", (-10.0, -10.0), 0.5, 0.4 * np.sin(0.5 * X) * np.cos(0.3 * Y) - 1.0))


def _rays(rng, K):
    o = rng.uniform(-9, 9, (K, 3))
    o[:, 2] = rng.uniform(-1.5, 4.0, K)
    d = rng.normal(size=(K, 3))
    d[: K // 4, 2] = rng.uniform(-0.05, 0.0, K // 4)  # grazing the terrain: the march and bisection
    d[K // 4: K // 4 + 20] = [1.0, 0.0, 0.0]  # axis-parallel: huge reciprocals
    d[K // 4 + 20: K // 4 + 40] = [0.0, 0.0, -1.0]
    return o, d / np.linalg.norm(d, axis=1)[:, None], rng.uniform(0.5, 25.0, K)


def test_compiled_cast_equals_reference_exactly():
    rng = np.random.default_rng(11)
    scene = _scene(rng)
    o, d, lim = _rays(rng, 6000)
    t_ref, id_ref = scene.cast(o, d, lim, return_ids=True, compiled=False)
    t_jit, id_jit = scene.cast(o, d, lim, return_ids=True, compiled=True)
    assert np.isfinite(t_ref).sum() > 1000 and (id_ref == scene.n_primitives - 1).sum() > 100
    np.testing.assert_array_equal(t_jit, t_ref)
    np.testing.assert_array_equal(id_jit, id_ref)
    # Culled by groups: the same as the reference's candidate lists, and a batch equals a loop.
    groups = rng.integers(0, 3, len(o))
    relevant = rng.random((3, scene.n_primitives)) < 0.6
    t_g = scene.cast(o, d, lim, groups=groups, relevant=relevant, compiled=True)
    np.testing.assert_array_equal(t_g, scene.cast(o, d, lim, groups=groups, relevant=relevant, compiled=False))
    loop = [scene.cast(o[k:k + 1], d[k:k + 1], lim[k:k + 1], groups=np.zeros(1, int),
                       relevant=relevant[groups[k]][None], compiled=True)[0] for k in range(0, len(o), 37)]
    np.testing.assert_array_equal(loop, t_g[::37])


def test_compiled_depth_images_equal_reference():
    rng = np.random.default_rng(4)
    scene = _scene(rng)
    renderer = DepthRenderer(CameraConfig())
    T_W_B = make_transform(rot_z(rng.uniform(-3, 3, 5)), np.column_stack([rng.uniform(-6, 6, (5, 2)),
                                                                          rng.uniform(0.5, 3, 5)]))
    T_W_C = T_W_B @ CameraConfig().T_B_C
    ref = renderer.render(scene, T_W_C, compiled=False)
    np.testing.assert_array_equal(renderer.render(scene, T_W_C, compiled=True), ref)
    assert (ref < renderer.config.max_range_m).mean() > 0.5
    rects = renderer.pixel_rects(scene, T_W_C)
    assert (rects[..., 0] > rects[..., 1]).any()  # something is culled


def test_compiled_ground_height_equals_reference():
    rng = np.random.default_rng(2)
    scene = _scene(rng)
    xy = rng.uniform(-16, 16, (3000, 2))
    ground = SceneGround(scene, -3.0)
    np.testing.assert_array_equal(scene.packed.ground(xy, -3.0), ground(xy))
    assert (ground(xy) == -3.0).any()


def test_visibility_culling_mask_is_exact():
    rng = np.random.default_rng(8)
    scene = _scene(rng)
    T_W_C = make_transform(rot_z(rng.uniform(-3, 3, 4)), rng.uniform(-5, 5, (4, 3))) @ CameraConfig().T_B_C
    relevant = relevant_primitives(scene, CameraConfig(), T_W_C, 8.0)
    o, d, lim = _rays(rng, 2000)
    groups = rng.integers(0, 4, len(o))
    np.testing.assert_array_equal(scene.cast(o, d, lim, groups=groups, relevant=relevant, compiled=True),
                                  scene.cast(o, d, lim, groups=groups, relevant=relevant, compiled=False))
