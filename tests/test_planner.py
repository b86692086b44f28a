"""Algorithm 1: equivalence with the plain loop (lazy and full checks), Fig. 4 effect, head-on agents,
arrival of the perception-aware agent, the objective's taper and progress floor, configs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.attitude import sample_poses
from agent.feasibility import DynamicLimits, HalfSpace, InputFeasibility
from agent.geometry import make_transform, rot_z
from agent.information import camera_point
from agent.planner import (
    NOT_EVALUATED_DYNAMIC,
    CheckOutcome,
    Incumbent,
    Neighbour,
    PlannerInputs,
    PlanStatus,
    check_trajectories,
    plan,
    progress_eligible,
    required_separation,
    score_trajectories,
)
from agent.planner_config import CheckStrategy, PlannerConfig
from agent.primitives import MinJerkTrajectory
from launch_scripts.planner_scenes import render_depth, wall_scene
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


def _algorithm_1(result, checks):
    """The paper's loop, written plainly: the best-ranked candidate that passes every check.

    "Best" is the planner's ranking: within the progress floor first, then by total reward
    (ties by index).
    """
    scores = result.scores
    best, best_key = None, None
    for c in range(result.candidates.n):
        ok = (checks["dynamic"][c] == InputFeasibility.FEASIBLE and checks["position"][c] and checks["static"][c]
              and checks["inter_agent"][c])
        key = (bool(scores.eligible[c]), scores.total[c])
        if ok and (best_key is None or key > best_key):
            best, best_key = c, key
    return best


def _hard_scene(pts, planes):
    """A start where the best candidates fail every kind of check: thrust-limited inputs, a
    ceiling half-space, a box in the depth image, a neighbour crossing ahead."""
    config = replace(CFG, limits=DynamicLimits(f_max_mps2=12.0, omega_max_radps=3.0),
                     safety=replace(CFG.safety, half_spaces=(HalfSpace(), HalfSpace((0, 0, 2.1), (0, 0, -1)))))
    nb = Neighbour("b", MinJerkTrajectory.from_boundary([2.0, -1.5, 1.6], [0, 0, 0], [0, 0, 0], [[2.0, 1.5, 1.6]], 2.0,
                                                        vf=[[0, 0, 0]], af=[[0, 0, 0]]), -0.3)
    inputs = _inputs([0, 0, 1.5], 0.0, [20, 0, 1.5], pts, planes, v0=[1.5, 0, 0.3], a0=[0.5, 0, 0.5],
                     neighbours=[nb], boxes=[((2.4, -0.2, 0.0), (2.8, 0.6, 3.0))])
    return inputs, config


def test_result_equals_algorithm_1_over_the_same_candidates(wall):
    pts, planes = wall
    inputs, config = _hard_scene(pts, planes)
    failed_before_choice, stopped_early = set(), 0
    for seed in range(8):
        result = plan(inputs, config, np.random.default_rng(seed))
        checks = check_trajectories(result.candidates, inputs, config)
        assert result.ok and result.index == _algorithm_1(result, checks)
        # The whole-set strategy and a different chunk size find the same candidate.
        full = plan(inputs, replace(config, checks=CheckStrategy.ALL), np.random.default_rng(seed))
        one = plan(inputs, replace(config, first_check_chunk=1), np.random.default_rng(seed))
        assert full.index == result.index == one.index and full.counters["evaluated"] == 100
        np.testing.assert_array_equal(full.dynamic, checks["dynamic"])
        for name in ("position", "static", "inter_agent"):
            np.testing.assert_array_equal(getattr(full, name) == CheckOutcome.PASS, checks[name])
            # Lazy verdicts agree with the full checks wherever they were evaluated.
            got = getattr(result, name)
            ev = got != CheckOutcome.NOT_EVALUATED
            np.testing.assert_array_equal(got[ev] == CheckOutcome.PASS, checks[name][ev])
        ev = result.evaluated
        np.testing.assert_array_equal(result.dynamic[ev], checks["dynamic"][ev])
        # Evaluated candidates are a prefix of the ranking; the counters say how many.
        n_ev = result.counters["evaluated"]
        assert ev.sum() == n_ev and ev[result.order[:n_ev]].all() and not ev[result.order[n_ev:]].any()
        assert np.all(result.dynamic[~ev] == NOT_EVALUATED_DYNAMIC)
        stopped_early += n_ev < 100
        np.testing.assert_array_equal(result.order, result.scores.ranking())
        # What made the better-ranked candidates fail.
        rank = int(np.flatnonzero(result.order == result.index)[0])
        for c in result.order[:rank]:
            if checks["dynamic"][c] != InputFeasibility.FEASIBLE:
                failed_before_choice.add("dynamic")
            elif not checks["position"][c]:
                failed_before_choice.add("position")
            elif not checks["static"][c]:
                failed_before_choice.add("static")
            elif not checks["inter_agent"][c]:
                failed_before_choice.add("inter_agent")
        assert result.visible_counts.shape == (config.perception.n_poses,)
        msg = result.to_plan_message("a", 1, 10**9)
        assert msg.yaw_policy is config.yaw_policy and msg.duration_s == result.candidates.duration_s[result.index]
        again = plan(inputs, config, np.random.default_rng(seed))  # same seed, same result
        assert again.index == result.index and np.array_equal(again.scores.total, result.scores.total)
    assert failed_before_choice == {"dynamic", "position", "static", "inter_agent"}
    assert stopped_early >= 4  # the lazy strategy did stop before the end of the ranking


@pytest.mark.parametrize("strategy", [CheckStrategy.LAZY, CheckStrategy.ALL])
def test_incumbent_is_scored_and_checked_as_on_its_own_and_changes_nothing_else(wall, strategy):
    """The rest of the current trajectory rides along in the candidates' batch: its objective and
    verdict equal scoring and checking it alone, and the choice and verdicts of the candidates are
    those of a step without it."""
    pts, planes = wall
    inputs, config = _hard_scene(pts, planes)
    config = replace(config, checks=strategy)
    seen = set()
    for seed in range(6):
        base = plan(inputs, config, np.random.default_rng(seed))
        # A previous step's candidates as the incumbents: some pass every check, some do not.
        prev = plan(inputs, config, np.random.default_rng(100 + seed)).candidates
        for k in (0, 1, 2, 3):
            for policy in (config.yaw_policy, YawPolicy.HOLD):  # batched, and on its own
                inc = Incumbent(prev.take(k), policy, 0.3 * k)
                got = plan(inputs, config, np.random.default_rng(seed), inc)
                assert got.index == base.index and np.array_equal(got.scores.total, base.scores.total)
                np.testing.assert_array_equal(got.scores.eligible, base.scores.eligible)
                for name in ("dynamic", "position", "static", "inter_agent"):
                    np.testing.assert_array_equal(getattr(got, name), getattr(base, name))
                assert got.counters == base.counters
                verdict = check_trajectories(inc.trajectory, inputs, config)
                clear = verdict["dynamic"][0] == InputFeasibility.FEASIBLE and all(
                    bool(verdict[c][0]) for c in ("position", "static", "inter_agent"))
                seen.add(clear)
                if not clear:
                    assert got.incumbent_total is None
                    continue
                alone = score_trajectories(inc.trajectory, inputs, config, policy, inc.yaw_rad).total[0]
                assert got.incumbent_total == pytest.approx(alone, rel=1e-12, abs=1e-12)
    assert seen == {True, False}


def test_agnostic_planner_scores_the_perception_of_its_choice_alone(wall):
    """With no weight on perception (k_perc = 0) the candidates' information cannot change the
    choice: plan() skips it and scores the chosen trajectory's alone. Same choice, totals, checks
    and incumbent objective as scoring every candidate; the chosen one's perception terms and counts
    equal the full scoring's; the others are NaN / -1."""
    pts, planes = wall
    inputs, config = _hard_scene(pts, planes)
    agnostic = replace(config, k_perc=0.0)
    full_cfg = replace(agnostic, perception=replace(agnostic.perception, lazy_when_unweighted=False,
                                                    lazy_below_floor=False))
    prev = plan(inputs, agnostic, np.random.default_rng(99)).candidates
    for seed in range(6):
        inc = Incumbent(prev.take(seed % 3), agnostic.yaw_policy if seed % 2 else YawPolicy.HOLD, 0.2)
        lazy = plan(inputs, agnostic, np.random.default_rng(seed), inc)
        full = plan(inputs, full_cfg, np.random.default_rng(seed), inc)
        assert lazy.ok and lazy.index == full.index and lazy.counters == full.counters
        np.testing.assert_array_equal(lazy.order, full.order)
        np.testing.assert_array_equal(lazy.scores.total, full.scores.total)
        assert lazy.incumbent_total == full.incumbent_total
        k = lazy.index
        assert lazy.scores.r_perc[k] == full.scores.r_perc[k] and np.isfinite(lazy.scores.r_perc[k])
        np.testing.assert_array_equal(lazy.visible_counts, full.visible_counts)
        np.testing.assert_array_equal(lazy.covisible_counts, full.covisible_counts)
        others = np.arange(lazy.candidates.n) != k
        assert np.isnan(lazy.scores.r_perc[others]).all() and (lazy.scores.visible[others] == -1).all()
    # A positive weight scores every candidate when neither laziness applies.
    eager = replace(config, perception=replace(config.perception, lazy_below_floor=False))
    aware = plan(inputs, eager, np.random.default_rng(0))
    assert np.isfinite(aware.scores.r_perc).all() and (aware.scores.visible >= 0).all()


def test_perception_below_the_progress_floor_is_scored_only_when_needed(wall):
    """With a positive weight, plan() scores the candidates within the progress floor (and the
    incumbent) first and the rest only when none of the first passes every check. Against
    scoring all of them: the same choice, incumbent objective and verdicts of the first tier; the
    same scores wherever scored; the unscored rest NaN / -1 and ranked last. Over these seeds
    both cases occur."""
    pts, planes = wall
    hard = _hard_scene(pts, planes)
    easy = (_inputs([0, 0, 1.5], 0.0, [20, 0, 1.5], pts, planes), CFG)
    tiers = set()
    for seed in range(12):
        inputs, config = hard if seed % 2 else easy
        eager_cfg = replace(config, perception=replace(config.perception, lazy_below_floor=False))
        prev = plan(inputs, config, np.random.default_rng(98)).candidates
        inc = Incumbent(prev.take(seed % 4), config.yaw_policy if seed % 3 else YawPolicy.HOLD, 0.1)
        lazy = plan(inputs, config, np.random.default_rng(seed), inc)
        eager = plan(inputs, eager_cfg, np.random.default_rng(seed), inc)
        assert lazy.index == eager.index and lazy.incumbent_total == eager.incumbent_total
        first = eager.scores.eligible
        np.testing.assert_array_equal(lazy.scores.eligible, first)
        scored = np.isfinite(lazy.scores.r_perc)
        for name in ("r_perc", "total", "visible", "covisible"):
            np.testing.assert_array_equal(getattr(lazy.scores, name)[scored], getattr(eager.scores, name)[scored])
        assert scored[first].all()
        n_first = int(first.sum())
        np.testing.assert_array_equal(lazy.order[:n_first], eager.order[:n_first])
        np.testing.assert_array_equal(lazy.order, lazy.scores.ranking())
        if scored.all():  # the second tier was needed: the chosen one lies below the floor
            tiers.add("both")
            assert lazy.index < 0 or not first[lazy.index]
            np.testing.assert_array_equal(lazy.order, eager.order)
        else:
            tiers.add("first")
            assert lazy.ok and first[lazy.index] and not scored[~first].any()
            assert np.isnan(lazy.scores.total[~first]).all() and (lazy.scores.visible[~first] == -1).all()
            np.testing.assert_array_equal(np.sort(lazy.order[n_first:]), np.flatnonzero(~first))
        for name in ("dynamic", "position", "static", "inter_agent"):
            got, want = getattr(lazy, name)[first], getattr(eager, name)[first]
            ev = got != (NOT_EVALUATED_DYNAMIC if name == "dynamic" else CheckOutcome.NOT_EVALUATED)
            np.testing.assert_array_equal(got[ev], want[ev])
    assert tiers == {"first", "both"}


def test_no_feasible_candidate_is_reported(wall):
    pts, planes = wall
    inputs, config = _hard_scene(pts, planes)
    blocked = replace(config, limits=DynamicLimits(f_min_mps2=9.0, f_max_mps2=10.0, omega_max_radps=0.1))
    result = plan(inputs, blocked, np.random.default_rng(0))
    assert result.status is PlanStatus.NO_FEASIBLE_CANDIDATE and result.index == -1 and result.trajectory is None
    assert result.counters["evaluated"] == 100 and result.counters["agents_clear"] == 0
    # Chunks of 4, 8, 16, ... over the candidates within the progress floor, then over the rest.
    n_first = int(result.scores.eligible.sum())
    assert result.counters["check_rounds"] == _rounds(n_first) + _rounds(100 - n_first)
    eager = replace(blocked, perception=replace(blocked.perception, lazy_below_floor=False))
    assert plan(inputs, eager, np.random.default_rng(0)).counters["check_rounds"] == 5  # 4, 8, 16, 32, then 40


def _rounds(m: int, first: int = 4) -> int:
    """Chunks that doubling from ``first`` takes to cover ``m`` candidates."""
    rounds, covered, size = 0, 0, first
    while covered < m:
        covered, size, rounds = covered + size, 2 * size, rounds + 1
    return rounds


def test_a_vehicle_above_its_ceiling_plans_back_under_it(wall):
    """Overshot 0.1 m past a 3 m geofence ceiling (allowed: z < 2.75 m with the vehicle's
    radius): no candidate keeps the margin, so without the recovering rule nothing would be
    feasible for ever (an 8-agent soak held one vehicle at its ceiling for 560 s). It plans, and
    its trajectory never climbs above its start."""
    pts, planes = wall
    ceiling = HalfSpace((0.0, 0.0, 3.0), (0.0, 0.0, -1.0))
    config = replace(CFG, safety=replace(CFG.safety, half_spaces=(HalfSpace(), ceiling)))
    inputs = _inputs([0, 0, 2.85], 0.0, [4.0, 0.0, 1.5], pts, planes)
    result = plan(inputs, config, np.random.default_rng(0))
    assert result.ok
    traj = result.trajectory
    z = traj.position(np.linspace(0.0, traj.duration_s[0], 2001))[0, :, 2]
    assert z.max() <= 2.85 + 1e-9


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


def _fly(config, goal, pts, planes, steps, seed=0, dt=0.1):
    """One agent: plan from the reference state, execute ``dt`` of the chosen trajectory, replan.

    Returns per executed step the distance to the goal, the features in view (the camera at the
    executed pose, with the attitude of the trajectory) and the dense executed speeds.
    """
    rng = np.random.default_rng(seed)
    p, v, a, yaw = np.array([0.0, 0.0, 1.5]), np.zeros(3), np.zeros(3), 0.0
    cam = config.camera
    traj, t_in, yaw_start = None, 0.0, 0.0
    dist, visible, speeds = [], [], []
    for _ in range(steps):
        result = plan(_inputs(p, yaw, goal, pts, planes, v0=v, a0=a), config, rng)
        if result.ok:
            traj, t_in, yaw_start = result.trajectory, 0.0, yaw
        assert traj is not None
        tt = t_in + np.linspace(0.0, dt, 11)
        speeds.append(np.linalg.norm(traj.sample_clamped(tt[None])[1][0], axis=1))
        t_in += dt
        pose = sample_poses(traj, np.array([[t_in]]), config.yaw_policy, yaw_start, config.min_yaw_speed_mps,
                            clamped=True)
        p, v, a = (x[0, 0] for x in traj.sample_clamped(np.array([[t_in]])))
        yaw = float(pose.yaw_rad[0, 0])
        visible.append(int(cam.in_frustum(camera_point(pts, pose.T_W_C(cam.T_B_C)[0, 0])).sum()))
        dist.append(float(np.linalg.norm(p - goal)))
    return np.array(dist), np.array(visible), np.concatenate(speeds)


def test_perception_aware_agent_arrives_and_sees_more(wall):
    """The goal is 5 m from the only features: the aware agent still gets there (progress floor and
    taper), and sees more features on the way than the perception-agnostic one."""
    pts, planes = wall
    goal = np.array([12.0, -1.0, 1.5])  # the textured wall is at y = 4
    runs = {}
    for name, config in (("aware", CFG), ("agnostic", replace(CFG, k_perc=0.0))):
        dist, visible, speeds = _fly(config, goal, pts, planes, steps=100)
        arrival = int(np.argmin(dist))
        runs[name] = (dist[arrival], visible[: arrival + 1].mean())
        assert speeds.max() <= CFG.limits.max_speed_mps + 1e-9  # the speed limit holds along the flight
        assert speeds.max() > 0.8 * CFG.limits.max_speed_mps  # and the flight uses it
    assert runs["aware"][0] < 0.3 and runs["agnostic"][0] < 0.3
    assert runs["aware"][1] > 1.1 * runs["agnostic"][1]


def test_without_floor_and_taper_the_aware_agent_stops_short(wall):
    """The failure that the progress floor and the taper fix (a strong perception weight)."""
    pts, planes = wall
    goal = np.array([14.0, -2.0, 1.0])  # 6 m from the wall
    strong = replace(CFG, k_perc=0.05)
    dist, _, _ = _fly(replace(strong, progress_floor=0.0, perception_taper_m=0.0), goal, pts, planes, steps=140)
    assert dist.min() > 1.0
    dist, _, _ = _fly(strong, goal, pts, planes, steps=140)
    assert dist.min() < 0.3


def test_taper_and_progress_floor_closed_forms():
    cfg = replace(CFG, k_perc=0.04, perception_taper_m=4.0)
    np.testing.assert_allclose([cfg.perception_weight(d) for d in (0.0, 1.0, 2.0, 4.0, 9.0)],
                               [0.0, 0.04 / 16, 0.01, 0.04, 0.04])
    assert replace(cfg, perception_taper_m=0.0).perception_weight(0.5) == 0.04
    r = np.array([1.0, 0.7, 0.69, -0.2, 0.95])
    np.testing.assert_array_equal(progress_eligible(r, 0.7), [True, True, False, False, True])
    np.testing.assert_array_equal(progress_eligible(r, 0.0), np.ones(5, bool))
    # Every candidate recedes: those within 30 % of the least bad one.
    np.testing.assert_array_equal(progress_eligible(np.array([-1.0, -1.25, -1.35, -2.0]), 0.7),
                                  [True, True, False, False])


def test_scores_apply_the_taper(wall):
    pts, planes = wall
    near = _inputs([0, 0, 1.5], 0.0, [1.0, 0.0, 1.5], pts, planes)  # 1 m from the goal
    far = _inputs([0, 0, 1.5], 0.0, [20.0, 0.0, 1.5], pts, planes)
    trajs = plan(far, CFG, np.random.default_rng(0)).candidates
    s_near, s_far = score_trajectories(trajs, near, CFG), score_trajectories(trajs, far, CFG)
    assert s_far.perception_weight == CFG.k_perc and s_near.perception_weight == CFG.k_perc / 16
    np.testing.assert_allclose(s_near.total, s_near.r_goal + CFG.k_perc / 16 * s_near.r_perc)
    np.testing.assert_array_equal(s_near.visible, s_far.visible)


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
    cfg = config_from_dict(PlannerConfig, {"checks": "all", "progress_floor": 0.5, "perception_taper_m": 0.0,
                                           "limits": {"max_speed_mps": 1.5, "max_vertical_speed_mps": 100.0}})
    assert cfg.checks is CheckStrategy.ALL and cfg.progress_floor == 0.5 and cfg.limits.max_speed_mps == 1.5
    for bad in ({"progress_floor": 1.0}, {"perception_taper_m": -1.0}, {"first_check_chunk": 0},
                {"limits": {"max_speed_mps": 0.0}}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            config_from_dict(PlannerConfig, bad)


def test_required_separation_grows_with_the_relative_uncertainty_up_to_the_cap():
    s = CFG.safety  # d_safe 0.6, k 3, floor 0.1, cap 0.4
    assert required_separation(s, 0.0, 0.0) == pytest.approx(s.d_safe_m + s.separation_margin_min_m)
    assert required_separation(replace(s, separation_margin_min_m=0.0), 0.0, 0.0) == pytest.approx(s.d_safe_m)
    assert required_separation(s, 0.03, 0.04) == pytest.approx(s.d_safe_m + s.separation_sigma_k * 0.05)
    assert required_separation(s, 2.0, 0.0) == pytest.approx(s.d_safe_m + s.separation_margin_max_m)


def test_required_separation_adds_both_tracking_peaks_up_to_their_cap():
    s = CFG.safety  # floor 0.1, tracking cap 0.3
    base = s.d_safe_m + s.separation_margin_min_m
    assert required_separation(s, 0.0, 0.0, 0.12, 0.05) == pytest.approx(base + 0.17)
    assert required_separation(s, 0.03, 0.04, 0.1, 0.0) == pytest.approx(s.d_safe_m + s.separation_sigma_k * 0.05 + 0.1)
    assert required_separation(s, 0.0, 0.0, 0.25, 0.2) == pytest.approx(base + s.separation_tracking_max_m)
    assert required_separation(replace(s, separation_tracking_max_m=0.0), 0.0, 0.0, 0.2, 0.2) == pytest.approx(base)


def test_a_vehicle_that_flies_off_its_plans_is_given_a_wider_berth(wall):
    """The hover 0.75 m beside a straight path: clear with perfect tracking (0.7 m required), not
    once either vehicle's recent peak tracking error is 0.1 m (0.8 m required)."""
    pts, planes = wall
    hover = MinJerkTrajectory([1.0, 0.75, 1.5], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [5.0])
    ahead = MinJerkTrajectory.from_boundary([0.0, 0.0, 1.5], [0, 0, 0], [0, 0, 0], [[2.0, 0.0, 1.5]], 2.0,
                                            vf=[[0, 0, 0]], af=[[0, 0, 0]])
    for own, theirs, clear in ((0.0, 0.0, True), (0.0, 0.1, False), (0.1, 0.0, False), (0.05, 0.05, False)):
        nb = Neighbour("b", hover, -0.1, tracking_peak_m=theirs)
        inputs = replace(_inputs([0, 0, 1.5], 0.0, [20, 0, 1.5], pts, planes, neighbours=[nb]), tracking_peak_m=own)
        assert bool(check_trajectories(ahead, inputs, CFG)["inter_agent"][0]) is clear, (own, theirs)
    with pytest.raises(InputError, match="tracking_peak_m"):
        Neighbour("b", hover, -0.1, tracking_peak_m=-0.1)


def test_the_stop_after_a_candidate_must_keep_clear_of_neighbours_too(wall):
    """A candidate that ends at 2 m/s 1 m short of a hovering neighbour keeps 0.7 m over its
    duration, but the stop that must follow covers ~0.8 m: it passes only without the stop check."""
    pts, planes = wall
    hover = MinJerkTrajectory([3.0, 0.0, 1.5], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [5.0])
    fast = MinJerkTrajectory.from_boundary([0.0, 0.0, 1.5], [2.0, 0, 0], [0, 0, 0], [[2.0, 0.0, 1.5]], 1.0,
                                           vf=[[2.0, 0, 0]], af=[[0, 0, 0]])
    inputs = _inputs([0, 0, 1.5], 0.0, [20, 0, 1.5], pts, planes, v0=(2.0, 0, 0),
                     neighbours=[Neighbour("b", hover, -0.1)])
    for stop_check, clear in ((False, True), (True, False)):
        config = replace(CFG, safety=replace(CFG.safety, stop_check=stop_check))
        assert bool(check_trajectories(fast, inputs, config)["inter_agent"][0]) is clear, stop_check


def test_an_uncertain_neighbour_is_given_a_wider_berth(wall):
    """A neighbour hovering 0.75 m beside a straight path (1.25 m away now): clear at d_safe, not
    once the relative position is uncertain by 0.1 m (3 sigma: 0.9 m required)."""
    pts, planes = wall
    hover = MinJerkTrajectory([1.0, 0.75, 1.5], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [5.0])
    ahead = MinJerkTrajectory.from_boundary([0.0, 0.0, 1.5], [0, 0, 0], [0, 0, 0], [[2.0, 0.0, 1.5]], 2.0,
                                            vf=[[0, 0, 0]], af=[[0, 0, 0]])
    for sigma_nb, clear in ((0.0, True), (0.1, False)):
        nb = Neighbour("b", hover, -0.1, position_sigma_m=sigma_nb)
        inputs = _inputs([0, 0, 1.5], 0.0, [20, 0, 1.5], pts, planes, neighbours=[nb])
        assert bool(check_trajectories(ahead, inputs, CFG)["inter_agent"][0]) is clear
    with pytest.raises(InputError, match="position_sigma_m"):
        Neighbour("b", hover, -0.1, position_sigma_m=float("nan"))


def test_a_neighbours_known_peak_speed_is_used_as_given(wall):
    """``Neighbour.peak_speed_mps`` (the agent computes it once per received plan) replaces the
    planner's own computation: the same verdicts when it is the true figure; a larger bound only
    makes the check more cautious (it widens the sample spacing's bound)."""
    from agent.collision import peak_speed

    pts, planes = wall
    crossing = MinJerkTrajectory.from_boundary([2.0, -1.0, 1.5], [0, 0, 0], [0, 0, 0], [[2.0, 1.0, 1.5]], 3.0,
                                               vf=[[0, 0, 0]], af=[[0, 0, 0]])
    v = float(peak_speed(crossing)[0])
    base = _inputs([0, 0, 1.5], 0.0, [20, 0, 1.5], pts, planes, neighbours=[Neighbour("b", crossing, 0.0)])
    cands = plan(base, CFG, np.random.default_rng(4)).candidates
    want = check_trajectories(cands, base, CFG)["inter_agent"]
    given = replace(base, neighbours=(Neighbour("b", crossing, 0.0, peak_speed_mps=v),))
    np.testing.assert_array_equal(check_trajectories(cands, given, CFG)["inter_agent"], want)
    assert 0 < want.sum() < cands.n  # the neighbour's path cuts some candidates, not all
    with pytest.raises(InputError, match="peak_speed_mps"):
        Neighbour("b", crossing, -0.5, peak_speed_mps=-1.0)


def test_obstacle_clearance_grows_with_the_tracking_error_beyond_the_depth_margin(wall):
    """A straight path 1 m beside a wall (in view): clear at the default clearance (0.25 m radius
    + 0.15 m margin) and with a tracking error the margin covers (0.1 m); not with 0.3 m (the
    clearance grows to 0.25 + min(0.3, 0.15 + 0.15) = 0.55 m, which the depth image's footprint
    test no longer proves free this close to the wall); capped there."""
    pts, planes = wall
    beside = [*planes, ((0.0, 1.0, 0.0), (0.0, -1.0, 0.0))]  # a wall along the path, at y = 1
    path = MinJerkTrajectory.from_boundary([0.0, 0.0, 1.5], [1.0, 0, 0], [0, 0, 0], [[4.5, 0.0, 1.5]], 3.0,
                                           vf=[[1.0, 0, 0]], af=[[0, 0, 0]])
    base = _inputs([0, 0, 1.5], 0.0, [20, 0, 1.5], pts, beside, v0=[1.0, 0, 0])
    assert CFG.safety.tracking_margin_max_m == 0.15  # on by default (see docs/planner.md)
    verdict = {err: bool(check_trajectories(path, replace(base, tracking_error_m=err), CFG)["static"][0])
               for err in (0.0, 0.1, 0.3, 5.0)}
    assert verdict == {0.0: True, 0.1: True, 0.3: False, 5.0: False}
    off = replace(CFG, safety=replace(CFG.safety, tracking_margin_max_m=0.0))
    assert bool(check_trajectories(path, replace(base, tracking_error_m=0.3), off)["static"][0])  # not added
    with pytest.raises(InputError, match="tracking_error_m"):
        replace(base, tracking_error_m=-0.1)


def test_the_default_clearance_covers_every_error_a_plan_starts_from_the_reference_with():
    # Beyond the threshold a replan starts from the measured state (no offset to cover).
    from agent.agent_config import AgentConfig

    cfg = AgentConfig()
    s = cfg.planner.safety
    assert s.depth_margin_m + s.tracking_margin_max_m == pytest.approx(cfg.behaviour.tracking_error_threshold_m)


def test_neighbour_views_in_batches_equal_one_call_per_neighbour(rng):
    from agent.attitude import camera_poses
    from agent.camera import CameraConfig
    from agent.planner_scoring import _neighbour_views

    cfg = PlannerConfig()
    tilted = replace(cfg.camera, pitch_down_rad=0.3, mount_position_B_m=(0.1, 0.0, 0.05))
    assert isinstance(tilted, CameraConfig)
    nbs = []
    for q in range(7):
        p0 = rng.uniform(-5, 5, 3)
        # Moving, hovering (held yaw at low speed) and ended (start far in the past) neighbours.
        pf = p0 if q == 3 else p0 + rng.uniform(-3, 3, 3)
        traj = MinJerkTrajectory.from_boundary(p0, rng.normal(0, 0.5, 3), [0, 0, 0], [pf], rng.uniform(1, 3))
        nbs.append(Neighbour(f"n{q}", traj, -5.0 if q == 5 else rng.uniform(-0.5, 0.0),
                             (YawPolicy.HOLD, YawPolicy.VELOCITY)[q % 2], rng.uniform(-3, 3),
                             camera=tilted if q in (2, 6) else None))
    inputs = PlannerInputs([0, 0, 1.5], [0, 0, 0], [0, 0, 0], 0.0, np.eye(4), [5, 0, 1.5], rng.uniform(-5, 5, (50, 3)),
                           None, tuple(nbs))
    t = np.sort(rng.uniform(0, 3, (20, 10)), axis=1)
    views = _neighbour_views(inputs, cfg, t)
    assert len(views) == 7
    for nb, view in zip(nbs, views, strict=True):
        cam = nb.camera or cfg.camera
        one = camera_poses(nb.trajectory, (t - nb.start_rel_s).reshape(1, -1), nb.yaw_policy, nb.yaw_rad, cam.T_B_C,
                           cfg.min_yaw_speed_mps)
        np.testing.assert_array_equal(view.T_W_C, one.reshape(20, 10, 4, 4))
        assert view.camera is cam
