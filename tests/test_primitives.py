"""Minimum-jerk primitives: boundary conditions, optimality, evaluation, clamping, messages."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agent.geometry import make_transform, rot_z
from agent.primitives import MinJerkTrajectory, min_jerk_coefficients
from protocol.errors import InputError
from protocol.messages import TrajectoryPlan, YawPolicy


def _random_batch(rng, n=8, **kw):
    return MinJerkTrajectory.from_boundary(
        rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 4,
        rng.uniform(0.5, 3.0, n), **kw,
    )


@pytest.mark.parametrize("vf_free,af_free", [(False, False), (True, False), (False, True), (True, True)])
def test_boundary_and_natural_conditions(rng, vf_free, af_free):
    n = 6
    p0, v0, a0, pf, vf, af = (rng.normal(size=(n, 3)) for _ in range(6))
    T = rng.uniform(0.5, 4.0, n)
    traj = MinJerkTrajectory.from_boundary(p0, v0, a0, pf, T, vf=vf, af=af,
                                           vf_free=np.full((n, 3), vf_free), af_free=np.full((n, 3), af_free))
    p, v, a = traj.final_state()
    np.testing.assert_allclose(traj.position(0.0), p0, atol=1e-12)
    np.testing.assert_allclose(traj.velocity(0.0), v0, atol=1e-12)
    np.testing.assert_allclose(traj.acceleration(0.0), a0, atol=1e-12)
    np.testing.assert_allclose(p, pf, atol=1e-9)
    Tc = T[:, None]
    if vf_free:
        np.testing.assert_allclose(traj.snap(Tc)[:, 0], 0.0, atol=1e-8)
    else:
        np.testing.assert_allclose(v, vf, atol=1e-9)
    if af_free:
        np.testing.assert_allclose(traj.jerk(Tc)[:, 0], 0.0, atol=1e-8)
    else:
        np.testing.assert_allclose(a, af, atol=1e-9)


def test_mixed_axes_and_nan_mean_free(rng):
    vf = np.array([[np.nan, 1.0, np.nan]])
    traj = MinJerkTrajectory.from_boundary([0, 0, 0], [0, 0, 0], [0, 0, 0], [[1.0, 2.0, 3.0]], 2.0, vf=vf, af=None)
    assert abs(traj.velocity(2.0)[0, 1] - 1.0) < 1e-12
    np.testing.assert_allclose(traj.snap(np.array([[2.0]]))[0, 0, [0, 2]], 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.jerk(np.array([[2.0]]))[0, 0], 0.0, atol=1e-12)


def test_optimal_against_admissible_perturbations(rng):
    """Adding any quintic that keeps the boundary conditions can only raise the cost."""
    traj = _random_batch(rng, n=1, vf=np.zeros((1, 3)), af=np.zeros((1, 3)))
    T = traj.duration_s[0]
    tt = np.linspace(0.0, T, 4001)
    j = traj.jerk(tt)[0]
    base = np.trapezoid(np.sum(j * j, axis=1), tt)
    np.testing.assert_allclose(base, traj.cost_integral()[0], rtol=1e-6)
    for _ in range(20):
        # b(t) = t^3 (T - t)^3 c vanishes with its first two derivatives at both ends; its jerk:
        c = rng.normal(size=3)
        poly = np.polynomial.Polynomial([0, 0, 0, 1]) * np.polynomial.Polynomial([T, -1]) ** 3
        jb = poly.deriv(3)(tt)[:, None] * c
        cost = np.trapezoid(np.sum((j + 0.1 * jb) ** 2, axis=1), tt)
        assert cost > base


def test_time_shapes_and_batch_equals_loop(rng):
    traj = _random_batch(rng, n=5)
    t = np.linspace(0.0, 1.0, 7)
    P = traj.position(t)
    assert P.shape == (5, 7, 3)
    assert traj.position(0.3).shape == (5, 3)
    per = rng.uniform(0, 1, (5, 4))
    assert traj.velocity(per).shape == (5, 4, 3)
    for i in range(5):
        one = traj.take(i)
        np.testing.assert_allclose(one.position(t)[0], P[i], rtol=0, atol=1e-15)
        np.testing.assert_allclose(one.acceleration(per[i])[0], traj.acceleration(per)[i], atol=1e-14)
    # Derivatives are consistent (finite differences of the previous order).
    h = 1e-5
    for f, df in ((traj.position, traj.velocity), (traj.velocity, traj.acceleration),
                  (traj.acceleration, traj.jerk), (traj.jerk, traj.snap)):
        np.testing.assert_allclose((f(t + h) - f(t - h)) / (2 * h), df(t), rtol=1e-6, atol=1e-6)
    with pytest.raises(InputError):
        traj.position(np.zeros((3, 2)))


def test_sample_clamped_holds_at_rest_after_the_end(rng):
    traj = _random_batch(rng, n=3)
    T = traj.duration_s
    t = np.stack([np.array([-1.0, 0.5 * Ti, Ti + 0.5, Ti + 10.0]) for Ti in T])
    p, v, a = traj.sample_clamped(t)
    pf, _, _ = traj.final_state()
    np.testing.assert_allclose(p[:, 0], traj.p0)
    np.testing.assert_allclose(v[:, 0], traj.v0)
    np.testing.assert_allclose(p[:, 1], traj.position(t[:, 1:2])[:, 0])
    np.testing.assert_allclose(p[:, 2], pf)
    np.testing.assert_allclose(p[:, 3], pf)
    assert np.all(v[:, 2:] == 0.0) and np.all(a[:, 2:] == 0.0)


def test_tail_is_the_same_curve(rng):
    traj = _random_batch(rng, n=4)
    t0 = 0.4 * traj.duration_s
    rest = traj.tail(t0)
    tau = np.linspace(0.0, 1.0, 9)[None, :] * rest.duration_s[:, None]
    for f in ("position", "velocity", "acceleration", "jerk", "snap"):
        np.testing.assert_allclose(getattr(rest, f)(tau), getattr(traj, f)(tau + t0[:, None]), atol=1e-10)
    np.testing.assert_allclose(rest.duration_s, 0.6 * traj.duration_s)
    with pytest.raises(InputError):
        traj.tail(traj.duration_s)


def test_plan_message_round_trip(rng):
    traj = _random_batch(rng, n=3).take(1)
    msg = traj.to_plan_message("uav1", 7, 123_456_789, YawPolicy.VELOCITY, 0.25)
    assert isinstance(msg, TrajectoryPlan) and msg.duration_s == traj.duration_s[0]
    back = MinJerkTrajectory.from_plan_message(msg)
    t = np.linspace(0, msg.duration_s, 5)
    np.testing.assert_array_equal(back.position(t), traj.position(t))
    # The message's own polynomial formula evaluates to the same positions.
    tt = t[:, None]
    s = (msg.alpha / 120 * tt**5 + msg.beta / 24 * tt**4 + msg.gamma / 6 * tt**3 + msg.a0 / 2 * tt**2
         + msg.v0 * tt + msg.p0)
    np.testing.assert_allclose(s, traj.position(t)[0], atol=1e-12)
    with pytest.raises(InputError):
        _random_batch(rng, n=2).to_plan_message("uav1", 0, 0, YawPolicy.HOLD, 0.0)


def test_invalid_inputs_raise_named_errors():
    with pytest.raises(InputError, match="duration_s"):
        MinJerkTrajectory.from_boundary([0, 0, 0], [0, 0, 0], [0, 0, 0], [[1, 1, 1]], 0.0)
    with pytest.raises(InputError, match="pf"):
        MinJerkTrajectory.from_boundary([0, 0, 0], [0, 0, 0], [0, 0, 0], [[1, 1]], 1.0)
    with pytest.raises(InputError, match="duration_s"):
        min_jerk_coefficients(0, 0, 0, 1, 0, 0, -1.0)


def _rigid(rng, tilt_rad=0.0):
    """A random rigid transform: yaw anywhere, roll and pitch within ``tilt_rad``."""
    tilt = Rotation.from_rotvec(np.r_[rng.uniform(-tilt_rad, tilt_rad, 2), 0.0]).as_matrix()
    return make_transform(rot_z(rng.uniform(-np.pi, np.pi)) @ tilt, rng.normal(size=3) * 5)


def test_moved_maps_every_derivative_of_the_curve_through_the_rigid_motion(rng):
    traj = _random_batch(rng)
    T = _rigid(rng, tilt_rad=0.3)
    R, t = T[:3, :3], T[:3, 3]
    moved = traj.moved(T)
    ts = np.linspace(0.0, 1.0, 7)[None, :] * traj.duration_s[:, None]
    for order, (a, b) in enumerate(zip(traj.derivatives(ts, 4), moved.derivatives(ts, 4), strict=True)):
        want = a @ R.T + (t if order == 0 else 0.0)
        np.testing.assert_allclose(b, want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(moved.duration_s, traj.duration_s)
    # identity, and composition: moving by A then by B is moving by B @ A
    ident = traj.moved(np.eye(4))
    for f in ("p0", "v0", "a0", "alpha", "beta", "gamma"):
        np.testing.assert_array_equal(getattr(ident, f), getattr(traj, f))
    B = _rigid(rng, tilt_rad=0.3)
    np.testing.assert_allclose(traj.moved(T).moved(B).position(ts), traj.moved(B @ T).position(ts), atol=1e-12)
