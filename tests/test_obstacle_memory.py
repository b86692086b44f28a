"""The obstacle memory: newest point per voxel, horizon, near range, frames."""

from __future__ import annotations

import numpy as np

from agent.camera import CameraConfig
from agent.collision import surface_points_C
from agent.geometry import make_transform, rot_z
from agent.obstacle_memory import ObstacleMemory, ObstacleMemoryConfig, newest_per_key, voxel_keys
from protocol.messages import DepthImage

CAM = CameraConfig()
S = 1_000_000_000
_RNG = np.random.default_rng(3)


def _wall_image(distance_m: float, stamp_ns: int) -> DepthImage:
    small = CAM.scaled(64, 48)
    return DepthImage(agent="a", seq=stamp_ns // S, stamp_ns=stamp_ns, fx_px=small.fx_px, fy_px=small.fy_px,
                      cx_px=small.cx_px, cy_px=small.cy_px, max_range_m=10.0, T_B_C=CAM.T_B_C,
                      depth_m=np.full((48, 64), distance_m, np.float32))


def test_voxel_keys_and_newest_entry_per_key():
    p = np.array([[0.01, 0.02, 0.03], [0.09, 0.01, 0.05], [0.11, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    k = voxel_keys(p, 0.1)
    assert k[0] == k[1] and len(set(k.tolist())) == 3
    keep = newest_per_key(k, np.array([5, 7, 1, 1]))
    assert sorted(keep.tolist()) == [1, 2, 3]


def test_voxel_keys_are_equal_exactly_for_points_in_the_same_voxel():
    pts = _RNG.uniform(-3.0, 3.0, (400, 3))
    pts[200:] = pts[:200] + _RNG.uniform(-0.2, 0.2, (200, 3))  # many pairs in the same or a nearby voxel
    keys = voxel_keys(pts, 0.5)
    cells = [tuple(np.floor(p / 0.5).astype(int)) for p in pts]
    for i in range(0, 400, 7):
        for j in range(400):
            assert (keys[i] == keys[j]) == (cells[i] == cells[j])


def test_newest_per_voxel_equals_a_plain_loop():
    keys = _RNG.integers(0, 30, 200)
    stamps = _RNG.integers(0, 10, 200)
    newest: dict[int, int] = {}
    for i, (k, s) in enumerate(zip(keys, stamps, strict=True)):
        if k not in newest or s >= stamps[newest[k]]:
            newest[k] = i
    got = newest_per_key(keys, stamps)
    assert sorted(got.tolist()) == sorted(newest.values())
    assert np.all(np.diff(keys[got]) > 0)  # one per key, in key order


def test_memory_keeps_near_surfaces_in_v_and_forgets_them_after_the_horizon():
    mem = ObstacleMemory(ObstacleMemoryConfig(horizon_s=1.0, near_range_m=4.0, voxel_m=0.1))
    T_V_B = make_transform(rot_z(0.3), [1.0, 2.0, 1.5])
    mem.add(_wall_image(2.0, 1 * S), T_V_B)
    mem.add(_wall_image(6.0, 1 * S), T_V_B)  # beyond the near range: not remembered
    n = len(mem)
    assert 0 < n <= 64 * 48
    pts = mem.points_W(int(1.5 * S), np.eye(4))
    # every point lies on the wall 2 m ahead of the camera, at most ~2.7 m from it (image corners)
    cam = (T_V_B @ CAM.T_B_C)
    d_axis = (pts - cam[:3, 3]) @ cam[:3, 2]
    np.testing.assert_allclose(d_axis, 2.0, atol=1e-6)
    # W through a correction: the same points moved rigidly
    T_W_V = make_transform(rot_z(-0.2), [0.5, 0.0, 0.0])
    moved = mem.points_W(int(1.5 * S), T_W_V)
    np.testing.assert_allclose(moved, pts @ T_W_V[:3, :3].T + T_W_V[:3, 3])
    # seeing the same wall again does not grow the memory (one point per voxel, the newest)
    mem.add(_wall_image(2.0, int(1.8 * S)), T_V_B)
    assert len(mem) == n
    assert len(mem.points_W(int(2.5 * S), np.eye(4))) == n  # refreshed at 1.8 s: still remembered
    assert len(mem.points_W(int(3.0 * S), np.eye(4))) == 0  # forgotten after the horizon


def test_disabled_memory_stays_empty():
    mem = ObstacleMemory(ObstacleMemoryConfig(horizon_s=0.0))
    mem.add(_wall_image(2.0, S), np.eye(4))
    assert len(mem) == 0 and mem.points_W(S, np.eye(4)).shape == (0, 3)



def _as_set(mem: ObstacleMemory) -> set:
    return {(int(k), int(s), tuple(np.round(p, 12)))
            for k, s, p in zip(mem._keys, mem._stamps, mem._points_V, strict=True)}


def test_in_order_merge_equals_the_general_newest_per_voxel_merge():
    """Images in time order take a shortcut; it must keep exactly what the general merge keeps."""
    rng = np.random.default_rng(4)
    mem = ObstacleMemory(ObstacleMemoryConfig(horizon_s=10.0, near_range_m=6.0, voxel_m=0.1))
    for k, stamp in enumerate([1, 2, 2, 3, 5, 4, 6]):  # a repeated stamp (ties: the later image) and a late one
        T_V_C = make_transform(rot_z(0.2 * k), rng.normal(0.0, 0.1, 3)) @ CAM.T_B_C
        img = _wall_image(float(rng.uniform(1.5, 3.0)), stamp * S)
        p_C = surface_points_C(img.depth_m, img.fx_px, img.fy_px, img.cx_px, img.cy_px, img.max_range_m)
        p_V = p_C @ T_V_C[:3, :3].T + T_V_C[:3, 3]
        keys = np.concatenate([mem._keys, voxel_keys(p_V, 0.1)])
        stamps = np.concatenate([mem._stamps, np.full(len(p_V), stamp * S, np.int64)])
        points = np.concatenate([mem._points_V, p_V])
        keep = newest_per_key(keys, stamps)
        expected = {(int(a), int(b), tuple(np.round(c, 12))) for a, b, c in zip(keys[keep], stamps[keep], points[keep],
                                                                               strict=True)}
        mem.add(img, T_V_C @ np.linalg.inv(CAM.T_B_C))
        assert _as_set(mem) == expected
        assert np.all(np.diff(mem._stamps) >= 0)  # kept in time order


def test_the_cap_drops_the_oldest_cubes():
    mem = ObstacleMemory(ObstacleMemoryConfig(horizon_s=10.0, near_range_m=6.0, voxel_m=0.1, max_points=500))
    mem.add(_wall_image(2.0, 1 * S), np.eye(4))
    mem.add(_wall_image(3.0, 2 * S), np.eye(4))
    assert len(mem) == 500 and np.all(mem._stamps == 2 * S)


def _random_scene_image(rng: np.random.Generator, stamp_ns: int) -> DepthImage:
    """A rough depth image: planes at random depths, no-return pixels (max range, 0)."""
    small = CAM.scaled(64, 48)
    d = rng.uniform(0.5, 9.0) + rng.normal(0.0, 0.3, (48, 64)).cumsum(axis=1) * 0.05
    d[rng.random((48, 64)) < 0.1] = 10.0
    d[0, :2] = 0.0
    return DepthImage(agent="a", seq=stamp_ns, stamp_ns=stamp_ns, fx_px=small.fx_px, fy_px=small.fy_px,
                      cx_px=small.cx_px, cy_px=small.cy_px, max_range_m=10.0, T_B_C=CAM.T_B_C,
                      depth_m=d.astype(np.float32))


def test_compiled_memory_equals_the_numpy_path_bit_for_bit():
    """The kernels (agent.obstacle_memory_kernel) give the same cubes, stamps and points as numpy,
    over a flight-like sequence: slow motion (cubes seen again), a late image, the cap reached."""
    import pytest

    from agent.obstacle_memory_kernel import merge_in_order

    if merge_in_order is None:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(5)
    cfg = ObstacleMemoryConfig(horizon_s=3.0, near_range_m=4.0, voxel_m=0.1, max_points=3000)
    fast, ref = ObstacleMemory(cfg), ObstacleMemory(cfg, compiled=False)
    assert fast.compiled and not ref.compiled
    stamp = S
    for step in range(60):
        stamp += S // 10 if step != 30 else -S // 20  # one image arrives late (the general merge)
        T_V_B = make_transform(rot_z(0.02 * step), [0.05 * step, 0.01 * step, 1.5])
        img = _random_scene_image(rng, stamp)
        fast.add(img, T_V_B)
        ref.add(img, T_V_B)
        for a, b in ((fast._keys, ref._keys), (fast._stamps, ref._stamps), (fast._points_V, ref._points_V)):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    assert len(ref) == cfg.max_points  # the cap was exercised
