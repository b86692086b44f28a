"""Algorithm 1: equivalence with the plain loop, Fig. 4 effect, head-on agents, receding horizon."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.feasibility import InputFeasibility
from agent.geometry import make_transform, rot_z
from agent.planner import (
    CheckOutcome,
    Neighbour,
    PlannerInputs,
    PlanStatus,
    check_trajectories,
    plan,
    score_trajectories,
)
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory
from launch_scripts.bench_planner import render_depth, wall_scene
from protocol.config import config_from_dict, config_to_dict
from protocol.errors import ConfigError, InputError
from protocol.messages import YawPolicy

CFG = PlannerConfig()
FLOOR = [((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))]


def _inputs(p0, yaw, goal, pts, planes, v0=(0, 0, 0), a0=(0, 0, 0), neighbours=(), boxes=()):
    T_W_B = make_transform(rot_z(yaw), p0)
    depth = render_depth(planes, list(boxes), T_W_B @ CFG.camera.T_B_C, CFG.camera)
    return PlannerInputs(p0, v0, a0, yaw, T_W_B, goal, pts, depth, tuple(neighbours))


@pytest.fixture(scope="module")
def wall():
    return wall_scene(np.random.default_rng(3), 1500)


def test_result_equals_algorithm_1_over_the_same_candidates(wall):
    pts, planes = wall
    nb = Neighbour("b", MinJerkTrajectory.from_boundary([3, 1, 1.5], [0, 0, 0], [0, 0, 0], [[4, -1, 1.5]], 2.0),
                   -0.3)
    inputs = _inputs([0, 0, 1.5], 0.0, [20, -6, 1.5], pts, planes, v0=[1, 0, 0], neighbours=[nb],
                     boxes=[((5.0, -1.0, 0.0), (5.5, 1.0, 3.0))])
    for seed in range(4):
        result = plan(inputs, CFG, np.random.default_rng(seed))
        checks = check_trajectories(result.candidates, inputs, CFG)
        # The paper's loop, written plainly.
        best, best_reward = None, -np.inf
        for c in range(result.candidates.n):
            reward = result.scores.total[c]
            if reward > best_reward and checks["dynamic"][c] == InputFeasibility.FEASIBLE and checks["position"][c] \
                    and checks["static"][c] and checks["inter_agent"][c]:
                best, best_reward = c, reward
        assert result.ok and result.index == best
        # Reported verdicts agree with the full checks wherever they were evaluated.
        for name in ("position", "static", "inter_agent"):
            got = getattr(result, name)
            ev = got != CheckOutcome.NOT_EVALUATED
            np.testing.assert_array_equal(got[ev] == CheckOutcome.PASS, checks[name][ev])
        assert np.any(result.static == CheckOutcome.FAIL)  # the box mattered
        np.testing.assert_array_equal(result.dynamic, checks["dynamic"])
        assert result.visible_counts.shape == (CFG.perception.n_poses,)
        msg = result.to_plan_message("a", 1, 10**9)
        assert msg.yaw_policy is CFG.yaw_policy and msg.duration_s == result.candidates.duration_s[result.index]
        # Same seed, same result.
        again = plan(inputs, CFG, np.random.default_rng(seed))
        assert again.index == result.index and np.array_equal(again.scores.total, result.scores.total)


def test_fig4_perception_aware_sees_more_agnostic_progresses_more(wall):
    pts, planes = wall
    inputs = _inputs([0, 0, 1.5], 0.0, [20, -6, 1.5], pts, planes)
    agnostic = replace(CFG, k_perc=0.0)
    vis_aware, vis_agn, prog_aware, prog_agn = [], [], [], []
    for seed in range(5):
        ra = plan(inputs, CFG, np.random.default_rng(seed))
        rg = plan(inputs, agnostic, np.random.default_rng(seed))  # the same candidate set
        assert ra.ok and rg.ok
        vis_aware.append(ra.visible_counts.mean())
        vis_agn.append(rg.visible_counts.mean())
        prog_aware.append(ra.scores.r_goal[ra.index])
        prog_agn.append(rg.scores.r_goal[rg.index])
        assert prog_agn[-1] >= prog_aware[-1]  # the agnostic choice maximises progress
    assert np.mean(vis_aware) > 1.5 * np.mean(vis_agn)
    assert np.mean(prog_agn) > np.mean(prog_aware)


def _receding_horizon(agents, pts, planes, steps, dt=0.1, config=CFG):
    """Each agent in turn: plan from its reference state, publish, execute dt. Returns dense positions."""
    trajs = {}
    yaw = {name: a["yaw"] for name, a in agents.items()}
    start = {name: 0.0 for name in agents}  # each agent's current trajectory start time (s)
    positions = {name: [] for name in agents}
    now = 0.0
    rng = np.random.default_rng(1)
    for _ in range(steps):
        for name, a in agents.items():
            if name in trajs:
                tr, t0 = trajs[name], start[name]
                p, v, acc = (x[0, 0] for x in tr.sample_clamped(np.array([[now - t0]])))
            else:
                p, v, acc = np.asarray(a["p0"], float), np.zeros(3), np.zeros(3)
            nbs = [Neighbour(o, trajs[o], start[o] - now, YawPolicy.VELOCITY, yaw[o]) for o in trajs if o != name]
            inputs = _inputs(p, yaw[name], a["goal"], pts, planes, v0=v, a0=acc, neighbours=nbs)
            result = plan(inputs, config, rng)
            if result.ok:
                trajs[name], start[name] = result.trajectory, now
                yaw[name] = float(np.arctan2(v[1], v[0])) if np.hypot(v[0], v[1]) > 0.3 else yaw[name]
            elif name not in trajs:  # never planned: hold position
                trajs[name] = MinJerkTrajectory(p, [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [1.0])
                start[name] = now
        for name in agents:  # everyone executes dt
            tt = now + np.linspace(0.0, dt, 11)
            positions[name].append(trajs[name].position_clamped((tt - start[name])[None])[0])
        now += dt
    return {k: np.concatenate(v) for k, v in positions.items()}


def test_head_on_agents_keep_d_safe():
    rng = np.random.default_rng(5)
    pts = np.c_[rng.uniform(-2, 12, 800), np.where(rng.random(800) < 0.5, 5.0, -5.0), rng.uniform(0, 4, 800)]
    agents = {
        "a": {"p0": [0.0, 0.0, 1.5], "yaw": 0.0, "goal": [10.0, 0.0, 1.5]},
        "b": {"p0": [8.0, 0.0, 1.5], "yaw": np.pi, "goal": [-2.0, 0.0, 1.5]},
    }
    pos = _receding_horizon(agents, pts, FLOOR, steps=40)
    d = np.linalg.norm(pos["a"] - pos["b"], axis=1)
    assert d.min() >= CFG.safety.d_safe_m
    assert np.linalg.norm(pos["a"][-1] - pos["a"][0]) > 2.0  # they did move


def test_receding_horizon_reaches_the_goal_with_default_weights(wall):
    pts, planes = wall
    goal = np.array([12.0, 1.0, 1.5])  # 3 m from the textured wall
    pos = _receding_horizon({"a": {"p0": [0.0, 0.0, 1.5], "yaw": 0.0, "goal": goal}}, pts, planes, steps=60)
    dist = np.linalg.norm(pos["a"] - goal, axis=1)
    assert dist.min() < 0.5


def test_no_depth_image_and_bad_inputs(wall):
    pts, _ = wall
    inputs = PlannerInputs([0, 0, 1.5], [0, 0, 0], [0, 0, 0], 0.0, np.eye(4), [5, 0, 1.5], pts, None)
    result = plan(inputs, CFG, np.random.default_rng(0))
    assert result.status is PlanStatus.NO_DEPTH_IMAGE and result.trajectory is None
    assert np.all(result.static[result.static != CheckOutcome.NOT_EVALUATED] == CheckOutcome.FAIL)
    with pytest.raises(InputError):
        result.to_plan_message("a", 0, 0)
    with pytest.raises(InputError, match="goal_W"):
        PlannerInputs([0, 0, 1.5], [0, 0, 0], [0, 0, 0], 0.0, np.eye(4), [np.nan, 0, 1], pts)
    with pytest.raises(InputError, match="points_W"):
        PlannerInputs([0, 0, 1.5], [0, 0, 0], [0, 0, 0], 0.0, np.eye(4), [1, 0, 1], [[np.inf, 0, 0]])


def test_score_trajectories_scores_the_rest_of_a_trajectory(wall):
    pts, planes = wall
    inputs = _inputs([0, 0, 1.5], 0.0, [20, -6, 1.5], pts, planes)
    result = plan(inputs, CFG, np.random.default_rng(0))
    rest = result.trajectory.tail(0.3)
    s = score_trajectories(rest, inputs, CFG)
    assert s.total.shape == (1,) and np.isfinite(s.total[0]) and s.visible.shape == (1, CFG.perception.n_poses)
    full = score_trajectories(result.trajectory, inputs, CFG)
    np.testing.assert_allclose(full.total, result.scores.total[result.index])


def test_config_round_trips_through_dicts_and_validates():
    data = config_to_dict(CFG)
    assert data["safety"]["half_spaces"][0]["normal"] == [0.0, 0.0, 1.0]
    back = config_from_dict(PlannerConfig, data)
    assert back == CFG
    cfg = config_from_dict(PlannerConfig, {"k_perc": 0.0, "sampling": {"n_traj": 20, "end_velocity": "zero"},
                                           "safety": {"half_spaces": [{"point_W": [0, 0, 0.2]}]}})
    assert cfg.k_perc == 0.0 and cfg.sampling.n_traj == 20 and cfg.safety.half_spaces[0].point_W == (0, 0, 0.2)
    with pytest.raises(ConfigError, match=r"sampling\.range_max_m"):
        config_from_dict(PlannerConfig, {"sampling": {"range_min_m": 3.0, "range_max_m": 2.0}})
    with pytest.raises(ConfigError, match=r"perception\.epsilon"):
        config_from_dict(PlannerConfig, {"perception": {"epsilon": 0.0}})
