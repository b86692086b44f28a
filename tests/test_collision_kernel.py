"""The compiled collision kernels (agent.collision_kernel) equal the numpy reference exactly.

Each check runs the public function of :mod:`agent.collision` twice, with the kernels and
with the numpy code (``USE_KERNELS`` off), on many random cases, and asks for identical
results: booleans, counts and distances bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

import agent.collision as col
from agent.camera import CameraConfig
from agent.geometry import make_transform, rot_z
from agent.information import camera_point
from agent.jit import HAVE_NUMBA
from agent.point_grid import PointGrid
from agent.primitives import MinJerkTrajectory
from launch_scripts.planner_scenes import render_depth

_LIFT = np.array([0.0, 0.0, 1.5])
pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the kernels need numba")


def _both(monkeypatch, fn, *args, **kwargs):
    """``(kernel result, numpy result)`` of ``fn``."""
    monkeypatch.setattr(col, "USE_KERNELS", True)
    got = fn(*args, **kwargs)
    monkeypatch.setattr(col, "USE_KERNELS", False)
    want = fn(*args, **kwargs)
    monkeypatch.setattr(col, "USE_KERNELS", True)
    return got, want


def _assert_same(got, want):
    got, want = (got, want) if isinstance(got, tuple) else ((got,), (want,))
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        g, w = np.asarray(g), np.asarray(w)
        assert g.shape == w.shape and g.dtype.kind == w.dtype.kind
        np.testing.assert_array_equal(g, w)  # exact (NaN equal to NaN)


def _random_trajs(rng, n, spread=3.0):
    """``n`` random quintics: random start state, end position, end velocity and duration."""
    p0 = rng.uniform(-1, 1, (n, 3)) + _LIFT
    pf = p0 + rng.uniform(-spread, spread, (n, 3))
    return MinJerkTrajectory.from_boundary(p0, rng.normal(0, 1, (n, 3)), rng.normal(0, 2, (n, 3)), pf,
                                           rng.uniform(0.2, 4.0, n), vf=rng.normal(0, 1, (n, 3)),
                                           af=np.zeros((n, 3)))


def _random_view(rng):
    """A random depth view: random size (some wider than the min table's limit, so pooled),
    intrinsics, pose, and an image of smooth depth with holes (0) and missing returns (inf)."""
    w = int(rng.choice([16, 40, 64, 161, 320]))
    h = int(rng.integers(8, 3 * w // 4 + 9))
    f = rng.uniform(0.4, 1.2) * w
    yy, xx = np.mgrid[0:h, 0:w]
    depth = rng.uniform(0.5, 6.0) + rng.uniform(-2, 2) * xx / w + rng.uniform(-1, 1) * yy / h
    depth = np.maximum(depth + rng.normal(0, 0.3, (h, w)), 0.05)
    depth[rng.random((h, w)) < 0.05] = np.inf
    depth[rng.random((h, w)) < 0.02] = 0.0
    dtype = np.float32 if rng.random() < 0.5 else np.float64
    R = rot_z(rng.uniform(-np.pi, np.pi)) @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_W_C = make_transform(R, rng.uniform(-1, 1, 3) + _LIFT)
    return col.DepthView(depth.astype(dtype), f, f * rng.uniform(0.9, 1.1), rng.uniform(0.3, 0.7) * w,
                         rng.uniform(0.3, 0.7) * h, T_W_C, 10.0)


def test_norm_and_camera_frame_sum_left_to_right():
    """The kernels' sums are numpy's: ``np.linalg.norm(axis=1)`` and ``camera_point`` (einsum)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50_000, 3)) * rng.uniform(0.01, 100, (50_000, 1))
    np.testing.assert_array_equal(np.linalg.norm(x, axis=1),
                                  np.sqrt((x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]) + x[:, 2] * x[:, 2]))
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T = make_transform(R, rng.normal(size=3))
    d = x - T[:3, 3]
    want = np.stack([(R[0, i] * d[:, 0] + R[1, i] * d[:, 1]) + R[2, i] * d[:, 2] for i in range(3)], axis=1)
    np.testing.assert_array_equal(camera_point(x, T), want)


def test_path_samples(monkeypatch):
    rng = np.random.default_rng(1)
    for _ in range(40):
        traj = _random_trajs(rng, int(rng.integers(1, 30)))
        spacing = float(rng.choice([0.02, 0.1, 0.37, 1.0, 5.0]))
        _assert_same(*_both(monkeypatch, col.path_samples, traj, spacing))
        bound = col.peak_speed(traj) * rng.uniform(1.0, 2.0, traj.n)
        _assert_same(*_both(monkeypatch, col.path_samples, traj, spacing, bound))


@pytest.mark.parametrize("seed", range(4))
def test_view_verdict(monkeypatch, seed):
    rng = np.random.default_rng(10 + seed)
    seen = np.zeros(3, dtype=int)  # free, blocked, neither
    for _ in range(25):
        view = _random_view(rng)
        # Points around the camera, many in front of it and near the image's surfaces.
        ray = rng.normal(0, 1, (3000, 3)) * [0.4, 0.3, 0.0] + [0.0, 0.0, 1.0]
        p_C = ray / ray[:, 2:] * rng.uniform(-0.5, 5.0, (3000, 1))
        p_C[:200] = rng.normal(0, 3, (200, 3))
        pts = p_C @ view.T_W_C[:3, :3].T + view.T_W_C[:3, 3]
        for radius, margin in ((0.25, 0.15), (0.3, np.float64(0.23)), (0.1, 0.0)):
            clearance = radius + margin  # a numpy float64 margin makes numpy subtract in float64
            got, want = _both(monkeypatch, col._view_verdict, view, pts, radius, clearance)
            _assert_same(got, want)
            seen += [want[0].sum(), want[1].sum(), (~want[0] & ~want[1]).sum()]
    assert (seen > 1000).all(), seen


def test_static_free_with_past_views_and_memory(monkeypatch):
    rng = np.random.default_rng(20)
    cam = CameraConfig()
    for k in range(30):
        boxes = [(c - s, c + s) for c, s in zip(rng.uniform([1, -3, 0], [6, 3, 2], (3, 3)),
                                                 rng.uniform(0.2, 1.0, (3, 3)), strict=True)]
        p0 = np.array([0.0, 0.0, 1.5])
        T_W_B = make_transform(rot_z(rng.uniform(-0.5, 0.5)), p0)
        now = render_depth([((0, 0, 0), (0, 0, 1))], boxes, T_W_B @ cam.T_B_C, cam)
        past = tuple(render_depth([((0, 0, 0), (0, 0, 1))], boxes, make_transform(rot_z(yaw), p0 - [1, 0, 0])
                                  @ cam.T_B_C, cam) for yaw in rng.uniform(-2, 2, 2))
        ends = p0 + rng.uniform([-2, -4, -1], [8, 4, 1], (60, 3))
        traj = MinJerkTrajectory.from_boundary(p0, [1.0, 0, 0], [0, 0, 0], ends, rng.uniform(0.5, 4.0, 60),
                                               vf=np.zeros((60, 3)), af=np.zeros((60, 3)))
        memory = PointGrid(np.concatenate([rng.uniform(lo, hi, (200, 3)) for lo, hi in boxes]))
        kw = dict(vehicle_radius_m=0.25, depth_margin_m=0.15 if k % 2 else np.float64(0.2),
                  start_free_radius_m=0.4, start_self_radius_m=0.1, spacing_m=0.1)
        for extra in ({}, {"past": past}, {"past": past, "remembered": memory}):
            _assert_same(*_both(monkeypatch, col.static_free, traj, now, p0, **kw, **extra))


def _neighbour(rng):
    return _random_trajs(rng, 1, spread=4.0)


@pytest.mark.parametrize("seed", range(4))
def test_neighbour_separation(monkeypatch, seed):
    rng = np.random.default_rng(30 + seed)
    for _ in range(40):
        traj = _random_trajs(rng, int(rng.integers(1, 25)))
        nb = _neighbour(rng)
        spacing = float(rng.choice([0.05, 0.1, 1.0]))
        for start in (0.0, -0.3, 1.7, -5.0, rng.uniform(-3, 3, traj.n)):
            _assert_same(*_both(monkeypatch, col.neighbour_separation, traj, nb, start, spacing))
            speeds = col.peak_speed(traj) * rng.uniform(1.0, 1.5, traj.n)
            _assert_same(*_both(monkeypatch, col.neighbour_separation, traj, nb, start, spacing, speeds,
                                float(rng.uniform(0.5, 3.0))))


@pytest.mark.parametrize("seed", range(4))
def test_inter_agent_clear(monkeypatch, seed):
    rng = np.random.default_rng(40 + seed)
    for _ in range(30):
        traj = _random_trajs(rng, int(rng.integers(1, 40)))
        nbs = []
        for j in range(int(rng.integers(1, 8))):
            nb = _neighbour(rng)
            start = float(rng.uniform(-2, 1))
            form = j % 4
            nbs.append((nb, start) if form == 0 else (nb, start, None) if form == 1
                       else (nb, start, float(col.peak_speed(nb)[0]) * 1.1) if form == 2
                       else (nb, start, None, float(rng.uniform(0.3, 2.0))))
        d_safe = float(rng.uniform(0.3, 2.5))
        t0 = rng.uniform(0.0, 3.0, traj.n) if rng.random() < 0.5 else None
        got, want = _both(monkeypatch, col.inter_agent_clear, traj, nbs, d_safe, 0.1, t0_s=t0)
        _assert_same(got, want)


def test_inter_agent_cases_include_both_outcomes(monkeypatch):
    """The random cases of test_inter_agent_clear pass and fail candidates (not vacuous)."""
    rng = np.random.default_rng(50)
    traj = _random_trajs(rng, 200)
    nbs = [(_neighbour(rng), -0.2), (_neighbour(rng), 0.5, None, 1.0)]
    got, want = _both(monkeypatch, col.inter_agent_clear, traj, nbs, 0.8, 0.1)
    _assert_same(got, want)
    assert 0 < want.sum() < want.size
