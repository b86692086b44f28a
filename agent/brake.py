"""Braking to hover: the shortest input-feasible minimum-jerk stop from the current state.

When no candidate passes the checks the runtime must stop. :func:`brake_trajectory` returns a
single :class:`agent.primitives.MinJerkTrajectory` from ``(p0, v0, a0)`` that ends at rest
(zero velocity and acceleration) with its end position *free*: the minimum-jerk stop for its
duration, which comes to rest along the current motion without aiming anywhere. Per axis the
free end position is the natural boundary condition ``s^(5)(T) = 0``, i.e. ``alpha = 0``, and
``v(T) = a(T) = 0`` give

    beta = (12 v0 + 6 a0 T) / T^3,     gamma = -(6 v0 + 4 a0 T) / T^2,

so ``s(T) = p0 + v0 T / 2 + a0 T^2 / 12`` (from constant velocity: half the distance of
coasting for ``T``; the peak deceleration, mid-way, is ``1.5 |v0| / T``).

The duration is the shortest one that the T-RO test (:func:`agent.feasibility.input_feasibility`)
proves feasible within the limits, found on a grid: ``BRAKE_GRID`` durations spaced
geometrically over ``[min_duration_s, max_duration_s]``, then ``BRAKE_REFINE`` evenly spaced
between the last infeasible and the first feasible one (a resolution of about 2 % of the
duration). If even ``max_duration_s`` is not provably feasible (the start state itself violates
the limits, e.g. thrust already saturated), the gentlest stop, ``max_duration_s``, is returned:
braking is still the right action; check :func:`agent.feasibility.input_feasibility` on the
result if it matters. Speed limits are not checked (a stop only slows down unless ``a0`` points
along ``v0``), nor are obstacles or half-spaces: the stop distance is ``|v0| T / 2``, which the
runtime's safety margins must cover.
"""

from __future__ import annotations

import numpy as np

from agent.feasibility import GRAVITY_W, DynamicLimits, InputFeasibility, input_feasibility
from agent.primitives import MinJerkTrajectory
from protocol.errors import InputError

BRAKE_GRID = 24
BRAKE_REFINE = 16


def stops_from(p0_W, v0_W, a0_W, durations_s) -> MinJerkTrajectory:
    """Minimum-jerk stops (free end position, zero end velocity and acceleration) from ``n``
    start states, one duration each.

    ``p0_W, v0_W, a0_W``: ``(n, 3)`` (W); ``durations_s``: ``(n,)`` (s, > 0).
    """
    p0, v0, a0 = (np.asarray(x, dtype=float).reshape(-1, 3) for x in (p0_W, v0_W, a0_W))
    T = np.asarray(durations_s, dtype=float).reshape(-1, 1)
    if not np.all(T > 0.0):
        raise InputError("durations_s", "every duration must be positive")
    beta = (12.0 * v0 + 6.0 * a0 * T) / T**3
    gamma = -(6.0 * v0 + 4.0 * a0 * T) / T**2
    return MinJerkTrajectory(p0, v0, a0, np.zeros_like(p0), beta, gamma, T[:, 0])


def stop_trajectories(p0_W, v0_W, a0_W, durations_s) -> MinJerkTrajectory:
    """:func:`stops_from` one shared start state, one stop per duration.

    ``p0_W, v0_W, a0_W``: ``(3,)``; ``durations_s``: ``(k,)`` (s, > 0).
    """
    T = np.asarray(durations_s, dtype=float).reshape(-1)
    shared = [np.repeat(np.asarray(x, dtype=float).reshape(1, 3), T.size, axis=0) for x in (p0_W, v0_W, a0_W)]
    return stops_from(*shared, T)


def terminal_stops(traj: MinJerkTrajectory, decel_mps2: float, overshoot_s: float) -> MinJerkTrajectory:
    """The stop that follows each trajectory's end, as the vehicle would fly it: ``(n,)`` batch.

    A minimum-jerk stop from each end state ``(p, v, a)(T)`` of duration
    ``1.5 |v| / decel_mps2 + 2 overshoot_s``: its peak deceleration (mid-way) is at most
    ``decel_mps2`` and it covers ``0.75 |v|^2 / decel_mps2 + overshoot_s |v|`` (from constant
    velocity), the stop itself plus the way a lagging vehicle overshoots a commanded stop
    (0.16 m from 1 m/s, 0.32 m from 2 m/s for the simulated PX4-like vehicle flying
    :func:`brake_trajectory`, measured in tests/test_terminal_stop.py). A trajectory that ends
    at rest gets a stop of ``2 overshoot_s`` that stays where it ended.
    """
    if not decel_mps2 > 0.0:
        raise InputError("decel_mps2", "must be positive")
    if not overshoot_s >= 0.0:
        raise InputError("overshoot_s", "must be >= 0")
    p, v, a = traj.final_state()
    speed = np.linalg.norm(v, axis=1)
    T = np.maximum(1.5 * speed / decel_mps2 + 2.0 * overshoot_s, 1e-3)
    return stops_from(p, v, a, T)


def brake_trajectory(p0_W, v0_W, a0_W, limits: DynamicLimits, *, min_duration_s: float = 0.05,
                     max_duration_s: float = 10.0, gravity_W=GRAVITY_W) -> MinJerkTrajectory:
    """The shortest input-feasible stop from ``(p0, v0, a0)`` (each ``(3,)``, W), as one trajectory.

    See the module docstring for the form, the search and what is not checked.
    """
    if not 0.0 < min_duration_s < max_duration_s:
        raise InputError("min_duration_s", "need 0 < min_duration_s < max_duration_s")
    for name, x in (("p0_W", p0_W), ("v0_W", v0_W), ("a0_W", a0_W)):
        a = np.asarray(x, dtype=float)
        if a.size != 3 or not np.isfinite(a).all():
            raise InputError(name, "expected 3 finite numbers")
    grid = np.geomspace(min_duration_s, max_duration_s, BRAKE_GRID)
    ok = _feasible(p0_W, v0_W, a0_W, grid, limits, gravity_W)
    if not ok.any():
        return stop_trajectories(p0_W, v0_W, a0_W, [max_duration_s])
    first = int(np.argmax(ok))
    if first == 0:
        return stop_trajectories(p0_W, v0_W, a0_W, [grid[0]])
    fine = np.linspace(grid[first - 1], grid[first], BRAKE_REFINE + 2)[1:]  # the last one is grid[first]
    ok_fine = _feasible(p0_W, v0_W, a0_W, fine, limits, gravity_W)
    return stop_trajectories(p0_W, v0_W, a0_W, [fine[int(np.argmax(ok_fine))]])


def _feasible(p0_W, v0_W, a0_W, durations, limits, gravity_W) -> np.ndarray:
    stops = stop_trajectories(p0_W, v0_W, a0_W, durations)
    return input_feasibility(stops, limits, gravity_W) == int(InputFeasibility.FEASIBLE)
