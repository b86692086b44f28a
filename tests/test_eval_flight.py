"""Lockstep flight records and the per-run figures the evaluations compute from them."""

from __future__ import annotations

import numpy as np
import pytest

from launch_scripts.eval_flight import FlightTask, agent_values, flight_metrics, flight_trace, flying_mask
from launch_scripts.lockstep import LockstepConfig, run_lockstep
from protocol.messages import AgentMode


@pytest.fixture(scope="module")
def short_run():
    cfg = LockstepConfig(world="room", n_agents=2, seed=3, duration_s=3.0)
    return run_lockstep(cfg)


def test_mode_log_and_control_rate_separation(short_run):
    r = short_run
    for log in r.mode_log:
        assert log[0][1] == AgentMode.FLYING.value and log[0][0] == 0.0
    assert r.t_mode_s(0, AgentMode.FLYING) == 0.0 and r.t_mode_s(0, AgentMode.LANDED) is None
    # Sampled at every control step (50 Hz): a superset of the camera frames (20 Hz) at the
    # instants both share, every 100 ms (frames at 50 ms, 150 ms, ... fall between two steps).
    control_ns = round(1e9 / r.config.control_rate_hz)
    shared = [f.min_separation_m for f in r.frames_truth if f.t_ns % control_ns == 0]
    assert len(shared) >= len(r.frames_truth) // 2 - 1
    assert r.min_separation_m <= min(shared) + 1e-9 and r.min_separation_m > 0.5


def test_metrics_of_a_short_flight(short_run):
    r = short_run
    mask = flying_mask(r)
    assert mask.shape == (len(r.steps), 2) and mask.all()  # nobody reached the goal in 3 s
    task = FlightTask("room", 3, "x", time_limit_s=3.0, region_xy=((-10.0, -10.0), (10.0, 0.0)))
    m = flight_metrics(r, task)
    a0, a1 = m["agents"]
    vis = np.array([s.visible for s in r.steps])
    assert a0["mean_visible"] == pytest.approx(vis[:, 0].mean())
    assert a0["mean_covisible"] == pytest.approx(np.mean([s.covisible[0, 1] for s in r.steps]))
    assert not a0["reached_goal"] and not m["success"] and a0["t_goal_s"] is None
    # a0 starts at y = -1.5 (inside the region), a1 at y = +1.5 (outside)
    assert a0["region_s"] > 0.0 and a1["region_s"] == 0.0
    goal_dist = np.linalg.norm(r.world.vehicle_state(0).p_W - r.goals[0])
    assert a0["final_error_m"] == pytest.approx(goal_dist)
    assert agent_values([m], "mean_visible") == [pytest.approx((a0["mean_visible"] + a1["mean_visible"]) / 2)]
    tr = flight_trace(r)
    assert tr["p_W"].shape[1:] == (2, 3) and len(tr["seen_by"]) == len(tr["landmarks_W"])
    seen_now = r.frames_truth[-1].visible
    assert np.all((tr["seen_by"][seen_now[0]] & 1) == 1) and np.all(tr["coseen"][seen_now[0] & seen_now[1]])


def test_lockstep_agents_are_fenced_to_the_world_bounds_as_launched_ones_are():
    from agent.feasibility import box_half_spaces

    seen = []
    run_lockstep(LockstepConfig(world="room", n_agents=2, seed=3, duration_s=0.2),
                 on_tick=lambda world, cores, t: seen.append([c.config.planner.safety.half_spaces for c in cores]))
    fence = box_half_spaces([-6.0, -5.0, 0.0], [6.0, 5.0, 3.0])  # sim_world/worlds/room.toml
    assert seen and all(hs[-6:] == fence for hs in seen[-1])
