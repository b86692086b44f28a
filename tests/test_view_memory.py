"""Earlier depth views (agent.view_memory) in the depth check: what they may free, what they may not.

The scene of most tests: the vehicle at P0 facing +x, a goal 0.45 m ahead and 0.45 m below,
45 degrees below the horizontal, out of the camera's view (half vertical field of view about
37 degrees), as in the hallway flights of Table III that hovered above their goals until the
time limit. An earlier view from 1.5 m further back saw that space.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.camera import CameraConfig
from agent.collision import static_free
from agent.geometry import make_transform, rot_z
from agent.primitives import MinJerkTrajectory
from agent.view_memory import ViewMemory, ViewMemoryConfig
from launch_scripts.planner_scenes import render_depth
from protocol.errors import ConfigError
from protocol.messages import DepthImage

CAM = CameraConfig()
KW = dict(vehicle_radius_m=0.25, depth_margin_m=0.15, start_free_radius_m=0.4, spacing_m=0.1)
P0 = np.array([0.0, 0.0, 1.5])
GOAL = np.array([0.45, 0.0, 1.05])
FLOOR = ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def _stops(ends, T=2.0):
    ends = np.atleast_2d(np.asarray(ends, dtype=float))
    zero = np.zeros_like(ends)
    return MinJerkTrajectory.from_boundary(P0, [0, 0, 0], [0, 0, 0], ends, T, vf=zero, af=zero)


def _view_from(p_body, boxes=(), yaw=0.0):
    return render_depth([FLOOR], list(boxes), make_transform(rot_z(yaw), p_body) @ CAM.T_B_C, CAM)


NOW = _view_from(P0)
BEHIND = np.array([-1.5, 0.0, 1.5])


def test_the_goal_below_the_view_is_free_only_with_an_earlier_view_that_saw_it():
    goal_stop = _stops([GOAL])
    assert not static_free(goal_stop, NOW, P0, **KW)[0]
    assert static_free(goal_stop, NOW, P0, **KW, past=(_view_from(BEHIND),))[0]
    # An earlier view that did not see the place either (it looked the other way) frees nothing.
    assert not static_free(goal_stop, NOW, P0, **KW, past=(_view_from(BEHIND, yaw=np.pi),))[0]


def test_an_obstacle_in_the_earlier_view_keeps_the_path_blocked():
    crate = ((0.3, -0.3, 0.0), (0.7, 0.3, 1.0))  # under the goal, its top 0.05 m below it
    assert not static_free(_stops([GOAL]), NOW, P0, **KW, past=(_view_from(BEHIND, [crate]),))[0]


def test_the_earlier_views_keep_the_clearance_to_their_surfaces():
    # A thin post 0.25 m beside the start of the path, seen from 0.35 m further back: in that
    # view's near field the footprint window misses it, the Euclidean clearance does not.
    near_behind = np.array([-0.35, 0.0, 1.5])
    post = ((-0.14, 0.25, 1.27), (0.07, 0.29, 1.84))
    assert not static_free(_stops([GOAL]), NOW, P0, **KW, past=(_view_from(near_behind, [post]),))[0]
    moved_off = ((-0.14, 0.75, 1.27), (0.07, 0.79, 1.84))
    assert static_free(_stops([GOAL]), NOW, P0, **KW, past=(_view_from(near_behind, [moved_off]),))[0]


def test_what_the_current_image_shows_blocked_no_earlier_view_frees():
    through = _stops([[4.0, 0.0, 1.5]])
    assert static_free(through, NOW, P0, **KW, past=(_view_from(BEHIND),))[0]
    # Pixels without a valid depth straight ahead count as an obstacle at the camera (they have
    # no surface points, so only the blocked verdict itself keeps the earlier view out).
    blind = _view_from(P0)
    h, w = blind.depth_m.shape
    depth = np.array(blind.depth_m)
    depth[h // 2 - 4:h // 2 + 4, w // 2 - 4:w // 2 + 4] = np.nan
    blind = type(blind)(depth, blind.fx_px, blind.fy_px, blind.cx_px, blind.cy_px, blind.T_W_C, blind.max_range_m)
    assert not static_free(through, blind, P0, **KW, past=(_view_from(BEHIND),))[0]


def test_batch_equals_a_loop_over_candidates(rng):
    crate = ((1.0, 0.5, 0.0), (1.5, 1.0, 1.2))
    past = (_view_from(BEHIND, [crate]), _view_from(BEHIND + np.array([0.0, 1.0, 0.0]), yaw=-0.4))
    ends = P0 + rng.uniform([-0.5, -1.5, -1.2], [2.5, 1.5, 0.8], size=(64, 3))
    trajs = _stops(ends, T=1.5)
    batch = static_free(trajs, NOW, P0, **KW, past=past)
    loop = [static_free(trajs.take(np.array([i])), NOW, P0, **KW, past=past)[0] for i in range(trajs.n)]
    assert batch.tolist() == loop
    alone = static_free(trajs, NOW, P0, **KW)
    assert np.all(batch >= alone)  # earlier views only ever add free space
    assert batch.sum() > alone.sum()  # and here they do


def _message(view, stamp_ns, seq=0):
    return DepthImage(agent="a0", seq=seq, stamp_ns=stamp_ns, fx_px=view.fx_px, fy_px=view.fy_px, cx_px=view.cx_px,
                      cy_px=view.cy_px, max_range_m=view.max_range_m, T_B_C=CAM.T_B_C,
                      depth_m=np.asarray(view.depth_m, dtype=np.float32))


def test_memory_keeps_keyframes_within_the_horizon_and_hands_them_out_in_w():
    mem = ViewMemory(ViewMemoryConfig(horizon_s=1.0, keyframe_period_s=0.3, max_views=3))
    T_V_B = make_transform(rot_z(0.2), [1.0, 2.0, 1.5])
    msg = _message(NOW, 0)
    kept = [mem.add(_message(NOW, round(t * 1e9), k), T_V_B) for k, t in enumerate([0.0, 0.1, 0.3, 0.5, 0.65])]
    assert kept == [True, False, True, False, True]  # at least 0.3 s apart
    assert not mem.add(_message(NOW, round(0.2e9)), T_V_B)  # out of order: never older than the last
    T_W_V = make_transform(rot_z(-0.1), [0.5, -0.2, 0.1])  # an alignment correction
    views = mem.views_W(round(0.7e9), T_W_V)
    assert len(views) == 3
    for v in views:
        np.testing.assert_allclose(v.T_W_C, T_W_V @ T_V_B @ msg.T_B_C, atol=1e-12)
    # Newest first; the current image is not handed out again.
    assert len(mem.views_W(round(0.7e9), T_W_V, before_ns=round(0.65e9))) == 2
    # Past the horizon a keyframe is forgotten (0.0 and 0.3 at t = 1.4 s).
    assert len(mem.views_W(round(1.4e9), T_W_V)) == 1
    # The cap drops the oldest.
    capped = ViewMemory(ViewMemoryConfig(horizon_s=10.0, keyframe_period_s=0.1, max_views=2))
    for k in range(5):
        capped.add(_message(NOW, k * 200_000_000, k), T_V_B)
    assert len(capped) == 2
    assert not ViewMemory(ViewMemoryConfig(horizon_s=0.0)).add(msg, T_V_B)


def test_moved_views_share_the_lookups_and_judge_as_a_fresh_view():
    view = _view_from(BEHIND)
    goal_stop = _stops([GOAL])
    static_free(goal_stop, view, BEHIND, **KW)  # builds the lookups
    moved = view.moved(view.T_W_C.copy())
    assert moved._lookup is view._lookup and moved._surface is view._surface
    fresh = _view_from(BEHIND)
    assert static_free(goal_stop, NOW, P0, **KW, past=(moved,))[0] == static_free(goal_stop, NOW, P0, **KW,
                                                                                    past=(fresh,))[0]


@pytest.mark.parametrize("field, value", [("horizon_s", -1.0), ("keyframe_period_s", 0.0), ("max_views", 0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        ViewMemoryConfig(**{field: value})


def test_the_scope_decides_which_trajectories_of_the_pool_may_use_the_memory():
    from agent.planner import _may_remember
    from agent.planner_config import MemoryScope

    # 5 frustum candidates, 2 stops at the goal, 1 incumbent.
    assert _may_remember(MemoryScope.GOAL_STOPS, 8, 5).tolist() == [False] * 5 + [True] * 3
    assert _may_remember(MemoryScope.ALL, 8, 5).all()
    assert not _may_remember(MemoryScope.NONE, 8, 5).any()
