"""Brake to hover: the free-end stop's closed form, rest at the end, the shortest feasible duration."""

from __future__ import annotations

import numpy as np
import pytest

from agent.brake import BRAKE_REFINE, brake_trajectory, stop_trajectories
from agent.feasibility import GRAVITY_W, DynamicLimits, InputFeasibility, input_feasibility
from agent.primitives import MinJerkTrajectory
from protocol.errors import InputError

G = -GRAVITY_W[2]
THRUST_ONLY = DynamicLimits(f_min_mps2=2.0, f_max_mps2=25.0, omega_max_radps=100.0)  # rates never bind


def test_stop_closed_form_and_natural_condition(rng):
    for _ in range(5):
        p0, v0, a0 = rng.normal(size=3), rng.normal(size=3) * 2, rng.normal(size=3)
        T = rng.uniform(0.3, 3.0)
        stop = stop_trajectories(p0, v0, a0, [T])
        p, v, a = stop.final_state()
        np.testing.assert_allclose(v[0], 0.0, atol=1e-12)
        np.testing.assert_allclose(a[0], 0.0, atol=1e-12)
        np.testing.assert_allclose(p[0], p0 + v0 * T / 2 + a0 * T**2 / 12, atol=1e-12)
        np.testing.assert_allclose(stop.alpha, 0.0)  # free end position: s^(5)(T) = 0
        # It is the minimum-jerk stop: any admissible change of the end position raises the cost.
        base = stop.cost_integral()[0]
        for shift in (0.05, -0.05):
            other = MinJerkTrajectory.from_boundary(p0, v0, a0, p + shift, T, vf=np.zeros((1, 3)), af=np.zeros((1, 3)))
            assert other.cost_integral()[0] > base


@pytest.mark.parametrize("v0,bound", [
    # Horizontal: peak deceleration 1.5 |v0| / T mid-way, thrust sqrt(g^2 + a^2) <= f_max.
    ([2.0, 0.0, 0.0], 1.5 * 2.0 / np.sqrt(25.0**2 - G**2)),
    # Descending at 1 m/s: the upward deceleration adds to gravity, g + 1.5 |v0| / T <= f_max.
    ([0.0, 0.0, -1.0], 1.5 / (25.0 - G)),
    # Climbing at 1.5 m/s: the deceleration takes thrust away, g - 1.5 |v0| / T >= f_min.
    ([0.0, 0.0, 1.5], 1.5 * 1.5 / (G - 2.0)),
])
def test_brake_duration_is_the_shortest_feasible(v0, bound):
    brake = brake_trajectory([0, 0, 1.5], v0, [0, 0, 0], THRUST_ONLY)
    T = float(brake.duration_s[0])
    assert input_feasibility(brake, THRUST_ONLY)[0] == InputFeasibility.FEASIBLE
    # Never shorter than the exact thrust bound; the T-RO test is conservative, and the search
    # resolves durations to a few per cent.
    assert bound <= T <= 1.08 * bound
    shorter = stop_trajectories([0, 0, 1.5], v0, [0, 0, 0], [T * (1 - 2.0 / BRAKE_REFINE)])
    assert input_feasibility(shorter, THRUST_ONLY)[0] != InputFeasibility.FEASIBLE
    p, v, _ = brake.final_state()
    np.testing.assert_allclose(p[0], np.array([0, 0, 1.5]) + np.array(v0) * T / 2, atol=1e-12)
    np.testing.assert_allclose(v[0], 0.0, atol=1e-12)


def test_brake_with_default_limits_and_edge_cases():
    lim = DynamicLimits()
    brake = brake_trajectory([0, 0, 1.5], [1.5, 1.0, -0.3], [1.0, -0.5, 0.0], lim)
    assert input_feasibility(brake, lim)[0] == InputFeasibility.FEASIBLE
    assert 0.05 < brake.duration_s[0] < 2.0
    # At rest already: the shortest grid duration, no motion.
    rest = brake_trajectory([1, 2, 3], [0, 0, 0], [0, 0, 0], lim)
    np.testing.assert_allclose(rest.final_state()[0][0], [1, 2, 3])
    assert rest.duration_s[0] == pytest.approx(0.05)
    # A start state beyond the limits (thrust already too high): the gentlest stop is returned.
    hopeless = brake_trajectory([0, 0, 1.5], [0, 0, 0], [0, 0, 30.0], lim)
    assert hopeless.duration_s[0] == pytest.approx(10.0)
    with pytest.raises(InputError, match="v0_W"):
        brake_trajectory([0, 0, 1.5], [np.nan, 0, 0], [0, 0, 0], lim)
    with pytest.raises(InputError, match="min_duration_s"):
        brake_trajectory([0, 0, 1.5], [1, 0, 0], [0, 0, 0], lim, min_duration_s=2.0, max_duration_s=1.0)
