"""Collision checks: depth image (a box in view), start ball, image bounds; inter-agent distances."""

from __future__ import annotations

import numpy as np
import pytest

from agent.camera import CameraConfig
from agent.collision import (
    DepthView,
    inter_agent_clear,
    neighbour_distance_bound,
    neighbour_separation,
    path_samples,
    peak_speed,
    start_ball,
    static_free,
)
from agent.geometry import make_transform, rot_z
from agent.primitives import MinJerkTrajectory
from launch_scripts.planner_scenes import render_depth
from protocol.errors import InputError
from protocol.messages import DepthImage

CAM = CameraConfig()
KW = dict(vehicle_radius_m=0.25, depth_margin_m=0.15, start_free_radius_m=0.4, spacing_m=0.1)
P0 = np.array([0.0, 0.0, 1.5])


def _line_to(ends, T=2.0):
    ends = np.atleast_2d(ends)
    return MinJerkTrajectory.from_boundary(P0, [0, 0, 0], [0, 0, 0], ends, T, vf=np.zeros_like(ends),
                                           af=np.zeros_like(ends))


def _view(boxes=()):
    T_W_B = make_transform(rot_z(0.0), P0)
    return render_depth([((0, 0, 0), (0, 0, 1))], list(boxes), T_W_B @ CAM.T_B_C, CAM)


def test_box_in_view_rejects_a_path_through_it_but_not_one_beside_it():
    box = ((3.0, -0.5, 0.0), (4.0, 0.5, 3.0))  # 1 m wide pillar straight ahead, 3-4 m away
    view = _view([box])
    through = _line_to([[6.0, 0.0, 1.5]])
    short = _line_to([[2.0, 0.0, 1.5]])  # stops 1 m before the box
    beside = _line_to([[5.0, 2.0, 1.5]])  # passes 1.5 m to its left
    grazing = _line_to([[5.0, 0.85, 1.5]])  # only 0.35 m from its side: inside radius + margin
    got = static_free(MinJerkTrajectory(*[np.concatenate([getattr(t, k) for t in (through, short, beside, grazing)])
                                          for k in ("p0", "v0", "a0", "alpha", "beta", "gamma", "duration_s")]),
                      view, P0, **KW)
    assert got.tolist() == [False, True, True, False]
    # Without the box everything in view is free.
    assert static_free(through, _view(), P0, **KW)[0]


def test_no_depth_outside_image_and_start_ball():
    traj = _line_to([[3.0, 0.0, 1.5]])
    assert not static_free(traj, None, P0, **KW)[0]
    behind = _line_to([[-3.0, 0.0, 1.5]])  # leaves the image at once
    assert not static_free(behind, _view(), P0, **KW)[0]
    tiny = _line_to([[-0.2, 0.0, 1.5]])  # stays inside the start ball, but behind the camera
    assert not static_free(tiny, _view(), P0, **KW)[0]
    assert static_free(tiny, _view(), P0, **{**KW, "start_self_radius_m": 0.25})[0]
    assert not static_free(tiny, _view(), P0, **{**KW, "start_free_radius_m": 0.0})[0]


def _view_facing(yaw):
    T_W_B = make_transform(rot_z(yaw), P0)
    return render_depth([((0, 0, 0), (0, 0, 1))], [], T_W_B @ CAM.T_B_C, CAM)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_the_start_ball_frees_only_what_the_camera_looks_at_beyond_the_vehicle_itself(yaw):
    """Bearing from the vehicle's centre, relative to the camera's heading (half-angle 45 deg):
    ``(bearing, distance, free with start_self_radius_m = 0.1)``; every path stays in the ball."""
    view = _view_facing(yaw)
    cases = [(0.0, 0.35, True), (0.6, 0.35, True), (-0.75, 0.35, True),  # in view, nearer than it sees
             (0.9, 0.35, False), (-1.6, 0.3, False), (np.pi, 0.2, False),  # beside, behind: never looked
             (np.pi, 0.08, True), (2.0, 0.09, True)]  # within the vehicle's own 0.1 m: any way
    for bearing, dist, want in cases:
        a = yaw + bearing
        end = P0 + dist * np.array([np.cos(a), np.sin(a), 0.0])
        got = static_free(_line_to([end]), view, P0, **{**KW, "start_self_radius_m": 0.1})[0]
        assert got == want, (bearing, dist)
        # the point itself, through the ball alone: the same verdict, and up and down have no bearing
        assert start_ball(view, end[None], P0, 0.4, 0.1)[0] == want
    assert start_ball(view, (P0 + np.array([0, 0, 0.3]))[None], P0, 0.4, 0.1)[0]
    assert not start_ball(view, (P0 + np.array([0, 0, 0.45]))[None], P0, 0.4, 0.1)[0]


def test_depth_view_from_message_and_pooling():
    cam = CAM.scaled(320, 240)  # wider than the table limit: pooled conservatively
    depth = np.full((240, 320), 5.0, dtype=np.float32)
    depth[100:140, 150:170] = 1.0  # a small obstacle straight ahead at 1 m
    msg = DepthImage(agent="a", seq=0, stamp_ns=0, fx_px=cam.fx_px, fy_px=cam.fy_px, cx_px=cam.cx_px,
                     cy_px=cam.cy_px, max_range_m=5.0, T_B_C=CAM.T_B_C, depth_m=depth)
    view = DepthView.from_message(msg, make_transform(np.eye(3), P0))
    np.testing.assert_allclose(view.T_W_C, make_transform(np.eye(3), P0) @ CAM.T_B_C)
    assert not static_free(_line_to([[3.0, 0.0, 1.5]]), view, P0, **KW)[0]
    assert static_free(_line_to([[3.0, 0.0, 1.5]]), DepthView(np.full((240, 320), 5.0), cam.fx_px, cam.fy_px,
                                                            cam.cx_px, cam.cy_px, view.T_W_C), P0, **KW)[0]


def test_path_samples_spacing():
    traj = _line_to([[6.0, 0.0, 1.5], [1.0, 1.0, 1.5]], T=1.5)
    pts, owner = path_samples(traj, 0.1)
    for i in range(2):
        gaps = np.linalg.norm(np.diff(pts[owner == i], axis=0), axis=1)
        assert gaps.max() <= 0.1 + 1e-9


def test_inter_agent_distances():
    # Neighbour hovering 1.0 m to the side of a straight path: passes at 0.6, fails at 1.1.
    nb = MinJerkTrajectory([3.0, 1.0, 1.5], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [1.0])
    traj = _line_to([[6.0, 0.0, 1.5]])
    bound = neighbour_distance_bound(traj, nb, -0.5, 0.05)[0]
    assert 0.95 <= bound <= 1.0
    assert inter_agent_clear(traj, [(nb, -0.5)], 0.6, 0.1)[0]
    assert not inter_agent_clear(traj, [(nb, -0.5)], 1.1, 0.1)[0]
    # A per-neighbour requirement (widened by estimation uncertainty) replaces d_safe for it alone.
    assert not inter_agent_clear(traj, [(nb, -0.5, None, 1.1)], 0.6, 0.1)[0]
    assert inter_agent_clear(traj, [(nb, -0.5, None, 0.6)], 1.1, 0.1)[0]
    # A neighbour that will arrive at our end point after we stop there (held after our end).
    late = MinJerkTrajectory.from_boundary([6.0, 5.0, 1.5], [0, 0, 0], [0, 0, 0], [[6.0, 0.2, 1.5]], 2.0,
                                           vf=[[0, 0, 0]], af=[[0, 0, 0]])
    assert not inter_agent_clear(traj, [(late, 1.0)], 0.6, 0.1)[0]
    # The neighbour's trajectory starts later: before its start it waits at its initial state.
    crossing_early = MinJerkTrajectory.from_boundary([3.0, 3.0, 1.5], [0, 0, 0], [0, 0, 0], [[3.0, -3.0, 1.5]],
                                                     1.0, vf=[[0, 0, 0]], af=[[0, 0, 0]])
    assert inter_agent_clear(traj, [(crossing_early, 5.0)], 0.6, 0.1)[0]  # we are long gone
    assert not inter_agent_clear(traj, [(crossing_early, 0.5)], 0.6, 0.1)[0]


def test_interval_bound_is_tight_for_a_receding_path_and_sound():
    """The interval bound (d_i + d_i+1 - step) / 2 never exceeds the true minimum (dense check)
    and, for a path straight away from a hovering neighbour, equals the distance now."""
    nb = MinJerkTrajectory([-0.55, 0.0, 1.5], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [5.0])
    away = _line_to([[4.0, 0.0, 1.5]], T=2.0)  # from P0, straight away from the neighbour
    bound, nearest, now, end = neighbour_separation(away, nb, -0.5, 0.1)
    assert now[0] == pytest.approx(0.55) and nearest[0] == pytest.approx(0.55)
    assert end[0] == pytest.approx(4.55)  # the window ends at the neighbour's end (5 s), both at rest
    assert 0.55 - 0.05 <= bound[0] <= 0.55 + 1e-12
    tt = np.linspace(0.0, 5.0, 50001)
    dense = np.linalg.norm(away.position_clamped(tt[None]) - nb.position_clamped((tt + 0.5)[None]), axis=-1).min()
    assert bound[0] <= dense + 1e-12


def test_vehicles_already_too_close_may_move_apart_but_never_closer():
    """Inside d_safe (estimation error brought them there) every candidate fails the bound; the
    escape rule lets through the ones that do not approach, and only those."""
    p_nb = P0 + np.array([0.0, 0.55, 0.0])  # 0.55 m to the left, d_safe 0.6
    nb = MinJerkTrajectory(p_nb, [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [5.0])
    right = P0 + np.array([0.0, -3.0, 0.0])
    ahead = P0 + np.array([3.0, 0.0, 0.0])  # tangential: the distance grows as sqrt(d^2 + x^2)
    left = P0 + np.array([2.0, 1.0, 0.0])  # towards the neighbour's side
    trajs = MinJerkTrajectory.from_boundary(P0, [0, 0, 0], [0, 0, 0], np.array([right, ahead, left]), [2.0, 2.0, 2.0],
                                            vf=np.zeros((3, 3)), af=np.zeros((3, 3)))
    assert (neighbour_distance_bound(trajs, nb, -0.5, 0.1) < 0.6).all()
    np.testing.assert_array_equal(inter_agent_clear(trajs, [(nb, -0.5)], 0.6, 0.1), [True, True, False])
    # Far enough apart the rule changes nothing: d_safe is the requirement.
    np.testing.assert_array_equal(inter_agent_clear(trajs, [(nb, -0.5)], 0.3, 0.1), [True, True, True])


def test_escape_must_reach_the_required_distance_by_its_end():
    """Inside d_safe, flying alongside the neighbour (never nearer, but never out) is refused; the
    same flight drifting out to d_safe by its end passes. Both vehicles start together from rest
    with the same duration, so the relative position is exactly ``d0 + (d1 - d0) s(t)``."""
    p_nb = P0 + np.array([0.0, 0.55, 0.0])
    nb = MinJerkTrajectory.from_boundary(p_nb, [0, 0, 0], [0, 0, 0], [p_nb + np.array([3.0, 0.02, 0.0])], 2.0,
                                         vf=[[0, 0, 0]], af=[[0, 0, 0]])
    ends = P0 + np.array([[3.0, 0.0, 0.0],     # 0.55 -> 0.57 m: receding, still inside
                          [3.0, -0.2, 0.0],    # 0.55 -> 0.77 m: out by the end
                          [3.0, 0.02, 0.0]])   # 0.55 m throughout (the old rule's tie)
    trajs = MinJerkTrajectory.from_boundary(P0, [0, 0, 0], [0, 0, 0], ends, [2.0, 2.0, 2.0],
                                            vf=np.zeros((3, 3)), af=np.zeros((3, 3)))
    bound, nearest, now, end = neighbour_separation(trajs, nb, 0.0, 0.1)
    np.testing.assert_allclose(now, 0.55)
    np.testing.assert_allclose(end, [0.57, 0.77, 0.55], atol=1e-12)
    assert (bound < 0.6).all() and nearest[0] >= now[0] and nearest[1] >= now[1]
    np.testing.assert_array_equal(inter_agent_clear(trajs, [(nb, 0.0)], 0.6, 0.1), [False, True, False])
    # A per-neighbour requirement is the distance to reach: 0.75 is reached by the second, 0.8 not.
    np.testing.assert_array_equal(inter_agent_clear(trajs, [(nb, 0.0, None, 0.75)], 0.6, 0.1), [False, True, False])
    np.testing.assert_array_equal(inter_agent_clear(trajs, [(nb, 0.0, None, 0.8)], 0.6, 0.1), [False, False, False])


def test_bounds_do_not_depend_on_the_batch(rng):
    """Each candidate's samples are its own: a batch gives every candidate the verdict it gets alone
    (the lazy planner checks different subsets than a full check)."""
    n = 12
    ends = np.c_[rng.uniform(1, 6, n), rng.uniform(-2, 2, n), rng.uniform(1, 2, n)]
    trajs = MinJerkTrajectory.from_boundary(P0, [1.0, 0, 0], [0, 0, 0], ends, rng.uniform(1, 3, n))
    nb = MinJerkTrajectory.from_boundary([2.0, -1.5, 1.6], [0, 0, 0], [0, 0, 0], [[2.0, 1.5, 1.6]], 2.0,
                                         vf=[[0, 0, 0]], af=[[0, 0, 0]])
    bound = neighbour_distance_bound(trajs, nb, -0.3, 0.1)
    free = static_free(trajs, _view([((3.0, -0.5, 0.0), (3.5, 0.5, 3.0))]), P0, **KW)
    for k in range(n):
        one = trajs.take(k)
        assert neighbour_distance_bound(one, nb, -0.3, 0.1)[0] == bound[k]
        assert static_free(one, _view([((3.0, -0.5, 0.0), (3.5, 0.5, 3.0))]), P0, **KW)[0] == free[k]
    # A caller's speed bound (the planner shares the exact peak speeds) gives the same answer.
    speeds = peak_speed(trajs)
    np.testing.assert_array_equal(neighbour_distance_bound(trajs, nb, -0.3, 0.1, speeds), bound)
    np.testing.assert_array_equal(inter_agent_clear(trajs, [(nb, -0.3)], 0.6, 0.1),
                                  inter_agent_clear(trajs, [(nb, -0.3, float(peak_speed(nb)[0]))], 0.6, 0.1, speeds))
    # The true minimum distance (dense) is never below the bound.
    tt = np.linspace(0.0, 3.0, 30001)
    p = trajs.position_clamped(np.broadcast_to(tt, (n, tt.size)))
    q = nb.position_clamped((tt + 0.3)[None])
    dense = np.linalg.norm(p - q, axis=-1).min(axis=1)
    assert np.all(dense >= bound)


def test_a_path_hugging_the_image_border_is_rejected_beyond_the_near_field():
    # Heading 1.0 rad to the left of the camera axis, 40 deg off a 45 deg half field of view:
    # the path itself projects inside the image, the vehicle's body (0.25 m) does not.
    ends = [[4.0 * np.cos(0.70), 4.0 * np.sin(0.70), 1.5]]
    edge = _line_to(ends)
    assert not static_free(edge, _view(), P0, **KW)[0]
    inward = _line_to([[4.0 * np.cos(0.5), 4.0 * np.sin(0.5), 1.5]])
    assert static_free(inward, _view(), P0, **KW)[0]


def test_clearance_is_euclidean_to_a_surface_seen_at_a_grazing_angle():
    # A wall 0.3 m to the left of a straight path, seen almost edge-on: its depth along the camera
    # axis is far beyond each path point, but it is within the 0.4 m clearance.
    wall = ((1.0, 0.3, 0.0), (6.0, 0.4, 3.0))
    straight = _line_to([[5.0, 0.0, 1.5]])
    assert not static_free(straight, _view([wall]), P0, **KW)[0]
    far_wall = ((1.0, 0.9, 0.0), (6.0, 1.0, 3.0))  # 0.9 m away: clear
    assert static_free(straight, _view([far_wall]), P0, **KW)[0]


def test_the_start_ball_does_not_reach_into_a_wall_in_view():
    wall = ((0.3, -2.0, 0.0), (0.4, 2.0, 3.0))  # a wall 0.3 m ahead of the body, seen by the camera
    tiny = _line_to([[0.2, 0.0, 1.5]])  # a short hop, all of it inside the 0.4 m start ball
    assert static_free(tiny, _view(), P0, **KW)[0]
    assert not static_free(tiny, _view([wall]), P0, **KW)[0]


def test_remembered_surfaces_count_although_the_image_no_longer_shows_them():
    from scipy.spatial import cKDTree

    straight = _line_to([[4.0, 0.0, 1.5]])
    assert static_free(straight, _view(), P0, **KW)[0]
    corner = np.array([[2.0, 0.3, 1.5], [2.0, 0.3, 1.2]])  # just beside the path, 0.3 m away
    assert not static_free(straight, _view(), P0, **KW, remembered=cKDTree(corner))[0]
    assert static_free(straight, _view(), P0, **KW, remembered=cKDTree(corner + np.array([0, 0.2, 0])))[0]


def test_point_grid_answers_bounded_nearest_queries_as_a_kd_tree():
    """agent.point_grid.PointGrid (the static check's clearance queries) against scipy's cKDTree:
    the same distances (inf beyond the bound) over random clouds, radii and far queries; any_within
    is True exactly where the bounded query finds a point."""
    from scipy.spatial import cKDTree

    from agent.point_grid import PointGrid

    rng = np.random.default_rng(11)
    hits = misses = 0
    for _ in range(60):
        pts = rng.uniform(-3.0, 3.0, (int(rng.integers(1, 2500)), 3)) + rng.uniform(-80.0, 80.0, 3)
        q = np.concatenate([pts[rng.integers(0, len(pts), 150)] + rng.normal(0.0, 0.3, (150, 3)),
                            rng.uniform(-90.0, 90.0, (30, 3)), pts[:5]])  # exact hits at distance 0 too
        r = float(rng.choice([0.1, 0.35, 0.4, 1.0]))
        want = cKDTree(pts).query(q, k=1, distance_upper_bound=r)[0]
        grid = PointGrid(pts)
        got, idx = grid.query(q, k=1, distance_upper_bound=r)
        np.testing.assert_array_equal(got, want)
        found = np.isfinite(want)
        np.testing.assert_allclose(np.linalg.norm(pts[idx[found]] - q[found], axis=1), want[found], rtol=1e-15)
        assert (idx[~found] == len(pts)).all()
        np.testing.assert_array_equal(grid.any_within(q, r), found)
        hits, misses = hits + found.sum(), misses + (~found).sum()
    assert hits > 1000 and misses > 1000
    with pytest.raises(InputError):
        PointGrid(np.zeros((3, 3))).query(np.zeros((1, 3)))  # unbounded: not offered


def _dense_min_distance(traj_k: MinJerkTrajectory, nb, start_s: float, n=40001) -> float:
    """The minimum distance by brute force: the candidate and the neighbour (its trajectory from
    ``start_s``) on one dense time grid, both held after their ends."""
    horizon = max(float(traj_k.duration_s[0]), start_s + float(nb.duration_s[0]))
    t = np.linspace(0.0, horizon, n)
    return float(np.linalg.norm(traj_k.position_clamped(t)[0] - nb.position_clamped(t - start_s)[0], axis=1).min())


def test_batch_starts_later_equal_one_call_per_trajectory(rng):
    """``t0_s`` (each trajectory of the batch starts that long after now: the stops after a
    batch of candidates) equals calling each alone with the neighbour's start shifted by it."""
    n = 12
    trajs = MinJerkTrajectory.from_boundary(rng.uniform(-1, 1, (n, 3)), rng.normal(size=(n, 3)), np.zeros((n, 3)),
                                            rng.uniform(-2, 2, (n, 3)), rng.uniform(0.3, 2.0, n))
    nb = MinJerkTrajectory.from_boundary([[1.0, 1.0, 0.0]], [[-1.0, 0, 0]], [[0, 0, 0]], [[-1.0, 0.5, 0.0]], [1.5])
    t0 = rng.uniform(0.0, 2.0, n)
    batch = inter_agent_clear(trajs, [(nb, -0.2, None, 0.8)], 0.6, 0.1, t0_s=t0)
    bounds = neighbour_separation(trajs, nb, -0.2 - t0, 0.1)[0]
    for k in range(n):
        one = trajs.take(k)
        assert inter_agent_clear(one, [(nb, -0.2 - t0[k], None, 0.8)], 0.6, 0.1)[0] == batch[k]
        assert neighbour_separation(one, nb, -0.2 - t0[k], 0.1)[0][0] == bounds[k]
        assert bounds[k] <= _dense_min_distance(one, nb, -0.2 - t0[k]) + 1e-12
    assert 0 < batch.sum() < n  # both outcomes
