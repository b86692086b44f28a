"""The evasive brake (agent.evasive_brake): a stop above or below the brake's end point when the
brake would come too close to a neighbour. Known answers: the stops' boundary states in closed
form, clearances against a dense independent sampling of both trajectories, and the plain
brake wherever nothing is gained."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.brake import brake_trajectory
from agent.evasive_brake import DURATION_FACTORS, MIN_DURATION_S, dodge_stops, evasive_brake
from agent.feasibility import HalfSpace, InputFeasibility
from agent.geometry import make_transform, rot_z
from agent.planner import Neighbour, PlannerInputs, check_trajectories, neighbour_shortfall, required_separation
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory
from launch_scripts.planner_scenes import render_depth, wall_scene

BASE = PlannerConfig()
CFG = replace(BASE, safety=replace(BASE.safety, evasive_climb_m=0.5))  # (off by default)
P0, V0 = np.array([0.0, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])


@pytest.fixture(scope="module")
def wall():
    return wall_scene(np.random.default_rng(3), 1500)


def _inputs(wall, neighbours, p0=P0, v0=V0, past=True):
    """The current view, and (``past``) one from 3 m back along the way we came: the space just
    above and below a short brake is outside the current view's vertical field."""
    pts, planes = wall
    T_W_B = make_transform(rot_z(0.0), p0)
    depth = render_depth(planes, [], T_W_B @ CFG.camera.T_B_C, CFG.camera)
    earlier = make_transform(rot_z(0.0), np.asarray(p0, float) - [3.0, 0.0, 0.0])
    views = (render_depth(planes, [], earlier @ CFG.camera.T_B_C, CFG.camera),) if past else ()
    return PlannerInputs(np.asarray(p0, float), np.asarray(v0, float), np.zeros(3), 0.0, T_W_B, [20.0, 0.0, 1.5],
                         pts, depth, tuple(neighbours), past_depth=views)


def _oncoming(z_m: float, x0_m: float = 3.0) -> Neighbour:
    """A neighbour flying straight at us (and through where we stop) at 2 m/s along x, at
    height ``z_m``: a plan made before ours came into conflict with it."""
    z = np.zeros((1, 3))
    traj = MinJerkTrajectory(np.array([[x0_m, 0.0, z_m]]), np.array([[-2.0, 0.0, 0.0]]), z, z, z, z, np.array([3.0]))
    return Neighbour("b", traj, 0.0)


def _min_distance(ours: MinJerkTrajectory, nb: Neighbour, horizon_s: float = 6.0) -> float:
    """Both trajectories sampled every 1 ms and held at their ends (independent of the bound)."""
    t = np.arange(0.0, horizon_s, 1e-3)
    mine = ours.position_clamped(t[None, :])[0]
    theirs = nb.trajectory.position_clamped((t - nb.start_rel_s)[None, :])[0]
    return float(np.linalg.norm(mine - theirs, axis=1).min())


def test_dodges_stop_at_rest_above_and_below_the_brakes_end():
    a0 = np.array([0.3, -0.2, 0.1])
    brake = brake_trajectory(P0, V0, a0, CFG.limits)
    T = float(brake.duration_s[0])
    end = P0 + V0 * T / 2 + a0 * T**2 / 12  # the free-end stop (agent.brake)
    np.testing.assert_allclose(brake.final_state()[0][0], end, atol=1e-12)
    dodges, climbs = dodge_stops(brake, 0.5)
    k = len(DURATION_FACTORS)
    np.testing.assert_array_equal(climbs, np.repeat([0.25, -0.25, 0.5, -0.5], k))
    np.testing.assert_allclose(dodges.duration_s, np.tile(max(T, MIN_DURATION_S) * np.array(DURATION_FACTORS), 4))
    p, v, a = dodges.final_state()
    np.testing.assert_allclose(p, end + np.outer(climbs, [0, 0, 1]), atol=1e-9)
    np.testing.assert_allclose(np.c_[v, a], 0.0, atol=1e-9)
    for x, want in ((dodges.p0, P0), (dodges.v0, V0), (dodges.a0, a0)):
        np.testing.assert_allclose(x, np.broadcast_to(want, (4 * k, 3)), atol=1e-12)


@pytest.mark.parametrize(("z_nb", "way"), [(1.4, 1.0), (1.6, -1.0)])
def test_head_on_the_brake_climbs_over_or_dives_under_the_neighbour(wall, z_nb, way):
    """Head-on at 3.5 m/s closing, 3 m apart: the plain brake stops inside d_safe of the
    neighbour's; the evasive one leaves vertically, away from the neighbour's height, passes every
    other check and keeps the required separation, by a dense sampling too."""
    nb = _oncoming(z_nb)
    inputs = _inputs(wall, [nb])
    choice = evasive_brake(P0, V0, np.zeros(3), inputs, CFG)
    brake = brake_trajectory(P0, V0, np.zeros(3), CFG.limits)
    assert choice.brake_shortfall_m == pytest.approx(float(neighbour_shortfall(brake, inputs, CFG)[0]))
    assert choice.brake_shortfall_m < 0.0 and _min_distance(brake, nb) < CFG.safety.d_safe_m
    assert choice.evades and choice.climb_m == pytest.approx(way * CFG.safety.evasive_climb_m)
    assert choice.shortfall_m >= choice.brake_shortfall_m + CFG.safety.least_shortfall_gain_m
    verdict = check_trajectories(choice.trajectory, inputs, CFG)
    assert verdict["dynamic"][0] == int(InputFeasibility.FEASIBLE) and verdict["position"][0] and verdict["static"][0]
    # The shortfall is a lower bound: by a dense sampling the evasive stop keeps at least the
    # required separation plus its shortfall, and more than the plain brake.
    d_req = required_separation(CFG.safety, 0.0, 0.0)
    assert _min_distance(choice.trajectory, nb) >= d_req + min(0.0, choice.shortfall_m) - 1e-9
    assert _min_distance(choice.trajectory, nb) > _min_distance(brake, nb) + CFG.safety.least_shortfall_gain_m
    end = choice.trajectory.final_state()[0][0]
    np.testing.assert_allclose(end, brake.final_state()[0][0] + [0, 0, choice.climb_m], atol=1e-9)


def test_the_least_climb_that_clears_the_neighbour_is_flown(wall):
    """d_safe 0.3 m (0.4 m required with the estimation floor), a neighbour 0.25 m lower: half the
    climb (0.25 m) clears it, by a dense sampling too, and is flown although the full climb
    would keep more; the full climb is flown where only it comes near enough (0.1 m lower)."""
    config = replace(CFG, safety=replace(CFG.safety, d_safe_m=0.3))
    d_req = required_separation(config.safety, 0.0, 0.0)
    for z_nb, want in ((1.25, 0.25), (1.4, 0.5)):
        nb = _oncoming(z_nb)
        inputs = _inputs(wall, [nb])
        choice = evasive_brake(P0, V0, np.zeros(3), inputs, config)
        assert choice.climb_m == pytest.approx(want) and choice.brake_shortfall_m < 0.0
        dodges, climbs = dodge_stops(brake_trajectory(P0, V0, np.zeros(3), config.limits), 0.5)
        shorts = neighbour_shortfall(dodges, inputs, config)
        if want == 0.25:
            assert choice.shortfall_m >= 0.0 and _min_distance(choice.trajectory, nb) >= d_req
            assert shorts[climbs == 0.5].max() > choice.shortfall_m  # more clearance, not flown
        else:
            assert shorts[np.abs(climbs) == 0.25].max() < 0.0  # half the climb does not clear it


def test_the_plain_brake_stays_where_it_keeps_clear_or_nothing_is_gained(wall):
    """Far from the neighbour, alone, or switched off: the plain brake, coefficient for
    coefficient."""
    brake = brake_trajectory(P0, V0, np.zeros(3), CFG.limits)
    far = _inputs(wall, [_oncoming(1.5, x0_m=15.0)])
    alone = _inputs(wall, [])
    off = BASE  # the default: off
    assert BASE.safety.evasive_climb_m == 0.0
    head_on = _inputs(wall, [_oncoming(1.4)])
    for inputs, config in ((far, CFG), (alone, CFG), (head_on, off)):
        choice = evasive_brake(P0, V0, np.zeros(3), inputs, config)
        assert not choice.evades and choice.climb_m == 0.0
        for name in ("p0", "v0", "a0", "alpha", "beta", "gamma", "duration_s"):
            np.testing.assert_array_equal(getattr(choice.trajectory, name), getattr(brake, name))
    assert evasive_brake(P0, V0, np.zeros(3), far, CFG).brake_shortfall_m >= 0.0
    assert np.isinf(evasive_brake(P0, V0, np.zeros(3), alone, CFG).brake_shortfall_m)


def test_a_ceiling_rules_the_climb_out(wall):
    """A ceiling 0.3 m above the start (the vehicle radius is 0.25 m): no climb passes the
    half-space check. Under a lower neighbour the descent gains nothing: the plain brake; under a
    higher one, the descent is still the way out."""
    ceiling = HalfSpace(point_W=(0.0, 0.0, 1.8), normal=(0.0, 0.0, -1.0))
    config = replace(CFG, safety=replace(CFG.safety, half_spaces=(*CFG.safety.half_spaces, ceiling)))
    brake = brake_trajectory(P0, V0, np.zeros(3), CFG.limits)
    dodges, climbs = dodge_stops(brake, config.safety.evasive_climb_m)
    verdict = check_trajectories(dodges, _inputs(wall, []), config)
    np.testing.assert_array_equal(verdict["position"], climbs < 0.0)
    low = evasive_brake(P0, V0, np.zeros(3), _inputs(wall, [_oncoming(1.3)]), config)
    assert low.climb_m <= 0.0
    high = evasive_brake(P0, V0, np.zeros(3), _inputs(wall, [_oncoming(1.6)]), config)
    assert high.climb_m == pytest.approx(-config.safety.evasive_climb_m)


def test_a_stop_into_space_no_view_has_seen_is_not_flown(wall):
    """Without the earlier view, 0.5 m above or below the short brake's end is outside the
    current view's vertical field, and unknown is not free; 0.25 m stays within the ball around
    the start that the depth check takes as free (``start_free_radius_m``)."""
    inputs = _inputs(wall, [_oncoming(1.4)], past=False)
    brake = brake_trajectory(P0, V0, np.zeros(3), CFG.limits)
    dodges, climbs = dodge_stops(brake, CFG.safety.evasive_climb_m)
    static = check_trajectories(dodges, inputs, CFG)["static"]
    assert not static[np.abs(climbs) == 0.5].any() and static[np.abs(climbs) == 0.25].any()
    assert static[np.abs(climbs) == 0.5].size and check_trajectories(dodges, _inputs(wall, []), CFG)["static"].all()
    assert abs(evasive_brake(P0, V0, np.zeros(3), inputs, CFG).climb_m) <= 0.25
