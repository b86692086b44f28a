"""What :class:`agent.core.AgentCore`'s steps hand back: the planning step's proposal and
decision, the communication step's outcome, and the agent's own latest sensor inputs."""

from __future__ import annotations

import collections
import enum
from dataclasses import dataclass, field
from typing import Any

from agent.active_plan import ActivePlan
from agent.alignment_types import AlignmentResult
from agent.planner import PlannerInputs, PlanResult
from protocol.messages import DepthImage, FeatureMap, VioEstimate


class Decision(enum.Enum):
    NEW = "new"  # adopt the planner's choice
    KEEP = "keep"  # the current trajectory stays (hysteresis, or nothing better that is feasible)
    BRAKE = "brake"  # nothing feasible and the current trajectory is invalid: brake to hover
    HOLD = "hold"  # not flying freely (goal reached, landing, inputs missing): hold position
    TURN = "turn"  # at rest with nothing feasible in view: turn in place to look elsewhere
    SKIP = "skip"  # not planning in this mode


@dataclass(frozen=True, eq=False)
class PlanProposal:
    """The outcome of :meth:`AgentCore.propose_plan`, to be committed or discarded."""

    now_ns: int
    decision: Decision
    plan: ActivePlan | None
    record: dict[str, Any]
    result: PlanResult | None = None
    # What the step planned with, for the recheck (AgentCore.recheck): its inputs and how many
    # neighbour plans the core had taken in when it began.
    inputs: PlannerInputs | None = None
    plans_taken: int = -1


@dataclass(frozen=True, eq=False)
class CommOutcome:
    feature_map: FeatureMap | None
    alignment: AlignmentResult | None
    record: dict[str, Any]


@dataclass
class OwnInputs:
    """The agent's own latest VIO estimate and depth image, when they arrived, and its recent VIO poses."""

    vio: VioEstimate | None = None
    vio_rx_ns: int = 0
    depth: DepthImage | None = None
    depth_rx_ns: int = 0
    poses: collections.OrderedDict = field(default_factory=collections.OrderedDict)  # stamp -> T_V_B
