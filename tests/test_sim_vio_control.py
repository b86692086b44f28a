"""Vehicles that fly on their VIO: drift and injected faults move the true vehicle."""

from __future__ import annotations

import numpy as np

from agent.geometry import invert_transform, make_transform, rot_z
from sim_world.dynamics import Setpoint
from sim_world.world import SimConfig, World, transform_setpoint


def _hover_world(**kw):
    return World("wall", 1, seed=3, config=SimConfig(start_airborne=True, render_depth=False, **kw))


def test_transform_setpoint_matches_the_frame_change():
    T = make_transform(rot_z(0.5), [1.0, 2.0, 3.0])
    sp = transform_setpoint(Setpoint(p_W=np.array([1.0, 0, 0]), v_W=np.array([0.0, 1, 0]), yaw_rad=0.2), T)
    np.testing.assert_allclose(sp.p_W, T[:3, :3] @ [1, 0, 0] + [1, 2, 3])
    np.testing.assert_allclose(sp.v_W, T[:3, :3] @ [0, 1, 0])
    assert np.isclose(sp.yaw_rad, 0.7) and sp.a_W is None
    # a descent at a held horizontal position (PX4's landing setpoint) stays one
    land = transform_setpoint(Setpoint(p_W=np.array([1.0, 0, np.nan]), v_W=np.array([np.nan, np.nan, -0.7])), T)
    np.testing.assert_allclose(land.p_W[:2], T[:2, :2] @ [1, 0] + [1, 2])
    assert np.isnan(land.p_W[2]) and np.isnan(land.v_W[:2]).all() and land.v_W[2] == -0.7


def test_an_injected_fault_moves_the_vehicle_that_flies_on_its_estimate():
    world = _hover_world()
    T_V_B0, _ = world.vio_state(0)
    hold = Setpoint(p_W=T_V_B0[:3, 3].copy(), v_W=np.zeros(3), yaw_rad=0.0)
    world.command_vio(0, hold, armed=True)
    world.step(2.0)
    p_before = world.vehicle_state(0).p_W.copy()
    world.inject_drift(0, [0.5, 0.0, 0.0])
    world.step(6.0)  # the cascade settles in about 5 s (it overshoots by ~5 cm on the way)
    # The estimate holds the setpoint, so the true vehicle moved by minus the fault.
    np.testing.assert_allclose(world.vehicle_state(0).p_W - p_before, [-0.5, 0.0, 0.0], atol=0.03)
    T_V_B, _ = world.vio_state(0)
    np.testing.assert_allclose(T_V_B[:3, 3], hold.p_W, atol=0.03)


def test_vio_state_is_the_estimate_in_the_vio_frame():
    world = _hover_world()
    world.step(1.0)
    frame = world.step(0.05)[0]
    T_V_B, v_V = world.vio_state(0)
    # the VIO message differs only by the frame's small jitter
    np.testing.assert_allclose(T_V_B[:3, 3], frame.vio[0].T_V_B[:3, 3], atol=0.02)
    np.testing.assert_allclose(v_V, frame.vio[0].v_V, atol=0.1)  # the message adds velocity noise
    T_expected = invert_transform(world.initial_T_W_V(0)) @ world.estimate_error(0) @ frame.truth.T_W_B[0]
    np.testing.assert_allclose(T_V_B, T_expected, atol=1e-9)
