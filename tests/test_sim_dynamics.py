"""Quadrotor dynamics and the PX4-like cascade: tracking, limits, ground contact, closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.primitives import MinJerkTrajectory
from protocol.errors import ConfigError, InputError
from sim_world.dynamics import Quadrotor, QuadrotorFleet, QuadrotorParams, QuadrotorState, Setpoint

P = QuadrotorParams()


def hovering(p, yaw=0.0, params=P, rng=None):
    return Quadrotor(params, QuadrotorState.hovering(p, yaw, params.gravity_mps2), rng)


def _track(params: QuadrotorParams, pf=(4.0, 2.5, 2.5), duration_s=3.0) -> tuple[np.ndarray, float]:
    """Fly a minimum-jerk move with p/v/a/yaw setpoints at 50 Hz; position errors and peak speed."""
    p0, pf = np.array([0.0, 0.0, 1.5]), np.asarray(pf, dtype=float)
    traj = MinJerkTrajectory.from_boundary(p0[None], np.zeros((1, 3)), np.zeros((1, 3)), pf[None], [duration_s],
                                           vf=np.zeros((1, 3)), af=np.zeros((1, 3)))
    q = hovering(p0, params=params)
    dt = 0.02
    errors = []
    for k in range(int((duration_s + 3.0) / dt)):
        t = k * dt
        p, v, a = (x[0] for x in traj.sample_clamped(t))
        s = q.step(dt, Setpoint(p_W=p, v_W=v, a_W=a, yaw_rad=0.0), True)
        errors.append(np.linalg.norm(s.p_W - traj.sample_clamped(t + dt)[0][0]))
    assert abs(q.state.yaw_rad) < 0.02
    speeds = np.linalg.norm(traj.velocity(np.linspace(0, duration_s, 301))[0], axis=-1)
    return np.array(errors), float(speeds.max())


def _lag_bound(params: QuadrotorParams, peak_speed: float) -> float:
    """Position lag of the cascade at speed v: the attitude and actuator lags delay the acceleration
    feed-forward by tau = 1/K_att + tau_rate + tau_thrust (a lag of at most tau v), and undamped
    drag k v needs the loops' error e_p = k v / (K_p K_v)."""
    tau = 1.0 / params.att_gain_roll_pitch + params.rate_time_constant_s + params.thrust_time_constant_s
    return tau * peak_speed + params.drag_per_s * peak_speed / (params.pos_gain_xy * params.vel_p_xy)


@pytest.mark.parametrize("drag", [0.0, P.drag_per_s])
def test_tracks_an_aggressive_minimum_jerk_trajectory_within_the_lag_bound(drag):
    params = QuadrotorParams(drag_per_s=drag)
    errors, peak_speed = _track(params)
    assert peak_speed > 2.5  # an aggressive reference: 4.8 m in 3 s, 2.6 m/s^2
    bound = _lag_bound(params, peak_speed)
    assert errors.max() < bound, (errors.max(), bound)
    assert errors[-1] < 0.1  # and it comes back to the end point (the integrator unwinds slowly, as in PX4)


def test_tracks_a_gentle_minimum_jerk_trajectory_closely():
    errors, _ = _track(P, pf=(2.0, 1.0, 2.0), duration_s=6.0)
    assert errors.max() < 0.1, errors.max()
    assert errors[-1] < 0.03


def test_takeoff_from_rest_and_hover():
    q = Quadrotor.resting(P, [1.0, -2.0], yaw_rad=0.7)
    assert q.on_ground
    assert q.state.p_W[2] == pytest.approx(P.landing_gear_height_m)
    target = np.array([1.0, -2.0, 2.0])
    for _ in range(int(12.0 / 0.02)):
        s = q.step(0.02, Setpoint(p_W=target, yaw_rad=0.7), True)
    assert not q.on_ground
    np.testing.assert_allclose(s.p_W, target, atol=0.01)
    assert s.thrust_mps2 == pytest.approx(P.gravity_mps2, rel=1e-3)  # hover thrust is g
    np.testing.assert_allclose(s.R_W_B[:, 2], [0, 0, 1], atol=1e-3)
    assert s.yaw_rad == pytest.approx(0.7, abs=1e-3)


def test_armed_without_setpoint_on_ground_idles_and_stays():
    q = Quadrotor.resting(P, [0.0, 0.0])
    for _ in range(100):
        s = q.step(0.02, None, True)
    assert q.on_ground
    assert s.p_W[2] == pytest.approx(P.landing_gear_height_m)
    assert s.thrust_mps2 == pytest.approx(P.thrust_min_mps2, rel=1e-3)


def test_disarmed_vehicle_falls_as_an_independent_ode_solver_predicts_and_rests_level():
    from scipy.integrate import solve_ivp

    q = hovering([0.0, 0.0, 3.0], yaw=1.0)
    s = q.step(0.5, None, False)
    # Motors off: thrust decays from g with the thrust lag, drag acts on the falling body.
    tau, k, g = P.thrust_time_constant_s, P.drag_per_s, P.gravity_mps2
    sol = solve_ivp(lambda t, y: [y[1], g * math.exp(-t / tau) - g - k * y[1]], (0, 0.5), [3.0, 0.0],
                    rtol=1e-10, atol=1e-12)
    assert s.p_W[2] == pytest.approx(sol.y[0, -1], abs=0.02)
    assert s.v_W[2] == pytest.approx(sol.y[1, -1], abs=0.05)
    for _ in range(100):
        s = q.step(0.02, None, False)
    assert q.on_ground
    np.testing.assert_allclose(s.v_W, 0.0)
    np.testing.assert_allclose(s.R_W_B[:, 2], [0, 0, 1], atol=1e-12)
    assert s.yaw_rad == pytest.approx(1.0, abs=1e-6)
    assert s.thrust_mps2 < 1e-9


def test_setpoint_lost_in_air_holds_position():
    q = hovering([0.0, 0.0, 2.0])
    for _ in range(50):
        q.step(0.02, Setpoint(v_W=[1.0, 0.0, 0.0]), True)
    p_lost = q.state.p_W.copy()
    for _ in range(400):
        s = q.step(0.02, None, True)
    # It brakes, overshoots a little, and comes back to where the setpoint stopped.
    np.testing.assert_allclose(s.p_W, p_lost, atol=0.02)


def test_open_loop_acceleration_obeys_the_drag_law():
    # Acceleration-only x axis: the thrust vector is a + g e_z, so once the attitude has caught up
    # the vehicle obeys v' = a - k v exactly.
    q = hovering([0.0, 0.0, 2.0])
    a, dt = 1.0, 0.02
    v = []
    for _ in range(150):
        s = q.step(dt, Setpoint(a_W=[a, np.nan, np.nan], p_W=[np.nan, 0.0, 2.0]), True)
        v.append(s.v_W[0])
    v = np.array(v)
    dv = np.gradient(v, dt)[50:-1]
    np.testing.assert_allclose(dv, a - P.drag_per_s * v[50:-1], atol=2e-3)


def test_per_axis_setpoint_velocity_x_position_z():
    q = hovering([0.0, 0.0, 1.0])
    for _ in range(300):
        s = q.step(0.02, Setpoint(p_W=[np.nan, np.nan, 2.0], v_W=[1.5, 0.0, np.nan]), True)
    assert s.v_W[0] == pytest.approx(1.5, abs=0.01)
    assert s.p_W[2] == pytest.approx(2.0, abs=0.02)


def test_speed_tilt_rate_and_thrust_limits_hold():
    params = QuadrotorParams(vel_max_xy_mps=5.0)
    q = hovering([0.0, 0.0, 2.0], params=params)
    max_rate = np.zeros(3)
    max_tilt = 0.0
    for _ in range(300):
        s = q.step(0.02, Setpoint(p_W=[100.0, 0.0, 2.0], yaw_rad=3.0), True)
        max_rate = np.maximum(max_rate, np.abs(s.omega_B))
        max_tilt = max(max_tilt, math.acos(np.clip(s.R_W_B[2, 2], -1, 1)))
        assert params.thrust_min_mps2 - 1e-9 <= s.thrust_mps2 <= params.thrust_max_mps2 + 1e-9
    assert np.all(max_rate <= np.array(params.rate_max_radps) + 1e-9)
    assert max_tilt <= params.tilt_max_rad + 0.05
    assert np.linalg.norm(s.v_W[:2]) == pytest.approx(5.0, rel=0.02)


def test_yaw_rate_only_integrates():
    q = hovering([0.0, 0.0, 2.0])
    for _ in range(100):
        s = q.step(0.01, Setpoint(p_W=[0.0, 0.0, 2.0], yaw_rate_radps=0.5), True)
    # After the attitude loop settles the heading follows the integrated setpoint 0.5 t.
    assert s.yaw_rad == pytest.approx(0.5, abs=0.03)
    assert s.omega_B[2] == pytest.approx(0.5, abs=0.02)


def test_constant_wind_is_rejected_with_the_expected_tilt():
    w = 3.0
    params = QuadrotorParams(wind_mean_mps=(w, 0.0, 0.0))
    q = hovering([0.0, 0.0, 2.0], params=params)
    for _ in range(1500):
        s = q.step(0.02, Setpoint.hold([0.0, 0.0, 2.0], 0.0), True)
    np.testing.assert_allclose(s.p_W, [0, 0, 2.0], atol=0.02)
    # Still in the air: the thrust leans into the wind to cancel the drag k w, tan(tilt) = k w / g.
    assert s.R_W_B[0, 2] / s.R_W_B[2, 2] == pytest.approx(-params.drag_per_s * w / params.gravity_mps2, rel=1e-3)


def test_gusts_are_seeded_and_move_the_vehicle():
    params = QuadrotorParams(gust_sigma_mps=2.0)
    runs = []
    for seed in (1, 1, 2):
        q = hovering([0.0, 0.0, 2.0], params=params, rng=np.random.default_rng(seed))
        for _ in range(200):
            s = q.step(0.02, Setpoint.hold([0.0, 0.0, 2.0]), True)
        runs.append(s.p_W)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.linalg.norm(runs[0] - runs[2]) > 1e-3
    assert np.linalg.norm(runs[0] - [0, 0, 2.0]) > 1e-3


def test_rests_on_a_terrain_function():
    def ground(xy):
        return 0.5 + 0.1 * xy[:, 0]

    q = Quadrotor.resting(P, [2.0, 0.0], ground=ground)
    assert q.state.p_W[2] == pytest.approx(0.7 + P.landing_gear_height_m)
    q.state = QuadrotorState.hovering([4.0, 0.0, 3.0])
    for _ in range(200):
        s = q.step(0.02, None, False)
    assert q.on_ground
    assert s.p_W[2] == pytest.approx(0.9 + P.landing_gear_height_m)


def test_fleet_equals_individual_vehicles():
    starts = [QuadrotorState.hovering([i, 0.0, 1.0 + 0.1 * i], 0.2 * i) for i in range(3)]
    sps = [Setpoint(p_W=[1.0, 1.0, 2.0], yaw_rad=-0.3), None, Setpoint(v_W=[0.5, -0.5, 0.2])]
    armed = np.array([True, True, False])
    fleet = QuadrotorFleet(P, starts)
    singles = [Quadrotor(P, s) for s in starts]
    for _ in range(40):
        fleet.step(0.02, sps, armed)
        for q, sp, a in zip(singles, sps, armed, strict=True):
            q.step(0.02, sp, a)
    for i, q in enumerate(singles):
        np.testing.assert_allclose(fleet.state(i).p_W, q.state.p_W, atol=1e-12)
        np.testing.assert_allclose(fleet.state(i).R_W_B, q.state.R_W_B, atol=1e-12)
        assert bool(fleet.on_ground[i]) == q.on_ground


def test_substeps_at_the_physics_rate_converge():
    # Stepping 0.1 s at once or in 0.004 s pieces runs the same sub-steps.
    a, b = hovering([0.0, 0.0, 1.0]), hovering([0.0, 0.0, 1.0])
    sp = Setpoint(p_W=[1.0, 0.0, 1.5])
    a.step(0.1, sp, True)
    for _ in range(25):
        b.step(0.004, sp, True)
    np.testing.assert_allclose(a.state.p_W, b.state.p_W, atol=1e-12)


def test_bad_setpoints_and_params_are_rejected():
    with pytest.raises(InputError, match="p_W"):
        Setpoint(p_W=[1.0, 2.0])
    with pytest.raises(InputError, match="v_W"):
        Setpoint(v_W=[np.inf, 0.0, 0.0])
    with pytest.raises(InputError, match="yaw_rad"):
        Setpoint(yaw_rad=float("nan"))
    with pytest.raises(ConfigError, match="physics_rate_hz"):
        QuadrotorParams(physics_rate_hz=100.0)
    with pytest.raises(ConfigError, match="thrust_max_mps2"):
        QuadrotorParams(thrust_max_mps2=9.0)


def test_a_yaw_step_in_steady_wind_does_not_move_the_vehicle():
    # Hovering against a wind needs a tilt. PX4 corrects a heading error about the thrust axis
    # (its reduced attitude keeps the tilt first), so turning on the spot does not swing the tilt
    # around the world z and push the vehicle off its hold; only the rate feed-forward is applied
    # about the world z. Correcting about the world z instead moved it 8.5 cm more here.
    params = QuadrotorParams(wind_mean_mps=(3.0, 0.0, 0.0))
    p0 = np.array([0.0, 0.0, 1.5])
    q = hovering(p0, params=params)
    for _ in range(1500):
        s = q.step(0.02, Setpoint.hold(p0, 0.0), True)
    settled = float(np.linalg.norm(s.p_W - p0))
    worst = 0.0
    for _ in range(200):
        s = q.step(0.02, Setpoint.hold(p0, math.pi - 1e-3), True)
        worst = max(worst, float(np.linalg.norm(s.p_W - p0)))
    assert abs(s.yaw_rad - (math.pi - 1e-3)) < 0.02
    assert worst < settled + 0.01


def test_turning_while_braking_does_not_push_the_vehicle_sideways():
    # A brake tilts the vehicle back; a heading correction about the world z would swing that
    # tilt sideways (0.24 m of lateral error from 1.8 m/s with a 180-degree turn, measured).
    from agent.brake import stop_trajectories

    v0 = 1.8
    stop = stop_trajectories([0.0, 0.0, 1.5], [v0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.6])
    q = hovering([-3.0 * v0, 0.0, 1.5])
    for k in range(150):  # cruise into the brake's start state
        t = k * 0.02
        s = q.step(0.02, Setpoint(p_W=np.array([v0 * (t - 3.0), 0.0, 1.5]), v_W=np.array([v0, 0.0, 0.0]),
                                  a_W=np.zeros(3), yaw_rad=0.0), True)
    lateral = 0.0
    for k in range(150):
        p, v, a = (x[0] for x in stop.sample_clamped(k * 0.02))
        s = q.step(0.02, Setpoint(p_W=p, v_W=v, a_W=a, yaw_rad=math.pi - 1e-3), True)
        lateral = max(lateral, abs(float(s.p_W[1])))
    assert lateral < 0.05
