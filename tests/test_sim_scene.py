"""Ray casting, distances and ground height of the obstacle primitives, against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from sim_world.scene import Box, Cylinder, HeightField, Scene, candidates_from_groups


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_box_hits_misses_and_starts_inside():
    s = Scene([Box("b", (0.0, 0.0, 1.0), (2.0, 2.0, 2.0))])
    o = np.array([[-5.0, 0.0, 1.0], [-5.0, 3.0, 1.0], [0.0, 0.0, 1.0], [-5.0, 0.999, 1.0], [-5.0, 1.001, 1.0],
                  [-5.0, 0.5, 1.0], [-2.0, -2.0, 1.0]])
    d = unit([[1, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0]])
    t = s.cast(o, d, 100.0)
    assert t[0] == pytest.approx(4.0)
    assert t[1] == np.inf  # passes beside it (axis-parallel ray outside the y slab)
    assert t[2] == 0.0  # starts inside the solid
    assert t[3] == pytest.approx(4.0)  # just inside the y = 1 face
    assert t[4] == np.inf  # just outside it
    assert t[5] == np.inf  # the diagonal reaches x = -1 at y = 4.5: beside the box
    assert t[6] == pytest.approx(math.sqrt(2.0))  # the diagonal through the (-1, -1) edge
    assert s.cast(o[:1], d[:1], 3.9)[0] == np.inf  # beyond max_t


def test_oriented_box_corner_first():
    s = Scene([Box("b", (0.0, 0.0, 0.0), (2.0, 2.0, 2.0), rpy_rad=(0.0, 0.0, math.pi / 4))])
    t = s.cast([[-5.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 100.0)
    assert t[0] == pytest.approx(5.0 - math.sqrt(2.0))
    # Tilted about x by 90 deg the box is the same; about y by 45 deg the x-ray meets an edge.
    s2 = Scene([Box("b", (0.0, 0.0, 0.0), (2.0, 2.0, 2.0), rpy_rad=(0.0, math.pi / 4, 0.0))])
    assert s2.cast([[-5.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 100.0)[0] == pytest.approx(5.0 - math.sqrt(2.0))


def test_enclosure_walls_floor_and_ceiling_from_inside():
    room = Scene([Box("room", (0.0, 0.0, 1.5), (12.0, 10.0, 3.0), inverted=True, ground=True)])
    o = np.tile([1.0, -2.0, 1.0], (5, 1))
    d = unit([[1, 0, 0], [0, -1, 0], [0, 0, -1], [0, 0, 1], [1, 1, 0]])
    t = room.cast(o, d, 100.0)
    np.testing.assert_allclose(t[:4], [5.0, 3.0, 1.0, 2.0])
    assert t[4] == pytest.approx(5.0 * math.sqrt(2.0))  # to x = 6 (y reaches 3 < 5)
    assert room.cast([[20.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]], 100.0)[0] == 0.0  # outside is solid


def test_cylinder_side_caps_and_miss():
    s = Scene(cylinders=[Cylinder("c", (2.0, 0.0), 0.5, 0.0, 3.0)])
    o = np.array([[-2.0, 0.0, 1.0], [2.0, 0.1, 5.0], [2.0, 0.0, -2.0], [-2.0, 0.6, 1.0], [-2.0, 0.0, 4.0],
                  [2.0, 0.0, 1.0]])
    d = unit([[1, 0, 0], [0, 0, -1], [0, 0, 1], [1, 0, 0], [1, 0, 0], [1, 0, 0]])
    t = s.cast(o, d, 100.0)
    assert t[0] == pytest.approx(3.5)
    assert t[1] == pytest.approx(2.0)  # top cap
    assert t[2] == pytest.approx(2.0)  # bottom cap
    assert t[3] == np.inf  # passes 0.6 m from the axis
    assert t[4] == np.inf  # above it
    assert t[5] == 0.0  # inside
    # Oblique rays against the quadric solved independently.
    rng = np.random.default_rng(3)
    o = np.column_stack([rng.uniform(-3, -1, 200), rng.uniform(-1, 1, 200), rng.uniform(0.5, 2.5, 200)])
    d = unit(np.column_stack([np.ones(200), rng.uniform(-0.3, 0.3, 200), rng.uniform(-0.2, 0.2, 200)]))
    t = s.cast(o, d, 100.0)
    for oi, di, ti in zip(o, d, t, strict=True):
        a = di[0] ** 2 + di[1] ** 2
        b = 2 * ((oi[0] - 2.0) * di[0] + oi[1] * di[1])
        c = (oi[0] - 2.0) ** 2 + oi[1] ** 2 - 0.25
        disc = b * b - 4 * a * c
        if disc < 0:
            assert ti == np.inf
            continue
        t_side = (-b - math.sqrt(disc)) / (2 * a)
        z = oi[2] + t_side * di[2]
        if 0.0 <= z <= 3.0:
            assert ti == pytest.approx(t_side, abs=1e-9)


def test_planar_height_field_matches_the_plane_intersection():
    # Bilinear interpolation of a plane is the plane itself: z = 0.2 + 0.1 x - 0.05 y.
    x = np.arange(0.0, 20.5, 0.5) - 10.0
    X, Y = np.meshgrid(x, x)
    hf = HeightField("t", (-10.0, -10.0), 0.5, 0.2 + 0.1 * X - 0.05 * Y)
    assert hf.lipschitz == pytest.approx(math.hypot(0.1, 0.05))
    s = Scene(heightfield=hf)
    rng = np.random.default_rng(0)
    n = 500
    o = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(1.5, 3.0, n)])
    d = unit(np.column_stack([rng.normal(size=n), rng.normal(size=n), -np.abs(rng.normal(size=n)) - 0.02]))
    t = s.cast(o, d, 30.0)
    t_exact = (o[:, 2] - 0.2 - 0.1 * o[:, 0] + 0.05 * o[:, 1]) / (0.1 * d[:, 0] - 0.05 * d[:, 1] - d[:, 2])
    inside = np.abs(o[:, :2] + t_exact[:, None] * d[:, :2]).max(axis=1) <= 10.0
    inside &= t_exact <= 30.0
    assert inside.sum() > 300
    np.testing.assert_allclose(t[inside], t_exact[inside], atol=2e-2)  # 1 mm gap: grazing rays err more
    steep = inside & (np.abs(d[:, 2]) > 0.3)
    np.testing.assert_allclose(t[steep], t_exact[steep], atol=4e-3)
    assert np.all(np.isinf(t[~inside & (t_exact > 30.0)]))


def test_wavy_height_field_first_crossing_matches_a_root_finder():
    x = np.arange(0.0, 30.5, 0.5) - 15.0
    X, Y = np.meshgrid(x, x)
    hf = HeightField("t", (-15.0, -15.0), 0.5, 0.5 * np.sin(0.7 * X) * np.cos(0.5 * Y))
    s = Scene(heightfield=hf)
    rng = np.random.default_rng(1)
    n = 60
    o = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), np.full(n, 1.5)])
    d = unit(np.column_stack([rng.normal(size=n), rng.normal(size=n), rng.uniform(-0.6, -0.1, n)]))
    t = s.cast(o, d, 20.0)
    for oi, di, ti in zip(o, d, t, strict=True):
        def gap(tt, oi=oi, di=di):
            p = oi + tt * di
            return p[2] - hf.height(p[None, :2])[0]
        ts = np.linspace(0, 20.0, 4001)  # dense scan for the first sign change, then a root finder
        g = oi[2] + ts * di[2] - hf.height(oi[:2] + ts[:, None] * di[:2])
        inside = np.abs(oi[:2] + ts[:, None] * di[:2]).max(axis=1) <= 15.0  # no terrain outside the grid
        k = np.flatnonzero((g <= 0) & inside)
        if k.size == 0:
            assert ti == np.inf
            continue
        root = brentq(gap, ts[k[0] - 1], ts[k[0]])
        # The tracer stops at the first point within 1 mm of the surface: never past the crossing,
        # and before it by at most 1 mm over the rate at which the gap closes there.
        assert ti <= root + 1e-3
        assert gap(ti) <= 1e-3 + 1e-9
        closing = abs(gap(root + 1e-4) - gap(root - 1e-4)) / 2e-4
        assert ti == pytest.approx(root, abs=1.5e-3 / closing + 1e-3)


def test_culling_does_not_change_the_result_and_batch_equals_loop():
    rng = np.random.default_rng(5)
    boxes = [Box(f"b{i}", tuple(rng.uniform(-6, 6, 3)), tuple(rng.uniform(0.3, 2, 3)),
                 rpy_rad=tuple(rng.uniform(-1, 1, 3))) for i in range(6)]
    cyls = [Cylinder(f"c{i}", tuple(rng.uniform(-6, 6, 2)), 0.4, -1.0, 3.0) for i in range(4)]
    x = np.arange(0.0, 30.5, 0.5) - 15.0
    X, _ = np.meshgrid(x, x)
    scene = Scene(boxes, cyls, HeightField("t", (-15.0, -15.0), 0.5, 0.3 * np.sin(0.4 * X) - 1.5))
    G, R = 5, 300
    origins = rng.uniform(-4, 4, (G, 3))
    axes = unit(rng.normal(size=(G, 3)))
    d = unit(axes[:, None, :] + 0.6 * rng.normal(size=(G, R, 3))).reshape(-1, 3)
    o = np.repeat(origins, R, axis=0)
    groups = np.repeat(np.arange(G), R)
    half = max(np.arccos(np.clip(np.einsum("ij,ij->i", d, axes[groups]), -1, 1)))
    relevant = scene.relevant_for_cameras(origins, axes, half, 8.0)
    assert not relevant.all()  # the culling does cull something here
    t_all, id_all = scene.cast(o, d, 8.0, return_ids=True)
    t_cull, id_cull = scene.cast(o, d, 8.0, groups=groups, relevant=relevant, return_ids=True)
    t_cand = scene.cast(o, d, 8.0, candidates=candidates_from_groups(groups, relevant))
    np.testing.assert_array_equal(t_all, t_cull)
    np.testing.assert_array_equal(id_all, id_cull)
    np.testing.assert_array_equal(t_all, t_cand)
    loop = np.array([scene.cast(o[k:k + 1], d[k:k + 1], 8.0)[0] for k in range(0, len(o), 7)])
    np.testing.assert_array_equal(loop, t_all[::7])


def test_signed_distance_and_ground_height():
    room = Box("room", (0.0, 0.0, 1.5), (12.0, 10.0, 3.0), inverted=True, ground=True)
    block = Box("block", (0.0, 0.0, 1.5), (2.0, 2.0, 3.0))
    pillar = Cylinder("p", (4.0, 3.0), 0.5, 0.0, 3.0)
    s = Scene([room, block], [pillar])
    pts = np.array([[-4.0, 0.0, 0.1], [2.0, 0.0, 1.0], [0.0, 0.0, 1.0], [4.0, 3.0, 1.0], [4.0, 1.5, 1.0]])
    d = s.signed_distance(pts)
    # Floor of the room is ground: the first point is 2 m from the west wall, 3 m from the block.
    np.testing.assert_allclose(d, [2.0, 1.0, -1.0, -0.5, 1.0])
    assert s.signed_distance(pts[:1], include_ground=True)[0] == pytest.approx(0.1)
    np.testing.assert_allclose(s.ground_height(pts[:, :2]), 0.0)
    hf = HeightField("t", (-5.0, -5.0), 1.0, np.full((11, 11), 0.7))
    s2 = Scene([Box("floor", (0.0, 0.0, -0.05), (30.0, 30.0, 0.1), ground=True)], heightfield=hf)
    np.testing.assert_allclose(s2.ground_height(np.array([[0.0, 0.0], [10.0, 0.0], [100.0, 0.0]]), -3.0),
                               [0.7, 0.0, -3.0])


def test_relevant_for_cameras_keeps_what_is_in_the_cone_and_range():
    s = Scene([Box("ahead", (5.0, 0.0, 0.0), (1.0, 1.0, 1.0)), Box("behind", (-5.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
               Box("far", (50.0, 0.0, 0.0), (1.0, 1.0, 1.0)), Box("side", (0.0, 5.0, 0.0), (1.0, 1.0, 1.0))])
    rel = s.relevant_for_cameras(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), math.radians(50), 10.0)
    np.testing.assert_array_equal(rel[0], [True, False, False, False])


def test_signed_distance_with_a_cutoff_is_exact_below_it(rng):
    """The broad phase skips only primitives that cannot be nearer than the cutoff."""
    from sim_world.worlds import build_environment, load_world

    scene = build_environment(load_world("outdoor")).scene
    lo, hi = np.array([-10.0, -10.0, 0.0]), np.array([10.0, 10.0, 3.0])
    pts = lo + rng.random((4000, 3)) * (hi - lo)
    exact = scene.signed_distance(pts)
    for cutoff in (0.35, 1.0):
        fast = scene.signed_distance(pts, cutoff_m=cutoff)
        below = exact < cutoff
        assert below.sum() > 50
        np.testing.assert_array_equal(fast[below], exact[below])
        assert (fast[~below] >= cutoff).all()
