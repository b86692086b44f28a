"""The five worlds: loadable by name, reproducible, with free, separated placements."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.errors import ConfigError
from sim_world.worlds import WORLD_NAMES, build_environment, load_environment, load_world


@pytest.fixture(scope="module")
def envs():
    return {name: load_environment(name) for name in WORLD_NAMES}


def test_every_world_builds_with_landmarks_obstacles_and_two_default_agents(envs):
    assert set(WORLD_NAMES) == {"room", "hallway", "outdoor", "sparse", "wall"}
    for name, env in envs.items():
        assert env.name == name
        assert len(env.landmarks) > 500, name
        assert env.scene.n_primitives >= 2, name
        lo, hi = np.array(env.spec.bounds_min_m), np.array(env.spec.bounds_max_m)
        starts, goals = env.starts(2), env.goals(2)
        assert starts.shape == (2, 4) and goals.shape == (2, 3)
        for p in np.concatenate([starts[:, :3], goals]):
            assert np.all(p >= lo) and np.all(p <= hi), (name, p)
        # Everything above its ground, clear of obstacles.
        assert np.all(env.scene.signed_distance(np.concatenate([starts[:, :3], goals])) > 0.3), name
    assert envs["outdoor"].scene.heightfield is not None
    assert envs["outdoor"].scene.n_cylinders == 30


def test_more_agents_are_generated_without_overlap_and_independently_of_n(envs):
    for name, env in envs.items():
        a = env.spec.agents
        starts, goals = env.starts(8), env.goals(8)
        for pts in (starts[:, :3], goals):
            d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
            assert d[np.triu_indices(8, 1)].min() >= min(a.min_separation_m, 1.0) - 1e-9, name
        assert np.all(env.scene.signed_distance(starts[:, :3]) >= a.obstacle_clearance_m - 1e-9), name
        np.testing.assert_allclose(starts[:2, :2], np.array(a.starts)[:, :2])  # the defaults come first
        again = build_environment(env.spec)
        np.testing.assert_array_equal(again.starts(3), starts[:3])  # prefix property and reproducibility
    assert len(envs["room"].starts(16)) == 16


def test_worlds_are_reproducible_and_landmark_seed_redraws_only_landmarks(envs):
    for name in ("room", "outdoor"):
        a = load_environment(name)
        np.testing.assert_array_equal(a.landmarks.positions_W, envs[name].landmarks.positions_W)
        np.testing.assert_array_equal(a.landmarks.descriptors, envs[name].landmarks.descriptors)
        b = load_environment(name, landmark_seed=99)
        assert not np.array_equal(b.landmarks.positions_W[:10], a.landmarks.positions_W[:10])
        np.testing.assert_array_equal(b.scene.bounding_corners, a.scene.bounding_corners)
    assert len(load_environment("room", landmark_count=5000).landmarks) == 5000


def test_sparse_world_is_featureless_in_the_south(envs):
    lm = envs["sparse"].landmarks.positions_W
    assert lm[:, 1].min() >= 2.5 - 1e-9
    assert (lm[:, 1] > 2.5).sum() > 1000


def test_structured_hallway_walls(envs):
    lm = envs["hallway"].landmarks.positions_W
    on_north = np.abs(lm[:, 1] - 1.5) < 1e-9
    panels = on_north & (lm[:, 2] > 0.3) & (lm[:, 2] < 2.85)
    assert np.all(np.mod(lm[panels, 0], 3.0) < 1.2 + 1e-9)  # panels every 3 m, 1.2 m wide


def test_unknown_world_and_bad_fields_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="world"):
        load_world("moon")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nbounds_min_m = [0, 0, 0]\nbounds_max_m = [1, 1, 1]\nspeed = 3\n')
    with pytest.raises(ConfigError, match="speed"):
        load_world(bad)
    worse = tmp_path / "worse.toml"
    worse.write_text(
        'name = "x"\nbounds_min_m = [0, 0, 0]\nbounds_max_m = [1, 1, 1]\n'
        '[agents]\nstarts = [[0, 0, 1, 0]]\ngoals = [[1, 1, 1]]\n'
        'start_region_min_xy_m = [0, 0]\nstart_region_max_xy_m = [1, 1]\n'
        'goal_region_min_xy_m = [0, 0]\ngoal_region_max_xy_m = [1, 1]\n')
    with pytest.raises(ConfigError, match=r"agents\.starts"):
        load_world(worse)
