"""A brake that climbs or descends out of a neighbour's way (``SafetyConfig.evasive_climb_m``).

When no candidate passes, the agent brakes: :func:`agent.brake.brake_trajectory`, the shortest
stop straight on along the current motion, flown without a check. Every close approach traced
in the 8-agent soaks ended that way: two vehicles whose plans had just come into conflict both
braked towards each other and slid inside ``d_safe`` (docs/planner.md). Least shortfall
(:mod:`agent.planner`) only helps where a sampled candidate keeps more clearance than the brake,
and the candidates lie in the camera's view, which in a head-on approach is the neighbour.

The way out is vertical, as in an airborne collision avoidance system's resolution advisory.
The camera looks along the motion, so a stop that ends a few decimetres above or below the
brake's end point stays within the depth image's vertical field of view, and the depth check
can judge it; the half-spaces (floor, ceiling) bound it. So when the brake would come closer to
a neighbour than the inter-agent check requires, :func:`evasive_brake` also tries stops from
the same start state to rest at the brake's end point raised or lowered by half of
``evasive_climb_m`` and by all of it (:data:`CLIMB_FRACTIONS`), over the brake's duration and
longer ones (:data:`DURATION_FACTORS`; a climb on top of the deceleration needs time), and
checks each as a candidate (input and speed limits, half-spaces, depth and remembered
surfaces). Of those that keep the required separation it flies the least climb (the least
departure from the flight that resolves the conflict, as a resolution advisory asks for the
least change of vertical speed), the most clearance among equal climbs; if none does, the one
that keeps most clearance; either only if it keeps ``least_shortfall_gain_m`` more than the
brake. Each agent chooses against its neighbours'
published plans, so of two vehicles head-on the higher one climbs and the lower one descends,
or, once one has published its climb, the other descends. A brake that already keeps the
required separation is flown as before.

Off by default (``evasive_climb_m`` = 0): it has not been shown to help, and its trigger, a
shortfall against the neighbour's published plan (which that neighbour replans too), raises
false alarms that lengthen flights (the measurements are in docs/planner.md).

Pure: numpy in, numpy out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.brake import brake_trajectory
from agent.feasibility import InputFeasibility
from agent.planner import PlannerInputs, check_trajectories, neighbour_shortfall
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory

CLIMB_FRACTIONS = (0.5, 1.0)  # of evasive_climb_m
DURATION_FACTORS = (1.0, 1.5, 2.0)  # of the brake's duration
MIN_DURATION_S = 1.0  # a climb of 0.5 m from rest in 1 s peaks at 2.9 m/s^2


@dataclass(frozen=True, eq=False)
class EvasiveBrake:
    """The stop to fly: ``trajectory`` (one), its vertical offset from the brake's end point
    ``climb_m`` (0: the plain brake), and the clearances (m, :func:`agent.planner.neighbour_shortfall`)
    of it and of the plain brake (``+inf`` with no neighbours)."""

    trajectory: MinJerkTrajectory
    climb_m: float
    shortfall_m: float
    brake_shortfall_m: float

    @property
    def evades(self) -> bool:
        return self.climb_m != 0.0


def dodge_stops(brake: MinJerkTrajectory, climb_m: float) -> tuple[MinJerkTrajectory, np.ndarray]:
    """Stops from ``brake``'s start state to rest (zero velocity and acceleration) at its end
    point raised and lowered by each of :data:`CLIMB_FRACTIONS` times ``climb_m``, over each of
    :data:`DURATION_FACTORS` times its duration (at least :data:`MIN_DURATION_S`):
    ``(trajectories (4k,), climbs (4k,) m)``, by magnitude, up before down, then by duration."""
    p0, v0, a0 = brake.p0[0], brake.v0[0], brake.a0[0]
    end = brake.final_state()[0][0]
    T = max(float(brake.duration_s[0]), MIN_DURATION_S) * np.asarray(DURATION_FACTORS)
    heights = [sign * f * climb_m for f in CLIMB_FRACTIONS for sign in (1.0, -1.0)]
    climbs = np.repeat(heights, T.size)
    ends = end + np.outer(climbs, [0.0, 0.0, 1.0])
    zero = np.zeros((climbs.size, 3))
    return MinJerkTrajectory.from_boundary(p0, v0, a0, ends, np.tile(T, len(heights)), vf=zero, af=zero), climbs


def evasive_brake(p0_W, v0_W, a0_W, inputs: PlannerInputs, config: PlannerConfig) -> EvasiveBrake:
    """The brake from ``(p0, v0, a0)`` (each ``(3,)``, W), or a dodge of it; see the module docstring.

    ``inputs``: the planning step's (its neighbours, depth image, memory, margins); the start
    state is the brake's own, which a recovery may take from the reference rather than from
    ``inputs.p0_W``.
    """
    s = config.safety
    brake = brake_trajectory(p0_W, v0_W, a0_W, config.limits)
    if not inputs.neighbours:
        return EvasiveBrake(brake, 0.0, np.inf, np.inf)
    brake_short = float(neighbour_shortfall(brake, inputs, config)[0])
    plain = EvasiveBrake(brake, 0.0, brake_short, brake_short)
    if brake_short >= 0.0 or s.evasive_climb_m == 0.0:
        return plain
    dodges, climbs = dodge_stops(brake, s.evasive_climb_m)
    verdict = check_trajectories(dodges, inputs, config)
    ok = ((verdict["dynamic"] == int(InputFeasibility.FEASIBLE)) & verdict["position"] & verdict["static"])
    if not ok.any():
        return plain
    idx = np.flatnonzero(ok)
    short = neighbour_shortfall(dodges.take(idx), inputs, config)
    clear = short >= 0.0
    # Clear ones first, the least climb first; then the most clearance; ties: the earlier.
    best = int(np.lexsort((np.arange(idx.size), -short, np.where(clear, np.abs(climbs[idx]), 0.0), ~clear))[0])
    if short[best] < brake_short + s.least_shortfall_gain_m:
        return plain
    k = int(idx[best])
    return EvasiveBrake(dodges.take(k), float(climbs[k]), float(short[best]), brake_short)
