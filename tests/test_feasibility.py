"""Input, speed and position feasibility: closed cases, a plain recursive re-implementation, dense sampling, planes."""

from __future__ import annotations

import numpy as np
import pytest

from agent.feasibility import (
    GRAVITY_W,
    DynamicLimits,
    HalfSpace,
    InputFeasibility,
    box_half_spaces,
    dynamic_feasibility,
    input_feasibility,
    max_speed,
    max_vertical_speed,
    min_plane_distance,
    peak_speeds,
    position_feasible,
    speed_feasible,
)
from agent.primitives import MinJerkTrajectory
from protocol.errors import ConfigError

LIM = DynamicLimits(f_min_mps2=5.0, f_max_mps2=25.0, omega_max_radps=10.0, min_section_s=0.02)


def _rest_to(pf, T, v0=(0, 0, 0), a0=(0, 0, 0)):
    return MinJerkTrajectory.from_boundary([0, 0, 0], v0, a0, [pf], T, vf=[[0, 0, 0]], af=[[0, 0, 0]])


def test_closed_cases():
    assert input_feasibility(_rest_to([0, 0, 0], 1.0), LIM)[0] == InputFeasibility.FEASIBLE
    assert input_feasibility(_rest_to([1, 0, 0], 3.0), LIM)[0] == InputFeasibility.FEASIBLE
    # 10 m up in 1 s from rest: peak acceleration ~ 58 m/s^2 -> too much thrust.
    assert input_feasibility(_rest_to([0, 0, 10], 1.0), LIM)[0] == InputFeasibility.INFEASIBLE_THRUST_HIGH
    # 2 m down in 1.2 s: peak downward acceleration ~8 m/s^2 leaves ~1.8 m/s^2 of thrust (< 5),
    # while the braking phase needs ~18 m/s^2 (< 25).
    assert input_feasibility(_rest_to([0, 0, -2], 1.2), LIM)[0] == InputFeasibility.INFEASIBLE_THRUST_LOW
    # 3 m down in 1 s also brakes at 27 m/s^2: the whole-section box check already proves
    # "too high" before any bisection could find the earlier low-thrust phase.
    assert input_feasibility(_rest_to([0, 0, -3], 1.0), LIM)[0] == InputFeasibility.INFEASIBLE_THRUST_HIGH
    # A fast lateral jerk with thrust within limits but body rates too high: never provably
    # feasible, so the bisection ends at the minimum section time.
    tight = DynamicLimits(f_min_mps2=1.0, f_max_mps2=40.0, omega_max_radps=0.5, min_section_s=0.02)
    assert input_feasibility(_rest_to([0.5, 0, 0], 1.0), tight)[0] == InputFeasibility.INDETERMINABLE
    assert not InputFeasibility.INDETERMINABLE.is_feasible and InputFeasibility.FEASIBLE.is_feasible


def _reference_dfs(traj, k, lim, t1, t2):
    """The paper's depth-first recursion written plainly, one trajectory, by dense evaluation."""
    one = traj.take(k)
    if t2 - t1 < lim.min_section_s:
        return InputFeasibility.INDETERMINABLE
    f = lambda t: float(np.linalg.norm(one.acceleration(t)[0] - GRAVITY_W))  # noqa: E731
    if max(f(t1), f(t2)) > lim.f_max_mps2:
        return InputFeasibility.INFEASIBLE_THRUST_HIGH
    if min(f(t1), f(t2)) < lim.f_min_mps2:
        return InputFeasibility.INFEASIBLE_THRUST_LOW
    al, be, ga = one.alpha[0], one.beta[0], one.gamma[0]
    fmin_sq = fmax_sq = jmax_sq = 0.0
    for i in range(3):
        cands = [t1, t2]
        roots = np.roots([al[i] / 2, be[i], ga[i]]) if al[i] != 0 else ([-ga[i] / be[i]] if be[i] != 0 else [])
        cands += [r.real for r in np.atleast_1d(roots) if abs(np.imag(r)) == 0 and t1 < r.real < t2]
        acc = [one.acceleration(t)[0, i] for t in cands]
        lo, hi = min(acc) - GRAVITY_W[i], max(acc) - GRAVITY_W[i]
        if max(lo * lo, hi * hi) > lim.f_max_mps2**2:
            return InputFeasibility.INFEASIBLE_THRUST_HIGH
        fmin_sq += 0.0 if lo * hi < 0 else min(abs(lo), abs(hi)) ** 2
        fmax_sq += max(abs(lo), abs(hi)) ** 2
        jt = [t1, t2] + ([-be[i] / al[i]] if al[i] != 0 and t1 < -be[i] / al[i] < t2 else [])
        jmax_sq += max(one.jerk(t)[0, i] ** 2 for t in jt)
    w = np.sqrt(jmax_sq / fmin_sq) if fmin_sq > 1e-6 else np.inf
    if np.sqrt(fmax_sq) < lim.f_min_mps2:
        return InputFeasibility.INFEASIBLE_THRUST_LOW
    if np.sqrt(fmin_sq) > lim.f_max_mps2:
        return InputFeasibility.INFEASIBLE_THRUST_HIGH
    if np.sqrt(fmin_sq) < lim.f_min_mps2 or np.sqrt(fmax_sq) > lim.f_max_mps2 or w > lim.omega_max_radps:
        th = (t1 + t2) / 2
        r = _reference_dfs(traj, k, lim, t1, th)
        return _reference_dfs(traj, k, lim, th, t2) if r == InputFeasibility.FEASIBLE else r
    return InputFeasibility.FEASIBLE


def test_breadth_first_batch_equals_depth_first_recursion(rng):
    n = 60
    traj = MinJerkTrajectory.from_boundary(
        rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 2, rng.normal(size=(n, 3)) * 3,
        rng.normal(size=(n, 3)) * 3, rng.uniform(0.5, 3.0, n), vf=None, af=None,
    )
    seen = set()
    for lim in (LIM, DynamicLimits(8.0, 12.0, 3.0, 0.02), DynamicLimits(5.0, 25.0, 2.0, 0.3)):
        got = input_feasibility(traj, lim)
        for k in range(n):
            want = _reference_dfs(traj, k, lim, 0.0, float(traj.duration_s[k]))
            assert got[k] == want, (k, lim)
            seen.add(want)
    assert len(seen) == 4  # every outcome was exercised


def test_limits_validation():
    with pytest.raises(ConfigError, match="f_max_mps2"):
        DynamicLimits(f_min_mps2=10.0, f_max_mps2=5.0)
    with pytest.raises(ConfigError, match="min_section_s"):
        DynamicLimits(min_section_s=0.0)


def test_plane_distance_closed_forms():
    # Straight line at constant velocity towards the floor: minimum at the end.
    line = MinJerkTrajectory([0, 0, 2.0], [1.0, 0, -0.5], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [2.0])
    d = min_plane_distance(line, [[0, 0, 0], [0, 0, 0]], [[0, 0, 2.0], [1.0, 0, 0]])
    np.testing.assert_allclose(d, [[1.0, 0.0]], atol=1e-12)
    # Parallel motion (a constant distance: the derivative is identically zero).
    flat = MinJerkTrajectory([0, 0, 1.0], [1.0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [1.0])
    np.testing.assert_allclose(min_plane_distance(flat, [[0, 0, 0]], [[0, 0, 1.0]]), [[1.0]], atol=1e-12)
    # Rest-to-rest dip: down 1 m and back is not a min-jerk case; use an overshoot instead:
    # start moving down at 2 m/s, end 0.5 m lower at rest in 1 s: dips below the end point.
    dip = MinJerkTrajectory.from_boundary([0, 0, 1.0], [0, 0, -2.0], [0, 0, 0], [[0, 0, 0.5]], 1.0,
                                          vf=[[0, 0, 0]], af=[[0, 0, 0]])
    tt = np.linspace(0, 1, 200001)
    dense = dip.position(tt)[0, :, 2].min()
    np.testing.assert_allclose(min_plane_distance(dip, [[0, 0, 0]], [[0, 0, 1]])[0, 0], dense, atol=1e-9)
    assert dense < 0.5
    assert position_feasible(dip, [HalfSpace((0, 0, 0), (0, 0, 1))], margin_m=dense - 1e-6)[0]
    assert not position_feasible(dip, [HalfSpace((0, 0, 0), (0, 0, 1))], margin_m=dense + 1e-6)[0]
    assert position_feasible(dip, [])[0]


def test_plane_distance_against_dense_sampling(rng):
    n = 40
    traj = MinJerkTrajectory.from_boundary(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                                           rng.normal(size=(n, 3)) * 3, rng.uniform(0.5, 3, n))
    P, N = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    got = min_plane_distance(traj, P, N)
    Nn = N / np.linalg.norm(N, axis=1, keepdims=True)
    for k in range(n):
        tt = np.linspace(0, traj.duration_s[k], 20001)
        pos = traj.take(k).position(tt)[0]
        dense = ((pos[:, None, :] - P[None]) * Nn[None]).sum(-1).min(axis=0)
        assert np.all(got[k] <= dense + 1e-12) and np.all(got[k] >= dense - 1e-6)


def test_recovering_lets_a_vehicle_outside_a_half_space_only_head_back(rng):
    """Starts below a floor's margin (z < 0.25): strictly infeasible all, and with ``recovering``
    feasible exactly where dense sampling never finds the trajectory lower than its start."""
    floor, margin, n = [HalfSpace((0, 0, 0), (0, 0, 1))], 0.25, 80
    p0 = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(0.05, 0.2, n)])
    v0 = rng.normal(size=(n, 3)) * 0.5
    v0[: n // 4, 2] = np.abs(v0[: n // 4, 2])  # a quarter starts upwards
    traj = MinJerkTrajectory.from_boundary(p0, v0, np.zeros((n, 3)), p0 + rng.normal(size=(n, 3)),
                                           rng.uniform(0.5, 2.0, n))
    assert not position_feasible(traj, floor, margin).any()
    got = position_feasible(traj, floor, margin, recovering=True)
    decided = 0
    for k in range(n):
        z = traj.take(k).position(np.linspace(0, traj.duration_s[k], 20001))[0, :, 2]
        dip = z.min() - z[0]
        if abs(dip) > 1e-9:  # a dip of 0 up to rounding: the start is the minimum
            assert got[k] == (dip >= 0), k
            decided += 1
        else:
            assert got[k], k
    assert 0 < got.sum() < n and decided > n // 2  # both outcomes, mostly decided by sampling
    inside = MinJerkTrajectory.from_boundary([0, 0, 1.0], [0, 0, -2.0], [0, 0, 0], [[0, 0, 0.5]], 1.0,
                                             vf=[[0, 0, 0]], af=[[0, 0, 0]])  # dips to 0.437 from 1.0
    assert not position_feasible(inside, floor, 0.45, recovering=True)[0]  # no excuse to leave


def test_a_box_geofence_holds_a_trajectory_to_its_bounding_box(rng):
    """The six planes of a box: feasible iff the trajectory's exact bounding box over [0, T]
    (from dense sampling) lies inside the box shrunk by the margin."""
    lo, hi, margin = np.array([-2.0, -1.0, 0.0]), np.array([3.0, 2.0, 3.0]), 0.25
    box = box_half_spaces(lo, hi)
    assert len(box) == 6
    n = 60
    traj = MinJerkTrajectory.from_boundary(rng.uniform(lo + 0.5, hi - 0.5, size=(n, 3)), rng.normal(size=(n, 3)) * 2,
                                           np.zeros((n, 3)), rng.uniform(lo - 0.5, hi + 0.5, size=(n, 3)),
                                           rng.uniform(0.5, 3, n))
    got = position_feasible(traj, box, margin_m=margin)
    for k in range(n):
        pos = traj.take(k).position(np.linspace(0, traj.duration_s[k], 20001))[0]
        inside = np.all(pos.min(axis=0) > lo + margin) and np.all(pos.max(axis=0) < hi - margin)
        gap = min((pos.min(axis=0) - lo - margin).min(), (hi - margin - pos.max(axis=0)).min())
        if abs(gap) > 1e-6:  # not on the boundary, where sampling cannot decide
            assert got[k] == inside, k
    assert 0 < got.sum() < n  # both outcomes occur
    with pytest.raises(ConfigError, match="geofence"):
        box_half_spaces([0, 0, 0], [1, 1, 0])


def test_half_space_validation():
    with pytest.raises(ConfigError, match="normal"):
        HalfSpace((0, 0, 0), (0, 0, 0))


# --- speed limits --------------------------------------------------------------------------


def test_peak_speeds_closed_forms():
    # Rest to rest over d in T: the peak speed 1.875 d / T, mid-way; free ends from rest: 2.5 d / T at the end.
    d = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0], [0.0, 1.0, -1.0]])
    T = np.array([2.0, 1.0, 1.5])
    rest = MinJerkTrajectory.from_boundary(np.zeros(3), np.zeros(3), np.zeros(3), d, T, vf=np.zeros((3, 3)),
                                           af=np.zeros((3, 3)))
    speed, vertical = peak_speeds(rest)
    np.testing.assert_allclose(speed, 1.875 * np.linalg.norm(d, axis=1) / T, rtol=1e-12)
    np.testing.assert_allclose(vertical, 1.875 * np.abs(d[:, 2]) / T, rtol=1e-12, atol=1e-15)
    free = MinJerkTrajectory.from_boundary(np.zeros(3), np.zeros(3), np.zeros(3), d, T)
    np.testing.assert_allclose(max_speed(free), 2.5 * np.linalg.norm(d, axis=1) / T, rtol=1e-12)
    # Along another "up" (a tilted frame): the component along it.
    up = np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(max_vertical_speed(free, up), 2.5 * np.abs(d[:, 1]) / T, rtol=1e-12, atol=1e-15)


def test_peak_speeds_against_dense_sampling_and_batch_equals_loop(rng):
    n = 60
    traj = MinJerkTrajectory.from_boundary(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                                           rng.normal(size=(n, 3)) * 3, rng.uniform(0.5, 3, n))
    speed, vertical = peak_speeds(traj)
    tt = traj.duration_s[:, None] * np.linspace(0, 1, 40001)
    v = traj.velocity(tt)
    dense, dense_z = np.linalg.norm(v, axis=-1).max(axis=1), np.abs(v[..., 2]).max(axis=1)
    # Never below a sampled value, and above the dense maximum by at most what sampling misses.
    assert np.all(speed >= dense - 1e-12) and np.all(speed <= dense + 1e-6)
    assert np.all(vertical >= dense_z - 1e-12) and np.all(vertical <= dense_z + 1e-6)
    for k in (0, 17, 59):
        one = peak_speeds(traj.take(k))
        assert one[0][0] == pytest.approx(speed[k], rel=1e-12) and one[1][0] == pytest.approx(vertical[k], rel=1e-12)


def test_dynamic_feasibility_adds_the_speed_limits():
    d = np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 12.0]])
    T = np.array([2.0, 1.0, 2.0, 1.0])
    traj = MinJerkTrajectory.from_boundary(np.zeros(3), np.zeros(3), np.zeros(3), d, T, vf=np.zeros((4, 3)),
                                           af=np.zeros((4, 3)))
    # Peaks: 2.81 m/s; 1.875 m/s vertical; 0.94 m/s; 22.5 m/s vertical (and far too much thrust).
    lim = DynamicLimits(max_speed_mps=2.0, max_vertical_speed_mps=1.5)
    codes = dynamic_feasibility(traj, lim)
    assert codes.tolist() == [InputFeasibility.INFEASIBLE_SPEED] * 2 + [InputFeasibility.FEASIBLE,
                                                                         InputFeasibility.INFEASIBLE_SPEED]
    assert speed_feasible(traj, lim).tolist() == [False, False, True, False]
    unlimited = DynamicLimits(max_speed_mps=np.inf, max_vertical_speed_mps=np.inf)
    np.testing.assert_array_equal(dynamic_feasibility(traj, unlimited), input_feasibility(traj, unlimited))
    assert dynamic_feasibility(traj, unlimited)[3] == InputFeasibility.INFEASIBLE_THRUST_HIGH
    # Touching the limit is allowed.
    exact = DynamicLimits(max_speed_mps=1.875 * 3.0 / 2.0 + 1e-9, max_vertical_speed_mps=10.0)
    assert speed_feasible(traj.take(0), exact)[0]
    assert InputFeasibility.INFEASIBLE_SPEED.reference_name == "InfeasibleSpeed"
    with pytest.raises(ConfigError, match="max_vertical_speed_mps"):
        DynamicLimits(max_vertical_speed_mps=0.0)
