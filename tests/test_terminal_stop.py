"""Room to stop after a trajectory's end: the stop model, the planner's check, and the vehicle it models."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.brake import brake_trajectory, stop_trajectories, stops_from, terminal_stops
from agent.feasibility import DynamicLimits
from agent.geometry import make_transform, rot_z
from agent.planner import PlannerInputs, check_trajectories
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory
from launch_scripts.planner_scenes import render_depth
from protocol.errors import InputError
from sim_world.dynamics import Quadrotor, QuadrotorParams, QuadrotorState, Setpoint

CFG = PlannerConfig()


def test_batched_stops_equal_one_call_per_start_state():
    rng = np.random.default_rng(4)
    p, v, a = rng.normal(size=(3, 7, 3))
    T = rng.uniform(0.2, 2.0, 7)
    batch = stops_from(p, v, a, T)
    for i in range(7):
        one = stop_trajectories(p[i], v[i], a[i], [T[i]])
        for name in ("p0", "v0", "a0", "alpha", "beta", "gamma", "duration_s"):
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(one, name)[0], rtol=1e-12, atol=1e-12)
    with pytest.raises(InputError):
        stops_from(p, v, a, np.zeros(7))


@pytest.mark.parametrize("speed", [0.0, 0.5, 2.0])
def test_terminal_stop_length_peak_deceleration_and_rest(speed):
    """From a constant-velocity end: distance 0.75 v^2 / d + tau v, peak deceleration at most d, at rest."""
    d, tau = 8.0, 0.2
    v = np.array([speed, 0.0, 0.0])
    traj = MinJerkTrajectory.from_boundary([0.0, 0.0, 1.5], v, [0, 0, 0], [[speed * 1.0, 0.0, 1.5]], [1.0],
                                           vf=[v], af=[[0, 0, 0]])
    stop = terminal_stops(traj, d, tau)
    np.testing.assert_allclose(stop.p0[0], [speed, 0.0, 1.5], atol=1e-9)
    p_end, v_end, a_end = stop.final_state()
    np.testing.assert_allclose(p_end[0, 0] - speed, 0.75 * speed**2 / d + tau * speed, atol=1e-9)
    np.testing.assert_allclose(v_end[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(a_end[0], 0.0, atol=1e-9)
    t = np.linspace(0.0, stop.duration_s[0], 401)
    # A longer stop than 1.5 v / d is gentler: the peak is 1.5 v / T <= d.
    assert np.abs(stop.acceleration(t)[0]).max() <= d + 1e-9
    with pytest.raises(InputError):
        terminal_stops(traj, 0.0, tau)


def _cruise_then_brake(speed: float) -> tuple[float, float]:
    """The simulated vehicle cruises at ``speed`` along x until steady, then flies the agent's own
    brake (:func:`agent.brake.brake_trajectory`) from its reference; (farthest x, brake start)."""
    params = QuadrotorParams()
    x_start = -10.0 * speed  # a 4 s ramp from rest (2 speed metres), then cruise from -8 speed to 0
    q = Quadrotor(params, QuadrotorState.hovering([x_start, 0.0, 1.5], 0.0, params.gravity_mps2))
    ramp = MinJerkTrajectory.from_boundary([x_start, 0.0, 1.5], [0, 0, 0], [0, 0, 0], [[-8.0 * speed, 0.0, 1.5]],
                                           [4.0], vf=[[speed, 0, 0]], af=[[0, 0, 0]])
    dt = 0.02
    for k in range(int(ramp.duration_s[0] / dt)):
        p, v, a = (x[0] for x in ramp.sample_clamped(k * dt))
        q.step(dt, Setpoint(p_W=p, v_W=v, a_W=a, yaw_rad=0.0), True)
    x_ref = -8.0 * speed
    for _ in range(int(8.0 / dt)):  # eight seconds of cruise: the velocity integrator settles
        x_ref += speed * dt
        q.step(dt, Setpoint(p_W=np.array([x_ref, 0.0, 1.5]), v_W=np.array([speed, 0.0, 0.0]), a_W=np.zeros(3),
                            yaw_rad=0.0), True)
    start = np.array([x_ref, 0.0, 1.5])
    brake = brake_trajectory(start, [speed, 0.0, 0.0], np.zeros(3), DynamicLimits())
    farthest = -np.inf
    for k in range(int(3.0 / dt)):
        p, v, a = (x[0] for x in brake.sample_clamped(k * dt))
        s = q.step(dt, Setpoint(p_W=p, v_W=v, a_W=a, yaw_rad=0.0), True)
        farthest = max(farthest, float(s.p_W[0]))
    return farthest, x_ref


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_the_default_stop_model_covers_the_simulated_vehicle_braking(speed):
    """The vehicle overshoots its brake's reference (lag, and the velocity integral that held it
    against drag): it travels 0.28 m from 1 m/s where the brake plans 0.12 m, 0.68 m from 2 m/s
    where it plans 0.36 m. The planner's terminal stop must reach
    at least as far, and not wildly farther (it is clearance every candidate pays for)."""
    farthest, x0 = _cruise_then_brake(speed)
    travelled = farthest - x0
    s = CFG.safety
    modelled = 0.75 * speed**2 / s.stop_decel_mps2 + s.stop_overshoot_s * speed
    brake = brake_trajectory(np.zeros(3), [speed, 0, 0], np.zeros(3), DynamicLimits())
    assert travelled > speed * brake.duration_s[0] / 2 + 0.08  # the overshoot is real
    assert travelled <= modelled <= travelled + 0.2, (travelled, modelled)


def _straight(speed: float, duration_s: float = 1.0) -> MinJerkTrajectory:
    v = [speed, 0.0, 0.0]
    return MinJerkTrajectory.from_boundary([0.0, 0.0, 1.5], v, [0, 0, 0], [[speed * duration_s, 0.0, 1.5]],
                                           [duration_s], vf=[v], af=[[0, 0, 0]])


@pytest.mark.parametrize("stop_check", [True, False])
def test_a_path_that_ends_fast_short_of_a_wall_is_rejected_for_lack_of_room_to_stop(stop_check):
    """A straight 2 m/s path to x = 2 m; a wall across it at x_w. The path keeps its clearance
    (radius 0.25 + margin 0.15) for every x_w > 2.4; its stop reaches x = 2.775 (0.375 m of stop
    and 0.4 m of overshoot), so with the check it passes only beyond 3.175 m."""
    config = replace(CFG, safety=replace(CFG.safety, stop_check=stop_check))
    traj = _straight(2.0)
    T_W_B = make_transform(rot_z(0.0), [0.0, 0.0, 1.5])
    verdict = {}
    for x_wall in (2.6, 3.1, 3.3, 4.0):
        depth = render_depth([((0, 0, 0), (0, 0, 1)), ((x_wall, 0, 0), (-1, 0, 0))], [],
                             T_W_B @ config.camera.T_B_C, config.camera)
        inputs = PlannerInputs([0, 0, 1.5], [2.0, 0, 0], [0, 0, 0], 0.0, T_W_B, [10, 0, 1.5], np.zeros((0, 3)),
                               depth, ())
        verdict[x_wall] = bool(check_trajectories(traj, inputs, config)["static"][0])
    expected = {2.6: not stop_check, 3.1: not stop_check, 3.3: True, 4.0: True}
    assert verdict == expected
