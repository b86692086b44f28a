"""The landmark memory: newest per voxel, period, horizon, cap, frames, and the hover it feeds."""

from __future__ import annotations

import numpy as np
import pytest

from agent.agent_config import AgentConfig, BehaviourConfig
from agent.core import AgentCore
from agent.geometry import make_transform, rot_z
from agent.landmark_memory import LandmarkMemory, LandmarkMemoryConfig, add_new_places
from protocol.errors import ConfigError
from protocol.messages import AgentMode, VioHealth
from tests.test_agent_core import S, WallScene, pose


def test_points_are_placed_in_v_by_the_map_pose_and_handed_out_in_w():
    mem = LandmarkMemory(LandmarkMemoryConfig(voxel_m=0.01))
    T_V_B = make_transform(rot_z(np.pi / 2), [1.0, 2.0, 0.5])
    p_B = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 1.0]])
    assert mem.add(p_B, T_V_B, 1 * S)
    T_W_V = make_transform(rot_z(-np.pi / 2), [0.0, 0.0, 1.0])
    got = mem.points_W(1 * S, T_W_V)
    # p_V = R_z(90) p_B + t: (1, 3, 0.5) and (-1, 2, 1.5); then p_W = R_z(-90) p_V + (0, 0, 1).
    expected = np.array([[3.0, -1.0, 1.5], [2.0, 1.0, 2.5]])
    np.testing.assert_allclose(sorted(got.tolist()), sorted(expected.tolist()), atol=1e-12)


def test_a_voxel_keeps_its_newest_sighting_and_maps_are_added_at_most_every_period():
    mem = LandmarkMemory(LandmarkMemoryConfig(voxel_m=1.0, period_s=0.5))
    eye = np.eye(4)
    assert mem.add(np.array([[0.2, 0.2, 0.2], [5.5, 0.5, 0.5]]), eye, 1 * S)
    assert not mem.add(np.array([[9.5, 9.5, 9.5]]), eye, 1 * S + S // 4)  # within the period: ignored
    assert not mem.add(np.array([[9.5, 9.5, 9.5]]), eye, 1 * S)  # not newer
    assert mem.add(np.array([[0.8, 0.7, 0.6]]), eye, 2 * S)  # the first voxel seen again
    got = mem.points_W(2 * S, eye)
    assert len(mem) == 2
    np.testing.assert_allclose(sorted(got.tolist()), [[0.8, 0.7, 0.6], [5.5, 0.5, 0.5]])


def test_the_horizon_forgets_and_the_cap_keeps_the_newest():
    mem = LandmarkMemory(LandmarkMemoryConfig(horizon_s=10.0, voxel_m=0.1, max_points=3, period_s=0.0))
    eye = np.eye(4)
    for k in range(5):  # one new voxel per second
        mem.add(np.array([[float(k), 0.0, 0.0]]), eye, (k + 1) * S)
    np.testing.assert_allclose(sorted(mem.points_W(5 * S, eye)[:, 0]), [2.0, 3.0, 4.0])  # the cap: newest 3
    np.testing.assert_allclose(mem.points_W(14 * S + S // 2, eye)[:, 0], [4.0])  # stamped 5 s: kept until 15 s
    assert mem.points_W(16 * S, eye).shape == (0, 3)


def test_a_disabled_memory_keeps_nothing():
    mem = LandmarkMemory(LandmarkMemoryConfig(horizon_s=0.0))
    assert not mem.add(np.ones((4, 3)), np.eye(4), S)
    assert len(mem) == 0 and mem.points_W(S, np.eye(4)).shape == (0, 3)


def test_new_places_are_added_to_the_map_and_known_ones_left_alone():
    base = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [3.0, 3.0, 3.0]])  # two in one voxel: both stay
    extra = np.array([[0.4, 0.4, 0.4], [1.5, 0.5, 0.5], [3.2, 3.1, 3.3]])
    got = add_new_places(base, extra, 0.5)
    np.testing.assert_array_equal(got[:3], base)
    np.testing.assert_array_equal(got[3:], [[1.5, 0.5, 0.5]])
    np.testing.assert_array_equal(add_new_places(np.zeros((0, 3)), extra, 0.5), extra)
    np.testing.assert_array_equal(add_new_places(base, np.zeros((0, 3)), 0.5), base)


@pytest.mark.parametrize("field,value", [("horizon_s", -1.0), ("voxel_m", 0.0), ("max_points", 0),
                                         ("period_s", -0.1)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        LandmarkMemoryConfig(**{field: value})


def test_features_of_a_failed_vio_are_not_remembered():
    scene = WallScene()
    core = AgentCore("a0", (0.0, 0.0, 1.5), AgentConfig(), rng=np.random.default_rng(0))
    msg = scene.vio("a0", pose(0, 0, 1.5), S, 0)
    core.on_vio(msg.__class__(**{**msg.__dict__, "health": VioHealth.FAILED}), S)
    assert len(core.landmarks) == 0
    core.on_vio(scene.vio("a0", pose(0, 0, 1.5), 2 * S, 1), 2 * S)
    assert len(core.landmarks) > 100


@pytest.mark.parametrize("remember", [True, False])
def test_an_agent_arriving_facing_blank_space_hovers_facing_the_features_it_saw_before(remember):
    """Seen in the sparse world: the goal lies 2 m from the edge of the textured floor the agent
    arrives along, so at its goal it sees nothing, its map is empty and its VIO fails. The
    features it flew past are in its landmark memory, and the hover turns to them."""
    scene = WallScene()  # landmarks on a wall at x = 6
    cfg = AgentConfig(behaviour=BehaviourConfig(hover_before_land_s=5.0),
                      landmarks=LandmarkMemoryConfig(horizon_s=30.0 if remember else 0.0))
    core = AgentCore("a0", (0.1, 0.0, 1.5), cfg, rng=np.random.default_rng(1))
    core.on_vio(scene.vio("a0", pose(0, 0, 1.5, 0.0), S, 0), S)  # facing the wall: it sees it
    core.on_vio(scene.vio("a0", pose(0, 0, 1.5, np.pi), 2 * S, 1), 2 * S)  # turned away: nothing in view
    assert core._own.vio.points_B.shape[0] == 0
    core.on_depth(scene.free_depth("a0", 2 * S, 0), 2 * S)
    core.takeoff_started()
    core.airborne(2 * S)  # holds facing away from the wall
    t = 3 * S  # at the goal, still facing away
    core.on_vio(scene.vio("a0", pose(0.05, 0, 1.5, np.pi), t, 2), t)
    core.on_depth(scene.free_depth("a0", t, 1), t)
    core.communicate(t)  # the planner's map is the current (empty) VIO map
    prop = core.propose_plan(t)
    core.commit(prop)
    assert core.mode is AgentMode.HOVER
    yaw = core.active.reference(t)[3]
    if remember:
        assert abs(np.angle(np.exp(1j * yaw))) < 1e-9  # faces the wall (+x)
        assert prop.record["hover_view"]["visible_best"] > 50
    else:
        assert abs(np.angle(np.exp(1j * (yaw - np.pi)))) < 1e-9  # nothing known: keeps its heading
