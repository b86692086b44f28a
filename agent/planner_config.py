"""Planner configuration: frozen dataclasses, loadable from TOML with ``protocol.config``.

Weights. ``R_goal`` is in m/s (candidates here make roughly -2 to +6 m/s) and ``R_perc`` in nats
(mean log det of a 6x6 information matrix: ~50-60 for a pose seeing ~100 features, +4.2 per
doubling of the features, ``6 ln eps = -27.6`` for a blind pose). ``k_goal = 1``,
``k_perc = 0.02`` values a doubling of the visible features (4.2 nats) like 0.08 m/s of goal
progress and a fully blind pose (of ten) like ~0.16 m/s. Measured in the floor-and-wall scene
(features on the wall only, ``tests/test_planner.py``, 10 seeds): single steps see ~2.7x the
features of the perception-agnostic choice (62 vs 23 per pose) for ~7 % less progress (4.65 vs
5.0 m/s); a receding-horizon flight to a goal 3 m from the wall reaches it (0.08 m). Known
trade-off: for a goal 4-6 m away from the only features the agent settles 1-1.6 m short (the
perception term wins once little progress is left), where k_perc = 0 gets within 0.3 m; with
k_perc = 0.05 single steps see ~6x the features for ~27 % less progress. ``k_perc = 0`` is the
perception-agnostic baseline. The evaluation issue tunes these with full runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from agent.camera import CameraConfig
from agent.candidates import CandidateConfig
from agent.feasibility import DynamicLimits, HalfSpace
from agent.rewards import PerceptionConfig
from protocol.config import require
from protocol.messages import YawPolicy


@dataclass(frozen=True)
class SafetyConfig:
    """Collision and workspace constraints.

    ``vehicle_radius_m``: the vehicle's bounding radius (also the margin to every half-space).
    ``depth_margin_m``: extra clearance to depth returns. ``start_free_radius_m``: the ball around
    the current position that is free by definition (the camera cannot see it). ``d_safe_m``:
    minimum centre distance to any neighbour. ``collision_spacing_m``: sample spacing of the
    static and inter-agent checks. ``half_spaces``: allowed sides of planes; default: above a
    floor at z = 0 (the consensus frame's ground, as in the simulated worlds).
    """

    vehicle_radius_m: float = 0.25
    depth_margin_m: float = 0.15
    start_free_radius_m: float = 0.4
    d_safe_m: float = 0.6
    collision_spacing_m: float = 0.1
    half_spaces: tuple[HalfSpace, ...] = (HalfSpace(),)

    def __post_init__(self) -> None:
        require(self.vehicle_radius_m >= 0.0, "vehicle_radius_m", "must be >= 0")
        require(self.depth_margin_m >= 0.0, "depth_margin_m", "must be >= 0")
        require(self.start_free_radius_m >= 0.0, "start_free_radius_m", "must be >= 0")
        require(self.d_safe_m >= 0.0, "d_safe_m", "must be >= 0")
        require(self.collision_spacing_m > 0.0, "collision_spacing_m", "must be positive")


@dataclass(frozen=True)
class PlannerConfig:
    """All planner parameters (see the module docstring for the weights)."""

    k_goal: float = 1.0
    k_perc: float = 0.02
    yaw_policy: YawPolicy = YawPolicy.VELOCITY
    min_yaw_speed_mps: float = 0.3
    sampling: CandidateConfig = field(default_factory=CandidateConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    limits: DynamicLimits = field(default_factory=DynamicLimits)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self) -> None:
        require(self.k_goal >= 0.0, "k_goal", "must be >= 0")
        require(self.k_perc >= 0.0, "k_perc", "must be >= 0")
        require(self.min_yaw_speed_mps > 0.0, "min_yaw_speed_mps", "must be positive")
