"""When no candidate keeps the required separation: fly the one that falls least short, if it
beats the brake (SafetyConfig.least_shortfall). Checked against plain loops over
agent.collision.neighbour_separation and against the planner with the fallback switched off."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.brake import brake_trajectory, terminal_stops
from agent.collision import inter_agent_clear, neighbour_separation, separation_shortfall
from agent.feasibility import InputFeasibility
from agent.geometry import make_transform, rot_z
from agent.planner import (
    CheckOutcome,
    Neighbour,
    PlannerInputs,
    PlanStatus,
    check_trajectories,
    neighbours_clear,
    plan,
    required_separation,
)
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory
from launch_scripts.planner_scenes import render_depth, wall_scene

CFG = PlannerConfig()


@pytest.fixture(scope="module")
def wall():
    return wall_scene(np.random.default_rng(3), 1500)


def _line(p0, p1, T):
    return MinJerkTrajectory.from_boundary(p0, [0, 0, 0], [0, 0, 0], [p1], T, vf=[[0, 0, 0]], af=[[0, 0, 0]])


def _inputs(pts, planes, p0, v0, neighbours):
    T_W_B = make_transform(rot_z(0.0), p0)
    depth = render_depth(planes, [], T_W_B @ CFG.camera.T_B_C, CFG.camera)
    return PlannerInputs(np.asarray(p0, float), np.asarray(v0, float), np.zeros(3), 0.0, T_W_B, [20.0, 0.0, 1.5],
                         pts, depth, tuple(neighbours))


def test_shortfall_is_the_least_bound_less_the_requirement_over_neighbours(rng):
    """Batch equals a plain loop over candidates and neighbours; >= 0 exactly where the check
    passes without the escape rule (the candidates here start outside every requirement)."""
    n = 40
    ends = np.c_[rng.uniform(1.0, 4.0, n), rng.uniform(-2.0, 2.0, n), rng.uniform(1.0, 2.0, n)]
    trajs = MinJerkTrajectory.from_boundary([0.0, 0.0, 1.5], [1.0, 0, 0], [0, 0, 0], ends, rng.uniform(1.0, 3.0, n))
    nbs = [(_line([3.0, 2.5, 1.5], [1.0, 1.5, 1.5], 2.0), -0.3, None, 0.9),
           (_line([4.0, -3.0, 1.4], [4.5, -1.0, 1.6], 2.5), 0.2, None, 0.7)]
    got = separation_shortfall(trajs, nbs, 0.6, 0.1)
    for k in range(n):
        one = trajs.take(k)
        want = min(neighbour_separation(one, nb, start, 0.1)[0][0] - d for nb, start, _, d in nbs)
        assert got[k] == pytest.approx(want, abs=1e-12)
    assert (got >= 0).any() and (got < 0).any()
    np.testing.assert_array_equal(got >= 0, inter_agent_clear(trajs, nbs, 0.6, 0.1))
    assert np.isinf(separation_shortfall(trajs, [], 0.6, 0.1)).all()
    # A later start (the stops after a batch) shifts each neighbour's start as in the check.
    t0 = rng.uniform(0.0, 1.0, n)
    later = separation_shortfall(trajs, nbs, 0.6, 0.1, t0_s=t0)
    for k in range(0, n, 7):
        want = min(neighbour_separation(trajs.take(k), nb, start - t0[k], 0.1)[0][0] - d for nb, start, _, d in nbs)
        assert later[k] == pytest.approx(want, abs=1e-12)


def _head_on(pts, planes, d_safe_m):
    """Flying +x at 1.5 m/s at a neighbour that flies straight at us at 2 m/s, 3 m ahead: with a
    wide d_safe nothing clears it, and a brake stops right in its path."""
    config = replace(CFG, safety=replace(CFG.safety, d_safe_m=d_safe_m))
    nb = Neighbour("b", _line([3.0, 0.0, 1.5], [-3.0, 0.0, 1.5], 3.0), -0.1)
    return _inputs(pts, planes, [0.0, 0.0, 1.5], [1.5, 0.0, 0.0], [nb]), config


def _by_loop(result, inputs, config):
    """The fallback written plainly: among candidates that failed the inter-agent check alone,
    the largest shortfall of candidate and terminal stop, if it beats the brake's by the gain."""
    s = config.safety
    nbs = [(nb.trajectory, nb.start_rel_s, None,
            required_separation(s, inputs.position_sigma_m, nb.position_sigma_m, inputs.tracking_peak_m,
                                nb.tracking_peak_m)) for nb in inputs.neighbours]
    brake = brake_trajectory(inputs.p0_W, inputs.v0_W, inputs.a0_W, config.limits)
    brake_short = separation_shortfall(brake, nbs, s.d_safe_m, s.collision_spacing_m)[0]
    best, best_key = -1, None
    rank = {int(c): k for k, c in enumerate(result.order)}
    for c in range(result.candidates.n):
        if not (result.dynamic[c] == InputFeasibility.FEASIBLE and result.position[c] == CheckOutcome.PASS
                and result.static[c] == CheckOutcome.PASS and result.inter_agent[c] == CheckOutcome.FAIL):
            continue
        one = result.candidates.take(c)
        stop = terminal_stops(one, s.stop_decel_mps2, s.stop_overshoot_s)
        short = min(separation_shortfall(one, nbs, s.d_safe_m, s.collision_spacing_m)[0],
                    separation_shortfall(stop, nbs, s.d_safe_m, s.collision_spacing_m, t0_s=one.duration_s)[0])
        key = (short, -rank[c])
        if best_key is None or key > best_key:
            best, best_key = c, key
    if best < 0 or best_key[0] < brake_short + s.least_shortfall_gain_m:
        return -1, brake_short
    return best, brake_short


def test_head_on_flies_the_least_short_candidate_not_the_brake(wall):
    pts, planes = wall
    inputs, config = _head_on(pts, planes, 2.0)
    off = replace(config, safety=replace(config.safety, least_shortfall=False))
    for seed in range(4):
        result = plan(inputs, config, np.random.default_rng(seed))
        braking = plan(inputs, off, np.random.default_rng(seed))
        assert braking.status is PlanStatus.NO_FEASIBLE_CANDIDATE and not braking.ok
        want, brake_short = _by_loop(braking, inputs, config)
        assert want >= 0, "the scene must leave a candidate that beats the brake"
        assert result.status is PlanStatus.LEAST_SHORTFALL and result.ok and result.index == want
        assert result.trajectory is not None and result.inter_agent[want] == CheckOutcome.FAIL
        # The same verdicts otherwise: the fallback only reads them.
        for name in ("dynamic", "position", "static", "inter_agent"):
            np.testing.assert_array_equal(getattr(result, name), getattr(braking, name))
        # It turns away: by the end its stop is farther from the neighbour's path than the brake's.
        end = result.trajectory.position_clamped(np.array([[result.trajectory.duration_s[0]]]))[0, 0]
        assert abs(end[1]) > 0.3 and brake_short < -1.0


def test_the_brake_stays_when_it_keeps_the_most_clearance(wall):
    """At rest 1 m behind a hovering neighbour with d_safe 1.5 m: every candidate in the camera's
    view closes in, staying put does not, so the step brakes (holds) as before."""
    pts, planes = wall
    config = replace(CFG, safety=replace(CFG.safety, d_safe_m=1.5))
    nb = Neighbour("b", _line([1.0, 0.0, 1.5], [1.0, 0.0, 1.5], 2.0), -0.1)
    inputs = _inputs(pts, planes, [0.0, 0.0, 1.5], [0.0, 0.0, 0.0], [nb])
    result = plan(inputs, config, np.random.default_rng(0))
    assert result.status is PlanStatus.NO_FEASIBLE_CANDIDATE and result.index == -1
    assert (result.inter_agent == CheckOutcome.FAIL).any()
    assert _by_loop(result, inputs, config)[0] == -1


def test_the_recheck_is_the_planners_inter_agent_check_alone(wall, rng):
    """neighbours_clear (the runtime's recheck) gives check_trajectories' inter-agent verdict on a
    batch, and a plain loop over single trajectories gives the same; some pass and some fail."""
    pts, planes = wall
    inputs, config = _head_on(pts, planes, 0.6)
    n = 48
    ends = np.c_[rng.uniform(0.5, 4.0, n), rng.uniform(-3.0, 3.0, n), rng.uniform(1.0, 2.0, n)]
    trajs = MinJerkTrajectory.from_boundary(inputs.p0_W, inputs.v0_W, inputs.a0_W, ends, rng.uniform(1.0, 3.0, n))
    got = neighbours_clear(trajs, inputs, config)
    np.testing.assert_array_equal(got, check_trajectories(trajs, inputs, config)["inter_agent"])
    np.testing.assert_array_equal(got, [neighbours_clear(trajs.take(k), inputs, config)[0] for k in range(n)])
    assert got.any() and not got.all()
    # No neighbours: nothing to keep clear of.
    assert neighbours_clear(trajs, replace(inputs, neighbours=()), config).all()
