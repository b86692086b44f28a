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


def _command_reference(fleet, setpoints, armed):
    """QuadrotorFleet._command as first written (separate arrays per field, then packed)."""
    n = fleet.n
    sp_p, sp_v, sp_a = (np.full((n, 3), np.nan) for _ in range(3))
    sp_yaw, sp_rate = np.full(n, np.nan), np.full(n, np.nan)
    present = np.zeros(n, dtype=bool)
    for i, sp in enumerate(setpoints):
        if sp is None:
            continue
        present[i] = True
        for arr, val in ((sp_p, sp.p_W), (sp_v, sp.v_W), (sp_a, sp.a_W), (sp_yaw, sp.yaw_rad),
                         (sp_rate, sp.yaw_rate_radps)):
            if val is not None:
                arr[i] = val
    lost = ~present & fleet.had_setpoint
    hold_p, hold_yaw = fleet.hold_p.copy(), fleet.hold_yaw.copy()
    hold_p[lost] = fleet.p[lost]
    hold_yaw[lost] = np.arctan2(fleet.R[lost, 1, 0], fleet.R[lost, 0, 0])
    sp_p[~present] = hold_p[~present]
    sp_yaw[~present] = hold_yaw[~present]
    has_p, has_v, has_a = np.isfinite(sp_p), np.isfinite(sp_v), np.isfinite(sp_a)
    acc_only = ~has_p & ~has_v & has_a
    f = np.zeros((n, 12))
    f[:, 0:3], f[:, 3:6], f[:, 6:9] = (np.where(h, x, 0.0) for h, x in ((has_p, sp_p), (has_v, sp_v), (has_a, sp_a)))
    f[:, 9], f[:, 10] = np.where(np.isfinite(sp_yaw), sp_yaw, 0.0), np.where(np.isfinite(sp_rate), sp_rate, 0.0)
    b = np.zeros((n, 12), dtype=np.int64)
    b[:, 0:3], b[:, 3:6], b[:, 6:9] = has_p, acc_only, ~acc_only
    b[:, 9], b[:, 10], b[:, 11] = np.isfinite(sp_yaw), np.isfinite(sp_rate), armed
    return f, b, hold_p, hold_yaw


def test_fleet_command_packs_exactly_what_the_field_by_field_packing_did():
    rng = np.random.default_rng(11)
    n = 6
    starts = [QuadrotorState.hovering(rng.uniform(-5, 5, 3), float(rng.uniform(-3, 3))) for _ in range(n)]
    fleet = QuadrotorFleet(QuadrotorParams(), starts, compiled=False)
    for _ in range(30):  # setpoints come and go, so holds are latched along the way
        sps, armed = _setpoints(rng, n), rng.random(n) < 0.7
        f_ref, b_ref, hold_p, hold_yaw = _command_reference(fleet, sps, armed)
        cmd = fleet._command(sps, armed)
        f, b = cmd.packed()
        assert f.tobytes() == f_ref.tobytes() and np.array_equal(b, b_ref)
        assert np.array_equal(fleet.hold_p, hold_p) and np.array_equal(fleet.hold_yaw, hold_yaw)
        # The numpy path's fields are the same values.
        assert np.array_equal(cmd.p, f_ref[:, 0:3]) and np.array_equal(cmd.yaw, f_ref[:, 9])
        assert np.array_equal(cmd.has_p, b_ref[:, 0:3] != 0) and np.array_equal(cmd.closed, b_ref[:, 6:9] != 0)
        fleet.step(0.02, sps, armed)


def test_row_by_row_packing_equals_the_command_arrays():
    # The compiled path packs the command from Python floats; it must equal _command(...).packed()
    # bit for bit and latch the same holds.
    rng = np.random.default_rng(12)
    n = 5
    starts = [QuadrotorState.hovering(rng.uniform(-5, 5, 3), float(rng.uniform(-3, 3))) for _ in range(n)]
    a, b = (QuadrotorFleet(QuadrotorParams(), starts, compiled=False) for _ in range(2))
    extra = [Setpoint(p_W=[-0.0, np.nan, 1.0], v_W=[0.0, -0.0, np.nan], yaw_rate_radps=-0.0), None, None,
             Setpoint(a_W=[np.nan, -0.0, 0.3]), Setpoint(yaw_rad=-0.0)]
    for k in range(30):
        sps, armed = (extra, rng.random(n) < 0.5) if k % 7 == 3 else (_setpoints(rng, n), rng.random(n) < 0.7)
        f_ref, b_ref = a._command(sps, armed).packed()
        f, flags = b._packed_command(sps, armed)
        assert f.dtype == f_ref.dtype and f.tobytes() == f_ref.tobytes()
        assert flags.dtype == np.int64 and np.array_equal(flags, b_ref)
        for name in ("hold_p", "hold_yaw", "had_setpoint"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
        a.step(0.02, sps, armed)
        b.step(0.02, sps, armed)
