"""The compiled fleet sub-steps (sim_world.dynamics_kernel) against the numpy reference."""

import numpy as np
import pytest

from sim_world import dynamics_kernel
from sim_world.dynamics import QuadrotorFleet, QuadrotorParams, QuadrotorState, Setpoint
from sim_world.obstacles import Box, HeightField
from sim_world.scene import Scene, SceneGround

pytestmark = pytest.mark.skipif(not dynamics_kernel.HAVE_NUMBA, reason="numba missing")


def _ground() -> SceneGround:
    x = np.arange(0.0, 30.5, 0.5) - 15.0
    X, Y = np.meshgrid(x, x)
    terrain = HeightField("t", (-15.0, -15.0), 0.5, 0.5 * np.sin(0.3 * X) * np.cos(0.2 * Y))
    return SceneGround(Scene([Box("pad", (4.0, 4.0, 0.5), (2.0, 2.0, 1.0), ground=True)], [], terrain), -1.0)


def _setpoints(rng, n):
    out = []
    for _ in range(n):
        kind = rng.integers(0, 5)
        out.append(None if kind == 0 else
                   Setpoint(p_W=rng.uniform([-8, -8, 0], [8, 8, 4]), yaw_rad=float(rng.uniform(-3, 3))) if kind == 1
                   else Setpoint(v_W=rng.uniform(-3, 3, 3), yaw_rate_radps=float(rng.uniform(-1, 1))) if kind == 2
                   else Setpoint(p_W=[np.nan, np.nan, 2.0], v_W=[1.0, 0.5, np.nan], a_W=rng.uniform(-1, 1, 3))
                   if kind == 3 else Setpoint(a_W=rng.uniform(-1, 1, 3)))
    return out


@pytest.mark.parametrize("gust", [0.0, 0.6])
def test_compiled_fleet_follows_the_reference(gust):
    P = QuadrotorParams(gust_sigma_mps=gust, wind_mean_mps=(0.3, -0.2, 0.0))
    ground = _ground()
    rng = np.random.default_rng(3)
    n = 5
    xyy = rng.uniform([-8, -8, -3], [8, 8, 3], (n, 3))
    xyy[0, :2] = 4.0  # on the pad
    starts = [QuadrotorState.at_rest([x, y, ground(np.array([[x, y]]))[0] + P.landing_gear_height_m], yaw)
              for x, y, yaw in xyy]
    ref = QuadrotorFleet(P, starts, np.random.default_rng(1), ground=ground, compiled=False)
    jit = QuadrotorFleet(P, starts, np.random.default_rng(1), ground=ground, compiled=True)
    landed = 0
    for step in range(700):  # 14 s: past the 256-sub-step re-orthonormalisation several times
        if step % 40 == 0:
            sps, armed = _setpoints(rng, n), rng.random(n) < 0.8
        dt = 0.0137 if step % 7 == 0 else 0.02
        ref.step(dt, sps, armed)
        jit.step(dt, sps, armed)
        np.testing.assert_array_equal(jit.on_ground, ref.on_ground)
        landed += int(ref.on_ground.sum())
        for name in ("p", "v", "R", "w", "f", "a", "integ", "gust", "yaw_sp"):
            np.testing.assert_allclose(getattr(jit, name), getattr(ref, name), rtol=0, atol=1e-11, err_msg=name)
    assert landed > 0 and not ref.on_ground.all()


def test_compiled_batch_equals_single_vehicles():
    P = QuadrotorParams()
    rng = np.random.default_rng(9)
    up = np.array([0.0, 0.0, 3.0])
    starts = [QuadrotorState.hovering(rng.uniform(-3, 3, 3) + up, float(rng.uniform(-3, 3))) for _ in range(4)]
    fleet = QuadrotorFleet(P, starts, compiled=True)
    singles = [QuadrotorFleet(P, [s], compiled=True) for s in starts]
    for step in range(100):
        if step % 25 == 0:
            sps = _setpoints(rng, 4)
        fleet.step(0.02, sps, np.ones(4, bool))
        for i, s in enumerate(singles):
            s.step(0.02, [sps[i]], np.ones(1, bool))
    for i, s in enumerate(singles):
        np.testing.assert_array_equal(fleet.p[i], s.p[0])
        np.testing.assert_array_equal(fleet.R[i], s.R[0])
