"""Configuration of one agent: loops, behaviour, and the planner/alignment it runs.

Loadable from TOML (``covis agent --config FILE``; every table is optional)::

    [loops]       comm_rate_hz, plan_period_s, plan_budget_s, setpoint_rate_hz, status_rate_hz
    [behaviour]   goal_tolerance_m, hover_before_land_s, tracking_error_threshold_m, ...
    [planner]     see agent.planner_config.PlannerConfig
    [alignment]   see agent.alignment_types.AlignmentConfig
    [correction]  see agent.persistent_correction.CorrectionConfig
    [obstacles]   see agent.obstacle_memory.ObstacleMemoryConfig
    [views]       see agent.view_memory.ViewMemoryConfig
    [landmarks]   see agent.landmark_memory.LandmarkMemoryConfig
    [governor]    see agent.candidate_governor.GovernorConfig
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

from agent.alignment_types import AlignmentConfig
from agent.candidate_governor import GovernorConfig
from agent.feasibility import box_half_spaces
from agent.landmark_memory import LandmarkMemoryConfig
from agent.obstacle_memory import ObstacleMemoryConfig
from agent.persistent_correction import CorrectionConfig
from agent.planner_config import PlannerConfig
from agent.view_memory import ViewMemoryConfig
from protocol.config import require


class VehicleFrame(enum.Enum):
    """Which frame the autopilot controls in, i.e. how setpoints in W are handed to it.

    ``VIO``: the autopilot fuses this agent's VIO (PX4 with external-vision fusion, and the
    simulated vehicles): its local frame is the VIO frame V, so a setpoint ``p_W`` is sent as
    ``T_V_W @ p_W`` through the current persistent correction. A plan left in W would then be
    moved in V by every correction, unchecked; the agent carries its flown plan into the
    corrected W instead (:meth:`agent.core.AgentCore.communicate`), so the vehicle goes where
    checked plans send it. Only the hold at a reached goal is set at the goal's corrected
    place, which moves the vehicle by the correction (the alignment evaluation's hovering agents).
    ``FIXED``: the autopilot has its own estimator (e.g. PX4 SITL with
    simulated GPS): its local frame is fixed in W (``local_origin_W_m``, ``local_yaw_rad``).
    """

    VIO = "vio"
    FIXED = "fixed"


@dataclass(frozen=True)
class LoopConfig:
    """The agent's clocks (each loop runs on its own schedule).

    ``comm_rate_hz``: publish the own map and align (10 Hz, as the paper's communication
    step). ``plan_period_s``: receding horizon (0.1 s: execute 0.1 s, then replan).
    ``plan_budget_s``: a planning step that takes longer is logged and discarded, and the
    previous trajectory continues, unless the step found that trajectory unsafe (a brake, or a
    new plan replacing a trajectory that failed its checks: adopted late, see
    :meth:`agent.core.AgentCore.commit_late`). ``setpoint_rate_hz``: MAVLink setpoint stream.
    ``status_rate_hz``: AgentStatus messages. ``align_cpu_share``: the map is shared at
    ``comm_rate_hz``, and aligned at that rate too unless an alignment takes more than this
    share of the time: then alignments are spaced to ``duration / share`` (a swarm of many
    agents has many maps to match; the persistent correction carries the alignment between
    solves). The lockstep evaluator aligns at every communication step.
    """

    comm_rate_hz: float = 10.0
    plan_period_s: float = 0.1
    plan_budget_s: float = 0.1
    setpoint_rate_hz: float = 50.0
    status_rate_hz: float = 1.0
    align_cpu_share: float = 0.1

    def __post_init__(self) -> None:
        for name in ("comm_rate_hz", "plan_period_s", "plan_budget_s", "setpoint_rate_hz", "status_rate_hz"):
            require(getattr(self, name) > 0.0, name, "must be positive")
        require(0.0 < self.align_cpu_share <= 1.0, "align_cpu_share", "must be in (0, 1]")


@dataclass(frozen=True)
class BehaviourConfig:
    """What the agent does between and around planning steps.

    ``goal_tolerance_m``: the goal is reached when the agent's own corrected estimate is this
    close. ``hover_before_land_s``: hover at the goal this long, then land.
    ``tracking_error_threshold_m``: replans start from the current trajectory's reference
    state at the replan time, unless the measured (corrected) position is farther than this
    from it; then from the measured state. ``switch_margin``: hysteresis: a new plan replaces
    the current one only if its objective exceeds that of the current trajectory's remaining
    part by this much (objective units, i.e. m/s of goal progress); ``min_remaining_s``: a
    remaining part shorter than this is not defended. ``neighbour_timeout_s``: a neighbour
    not heard from for this long drops out of alignment and covisibility. ``vio_timeout_s`` /
    ``depth_timeout_s``: older inputs are not planned on (the agent brakes and holds).
    ``share_maps``: use neighbours' maps for planning and alignment (False: own map only,
    the no-sharing baseline). ``max_shared_features``: cap of the published map (the nearest
    features are kept). ``takeoff_altitude_m``: climb to this height above the start.
    ``recovery_turn_rad``: when nothing is feasible at rest, turn in place by this much (0: never).
    ``goal_approach_radius_m``: within this distance of the goal, a best candidate that makes
    no progress (the goal out of view, so no stop at it passes the depth check) is not flown:
    the agent brakes and turns to face the goal, then plans again (0: never; see
    :meth:`agent.core.AgentCore.propose_plan`). ``max_retreat_s``: farther out, a retreat (best
    candidates that recede from the goal, e.g. after a recovery turn left the goal behind) is
    flown for at most this long; then the agent brakes and turns to face the goal likewise (0:
    retreat without limit). Neither applies while the goal lies outside the camera's vertical
    field of view (steeply below or above): no yaw shows it, and backing off does (see
    :meth:`agent.core.AgentCore._should_face_goal`). ``facing_tolerance_rad``: facing the goal
    to within this, the agent plans normally whatever the candidates' progress.
    ``max_clock_skew_s``: neighbours' messages stamped further ahead of this agent's clock are
    dropped (clocks are synchronised; a future stamp would shadow the sender's genuine messages).
    ``departed_hold_s``: a neighbour that leaves (or falls silent) mid-plan is avoided where its
    vehicle was left for this long, or until it plans again (:mod:`agent.neighbours`).
    ``resume_settle_timeout_s``: after the vehicle is back under control, hold at most this long
    for it to return to the hold point before planning again. ``max_relaunches``: how often a
    vehicle that came down before the mission ended (a fail-safe after a lost link, a restarted
    simulator) is taken up again (see :mod:`agent.runtime`). ``hover_view_yaws``: at the goal,
    hover facing the best of this many headings for the VIO (the most information from the known
    map: the current map and the landmark memory, :mod:`agent.hover_view`,
    :mod:`agent.landmark_memory`; 0: keep the arrival heading). ``tracking_window_s``: the
    tracking error that every published plan carries, and that widens the separation to
    neighbours, is the peak of the errors measured at the planning steps of this long
    (:mod:`agent.tracking_peak`).
    """

    goal_tolerance_m: float = 0.25
    hover_before_land_s: float = 2.0
    tracking_error_threshold_m: float = 0.3
    switch_margin: float = 0.05
    min_remaining_s: float = 0.3
    neighbour_timeout_s: float = 1.0
    vio_timeout_s: float = 0.5
    depth_timeout_s: float = 0.5
    share_maps: bool = True
    max_shared_features: int = 1500
    takeoff_altitude_m: float = 1.5
    hover_plan_duration_s: float = 1.0
    recovery_turn_rad: float = 0.785
    goal_approach_radius_m: float = 2.0
    max_retreat_s: float = 3.0
    facing_tolerance_rad: float = 0.3
    max_clock_skew_s: float = 0.5
    departed_hold_s: float = 30.0
    resume_settle_timeout_s: float = 10.0
    max_relaunches: int = 3
    hover_view_yaws: int = 24
    tracking_window_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("goal_tolerance_m", "tracking_error_threshold_m", "neighbour_timeout_s", "vio_timeout_s",
                     "depth_timeout_s", "takeoff_altitude_m", "hover_plan_duration_s", "max_clock_skew_s",
                     "tracking_window_s"):
            require(getattr(self, name) > 0.0, name, "must be positive")
        for name in ("hover_before_land_s", "switch_margin", "min_remaining_s", "recovery_turn_rad",
                     "resume_settle_timeout_s", "goal_approach_radius_m", "facing_tolerance_rad",
                     "max_retreat_s", "departed_hold_s"):
            require(getattr(self, name) >= 0.0, name, "must be non-negative")
        require(self.max_shared_features >= 1, "max_shared_features", "must be at least 1")
        require(self.max_relaunches >= 0, "max_relaunches", "must be non-negative")
        require(self.hover_view_yaws >= 0, "hover_view_yaws", "must be non-negative")


@dataclass(frozen=True)
class AgentConfig:
    """Everything one agent process runs on."""

    loops: LoopConfig = field(default_factory=LoopConfig)
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    correction: CorrectionConfig = field(default_factory=CorrectionConfig)
    obstacles: ObstacleMemoryConfig = field(default_factory=ObstacleMemoryConfig)
    views: ViewMemoryConfig = field(default_factory=ViewMemoryConfig)
    landmarks: LandmarkMemoryConfig = field(default_factory=LandmarkMemoryConfig)
    governor: GovernorConfig = field(default_factory=GovernorConfig)
    vehicle_frame: VehicleFrame = VehicleFrame.VIO


def with_geofence(config: AgentConfig, lo_W, hi_W) -> AgentConfig:
    """``config`` with the box ``lo_W < p < hi_W`` (W, m) added to the planner's half-spaces.

    A geofence: every trajectory the planner chooses, and the stop after it, keeps the vehicle
    (its centre, plus ``vehicle_radius_m``) inside the box, as a real operator's flight area
    demands and PX4's own fence would otherwise enforce by aborting the mission. Without one, in
    an 8-agent soak, agents climbed over their lanes' 3 m walls to 6.7 m, out of the 4 m-high
    world. ``covis launch`` and the lockstep evaluator fence each agent to its world's bounds.
    """
    safety = config.planner.safety
    fenced = dataclasses.replace(safety, half_spaces=(*safety.half_spaces, *box_half_spaces(lo_W, hi_W)))
    return dataclasses.replace(config, planner=dataclasses.replace(config.planner, safety=fenced))
