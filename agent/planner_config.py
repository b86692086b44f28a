"""Planner configuration: frozen dataclasses, loadable from TOML with ``protocol.config``.

Weights. ``R_goal`` is in m/s (at most the mean speed, so at most ~2 m/s under the default
speed limit) and ``R_perc`` in nats (mean log det of a 6x6 information matrix: ~50-60 for a
pose seeing ~100 features, +4.2 per doubling of the features, ``6 ln eps = -27.6`` for a blind
pose). With ``k_goal = 1`` and ``k_perc = 0.03`` a doubling of the visible features (4.2
nats) is worth 0.13 m/s of goal progress and a fully blind pose (of ten) ~0.25 m/s.
``k_perc = 0`` is the perception-agnostic baseline. The evaluation issue tunes these with full
runs; the measured effect of the defaults is in ``docs/planner.md``.

Getting to the goal. With a constant ``k_perc`` a perception-aware agent whose goal lies away
from the only features stops short of it (1-1.6 m for a goal 4-6 m from a textured wall with
the former weights; several metres with larger weights): ``R_goal`` cannot exceed the
remaining distance over the duration, so near the goal it vanishes while ``R_perc``
differences between looking at the features or not do not. Two terms of the objective fix it:

* the progress floor (``progress_floor = rho``, an epsilon-constraint): Algorithm 1 ranks first
  the candidates whose ``R_goal`` is at least ``rho`` times the best ``R_goal`` of the set, by
  total reward, and only then the others. Perception may cost at most ``1 - rho`` of the
  available progress, whatever ``k_perc`` is, so an agent never stalls away from its goal (the
  Fig. 4 trade-off stays: within the floor, the perception term decides);
* the taper (``perception_taper_m = d_t``): ``k_perc_eff = k_perc * min(1, d / d_t)^2`` with
  ``d`` the distance from the current position to the goal. Progress near the goal scales with
  ``d``; the perception term, scaled by ``d^2``, then vanishes faster, so the final approach is
  the perception-agnostic one and so is the final error. ``d_t = 4 m`` is about the distance
  one candidate covers at the speed limit (2 m/s for 2 s). 0 disables it.

Measured in the floor-and-wall scene (features on the wall only, goals 4-6 m from it, 12
receding-horizon flights; ``docs/planner.md``): the defaults see ~20 % more features along the
way and pass within 0.13 m of the goal on average (at most 0.24 m; agnostic: 0.08 / 0.19 m).
Without the floor one flight in 12 stalls 2.3 m short (three in 12 with ``k_perc = 0.05``);
without the taper the mean closest approach doubles (0.20 m, at most 0.31 m).

Checks (``checks``). ``LAZY`` (default) runs the checks of Algorithm 1 only on the best
candidates, in descending reward, in chunks of ``first_check_chunk``, then twice, four times
... as many, until one passes: the same result as checking everything, in a fraction of the
time. ``ALL`` runs every check on every candidate (evaluations and figures that want every
verdict).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from agent.camera import CameraConfig
from agent.candidates import CandidateConfig
from agent.feasibility import DynamicLimits, HalfSpace
from agent.rewards import PerceptionConfig
from protocol.config import require
from protocol.messages import YawPolicy


class MemoryScope(enum.Enum):
    """Which trajectories the depth check may judge by earlier views (agent.view_memory)."""

    GOAL_STOPS = "goal_stops"  # the stops at the goal and the trajectory being flown
    ALL = "all"  # every candidate too
    NONE = "none"  # the current image only (the paper's check)


@dataclass(frozen=True)
class SafetyConfig:
    """Collision and workspace constraints.

    ``vehicle_radius_m``: the vehicle's bounding radius (also the margin to every half-space).
    ``depth_margin_m``: extra clearance to depth returns. ``start_free_radius_m``: the ball around
    the current position that is free by definition in the camera's horizontal view (the camera
    looks there but cannot see so near); ``start_self_radius_m``: the part of it that is free
    all round, beside and behind the camera too (:mod:`agent.collision`). ``d_safe_m``:
    minimum centre distance to any neighbour, between the true positions: the check keeps
    ``d_safe_m + clip(separation_sigma_k * sigma, separation_margin_min_m, separation_margin_max_m)``
    between the plans, with ``sigma`` the standard deviation of the relative position (both
    agents' position uncertainty in W, combined; a failing VIO widens it), plus both
    vehicles' recent peak tracking errors (each shares its own in its plans,
    :mod:`agent.tracking_peak`), together at most ``separation_tracking_max_m`` (0.3 m: both
    at the 0.15 m that bounds the obstacle clearance's tracking margin;
    :func:`agent.planner.required_separation`). ``collision_spacing_m``: sample spacing of the
    static and inter-agent checks. ``half_spaces``: allowed sides of planes; default: above a
    floor at z = 0 (the consensus frame's ground, as in the simulated worlds).
    ``tracking_margin_max_m``: the clearance to depth returns and remembered surfaces grows by the
    vehicle's current tracking error (``PlannerInputs.tracking_error_m``: how far the measured
    position is from the reference state a plan starts from), up to this much: the path is
    checked where it is planned, the vehicle flies it offset by that error. The default, 0.15 m,
    with the 0.15 m depth margin covers every error up to the agent's
    ``tracking_error_threshold_m`` (0.3 m), beyond which a replan starts from the measured state
    anyway (docs/planner.md has the measurements: most obstacle collisions of Table III were
    such offsets after a hard brake).
    ``stop_check``: every trajectory must also leave room to stop after its end: the stop that
    would follow it (:func:`agent.brake.terminal_stops`: peak deceleration ``stop_decel_mps2``,
    plus ``stop_overshoot_s`` times the end speed for the vehicle's lag) passes the same depth,
    memory and half-space checks. Candidates end at full speed (free end velocity), so without it
    a candidate may end 0.4 m short of a wall at 2 m/s: collision-free over its duration, but a
    state from which no later plan can stop in time, and a planning step that runs late (a busy
    CPU) then brakes into the wall (seen in the room world, session 8). The defaults cover what
    the simulated PX4-like vehicle needs to stop from the agent's own brake, measured in
    tests/test_terminal_stop.py.
    ``memory_scope``: which trajectories may be judged by the agent's earlier depth views where
    the current image cannot tell (:class:`MemoryScope`). Frustum candidates end in the current
    view by construction; a stop at the goal does not (the goal is given, not sampled), and
    near a goal below or above the camera's vertical field of view only an earlier view can
    show its surroundings free; the trajectory being flown was planned in an earlier view. So
    by default those two may use the memory and frustum candidates keep the paper's check:
    with ``ALL`` they may curve out of the current view too, which Table III's room flights
    showed costs the perception-aware planner its gain in visible features (docs/planner.md).
    ``least_shortfall``: when no candidate passes and the current trajectory fails too, and some
    candidates failed the inter-agent check alone, fly the one of them that falls least short
    of the required separations (its terminal stop included) instead of braking, if it keeps at
    least ``least_shortfall_gain_m`` more clearance than the brake would
    (:class:`PlanStatus` ``LEAST_SHORTFALL``). A brake is flown unchecked, straight on along the
    current motion: two vehicles whose plans have just come into conflict both brake towards
    each other (every close approach traced in the 8-agent soaks, docs/planner.md).
    ``evasive_climb_m``: such a brake, when it would come closer to a neighbour than the
    inter-agent check requires, may instead stop up to this much above or below its end point,
    if that stop passes the other checks and keeps ``least_shortfall_gain_m`` more clearance
    (:mod:`agent.evasive_brake`). Off (0) by default: in an 8-agent soak it changed 3 of the 12
    brakes that would have come too close and did not prevent that soak's close approach; in 30 lockstep
    flights it changed 2, both safe without it, which took 4.8 and 9.6 s longer
    (docs/planner.md); 0.5 m is the value it was tested with.
    """

    vehicle_radius_m: float = 0.25
    depth_margin_m: float = 0.15
    start_free_radius_m: float = 0.4
    start_self_radius_m: float = 0.1
    d_safe_m: float = 0.6
    separation_sigma_k: float = 3.0
    separation_margin_max_m: float = 0.4
    separation_margin_min_m: float = 0.1
    separation_tracking_max_m: float = 0.3
    collision_spacing_m: float = 0.1
    half_spaces: tuple[HalfSpace, ...] = (HalfSpace(),)
    tracking_margin_max_m: float = 0.15
    stop_check: bool = True
    stop_decel_mps2: float = 8.0
    stop_overshoot_s: float = 0.2
    memory_scope: MemoryScope = MemoryScope.GOAL_STOPS
    least_shortfall: bool = True
    least_shortfall_gain_m: float = 0.05
    evasive_climb_m: float = 0.0

    def __post_init__(self) -> None:
        require(self.vehicle_radius_m >= 0.0, "vehicle_radius_m", "must be >= 0")
        require(self.depth_margin_m >= 0.0, "depth_margin_m", "must be >= 0")
        require(self.start_free_radius_m >= 0.0, "start_free_radius_m", "must be >= 0")
        require(0.0 <= self.start_self_radius_m <= self.start_free_radius_m, "start_self_radius_m",
                "must be between 0 and start_free_radius_m")
        require(self.d_safe_m >= 0.0, "d_safe_m", "must be >= 0")
        require(self.separation_sigma_k >= 0.0, "separation_sigma_k", "must be >= 0")
        require(self.separation_margin_max_m >= 0.0, "separation_margin_max_m", "must be >= 0")
        require(0.0 <= self.separation_margin_min_m <= self.separation_margin_max_m, "separation_margin_min_m",
                "must be in [0, separation_margin_max_m]")
        require(self.separation_tracking_max_m >= 0.0, "separation_tracking_max_m", "must be >= 0")
        require(self.collision_spacing_m > 0.0, "collision_spacing_m", "must be positive")
        require(self.tracking_margin_max_m >= 0.0, "tracking_margin_max_m", "must be >= 0")
        require(self.stop_decel_mps2 > 0.0, "stop_decel_mps2", "must be positive")
        require(self.stop_overshoot_s >= 0.0, "stop_overshoot_s", "must be >= 0")
        require(self.least_shortfall_gain_m >= 0.0, "least_shortfall_gain_m", "must be >= 0")
        require(self.evasive_climb_m >= 0.0, "evasive_climb_m", "must be >= 0")


class CheckStrategy(enum.Enum):
    """Which candidates the checks run on (see the module docstring)."""

    LAZY = "lazy"  # in reward order, chunk by chunk, until one passes (Algorithm 1)
    ALL = "all"  # every check on every candidate


@dataclass(frozen=True)
class PlannerConfig:
    """All planner parameters (see the module docstring for the weights, the taper and the checks)."""

    k_goal: float = 1.0
    k_perc: float = 0.03
    perception_taper_m: float = 4.0
    progress_floor: float = 0.7
    yaw_policy: YawPolicy = YawPolicy.VELOCITY
    min_yaw_speed_mps: float = 0.3
    checks: CheckStrategy = CheckStrategy.LAZY
    first_check_chunk: int = 4
    sampling: CandidateConfig = field(default_factory=CandidateConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    limits: DynamicLimits = field(default_factory=DynamicLimits)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self) -> None:
        require(self.k_goal >= 0.0, "k_goal", "must be >= 0")
        require(self.k_perc >= 0.0, "k_perc", "must be >= 0")
        require(self.min_yaw_speed_mps > 0.0, "min_yaw_speed_mps", "must be positive")
        require(self.perception_taper_m >= 0.0, "perception_taper_m", "must be >= 0 (0 disables the taper)")
        require(self.first_check_chunk >= 1, "first_check_chunk", "must be >= 1")
        require(0.0 <= self.progress_floor < 1.0, "progress_floor", "must be in [0, 1) (0 disables it)")

    def perception_weight(self, distance_to_goal_m: float) -> float:
        """``k_perc`` scaled by the taper at this distance to the goal (see the module docstring)."""
        if self.perception_taper_m <= 0.0:
            return self.k_perc
        return self.k_perc * min(1.0, max(0.0, float(distance_to_goal_m)) / self.perception_taper_m) ** 2
