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


def _same_setpoint(a: Setpoint, b: Setpoint) -> bool:
    vecs = all((x is None and y is None) or (x is not None and y is not None and not x.flags.writeable
                                             and x.dtype == y.dtype and x.tobytes() == y.tobytes())
               for x, y in ((a.p_W, b.p_W), (a.v_W, b.v_W), (a.a_W, b.a_W)))
    return vecs and a.yaw_rad == b.yaw_rad and a.yaw_rate_radps == b.yaw_rate_radps


def test_mapped_setpoints_equal_checked_ones_bit_for_bit():
    # The frame change builds its setpoints without re-running the checks: they must equal
    # the checked construction of the same values (including NaN axes and signed zeros).
    from sim_world.setpoint_frames import SetpointFrameChange

    tilted = make_transform(rot_z(0.3) @ np.array([[1, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]]), [1.0, -2.0, 0.5])
    for T in (make_transform(rot_z(-2.1), [0.4, 5.0, -1.0]), tilted):
        change = SetpointFrameChange(T)
        for sp in (Setpoint(p_W=[1.0, -0.0, np.nan], v_W=[np.nan, np.nan, -0.0], yaw_rad=3.0, yaw_rate_radps=0.1),
                   Setpoint(v_W=[0.5, 0.0, 0.2], a_W=[0.0, -1.0, 0.0]), Setpoint()):
            got = change(sp)
            R, t = T[:3, :3], T[:3, 3]

            def ref(x, o, R=R, about_z=change.about_z):
                if x is None:
                    return None
                return np.r_[R[:2, :2] @ x[:2] + o[:2], x[2] + o[2]] if about_z else R @ x + o
            want = Setpoint(p_W=ref(sp.p_W, t), v_W=ref(sp.v_W, np.zeros(3)), a_W=ref(sp.a_W, np.zeros(3)),
                            yaw_rad=None if sp.yaw_rad is None else
                            float((sp.yaw_rad + np.arctan2(R[1, 0], R[0, 0]) + np.pi) % (2 * np.pi) - np.pi),
                            yaw_rate_radps=sp.yaw_rate_radps)
            assert _same_setpoint(got, want)
            assert _same_setpoint(transform_setpoint(sp, T), want)


def test_the_vio_setpoint_map_follows_drift_and_injections():
    world = _hover_world()
    world.step(0.5)
    sp = Setpoint(p_W=[0.2, 0.1, 1.0], yaw_rad=0.3)

    def fresh():
        return transform_setpoint(sp, invert_transform(world.estimate_error(0)) @ world.initial_T_W_V(0))

    assert _same_setpoint(world._vio_to_world(0)(sp), fresh())
    world.inject_drift(0, [0.3, -0.2, 0.0], yaw_rad=0.1)  # changes D_inj in place
    assert _same_setpoint(world._vio_to_world(0)(sp), fresh())
    world.step(0.1)  # camera frames change the drift
    assert _same_setpoint(world._vio_to_world(0)(sp), fresh())
