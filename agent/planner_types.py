"""The planner's inputs and outputs (:func:`agent.planner.plan`): what a planning step is given
(its start state, map, depth views, neighbours, the incumbent trajectory) and what it returns
(the candidates, their scores, the checks' verdicts as evaluated, the choice)."""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, field

import numpy as np

from agent.camera import CameraConfig
from agent.collision import DepthView
from agent.planner_config import CheckStrategy
from agent.point_grid import PointGrid
from agent.primitives import MinJerkTrajectory
from protocol.errors import InputError
from protocol.messages import TrajectoryPlan, YawPolicy


def _vec3(value, name: str) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InputError(name, f"expected 3 finite numbers, got {np.shape(value)}")
    return a


def _check_sigma(value: float, name: str) -> None:
    if not (np.isfinite(value) and value >= 0.0):
        raise InputError(name, "must be finite and >= 0")


@dataclass(frozen=True, eq=False)
class Neighbour:
    """A neighbour's latest shared trajectory, in W, starting ``start_rel_s`` from now."""

    agent: str
    trajectory: MinJerkTrajectory
    start_rel_s: float
    yaw_policy: YawPolicy = YawPolicy.VELOCITY
    yaw_rad: float = 0.0
    camera: CameraConfig | None = None  # None: assume the planning agent's own camera
    position_sigma_m: float = 0.0  # std of its position estimate in W (m), from its shared pose covariance
    peak_speed_mps: float | None = None  # collision.peak_speed of the trajectory if known (else computed)
    sees: bool = True  # False: a departed vehicle (agent.neighbours), avoided but not in the covisibility
    tracking_peak_m: float = 0.0  # how far its vehicle flies off its plans (m), as it shared it (agent.tracking_peak)

    def __post_init__(self) -> None:
        if self.trajectory.n != 1:
            raise InputError("neighbours.trajectory", "a neighbour shares one trajectory")
        if not np.isfinite(self.start_rel_s):
            raise InputError("neighbours.start_rel_s", "must be finite")
        _check_sigma(self.position_sigma_m, "neighbours.position_sigma_m")
        _check_sigma(self.tracking_peak_m, "neighbours.tracking_peak_m")
        if self.peak_speed_mps is not None and not (np.isfinite(self.peak_speed_mps) and self.peak_speed_mps >= 0.0):
            raise InputError("neighbours.peak_speed_mps", "must be finite and non-negative")

    @classmethod
    def from_plan_message(cls, msg: TrajectoryPlan, now_ns: int, camera: CameraConfig | None = None,
                          position_sigma_m: float = 0.0, *, trajectory: MinJerkTrajectory | None = None,
                          peak_speed_mps: float | None = None) -> Neighbour:
        """From a received plan (already in W) and the receiver's current time on the same clock.

        ``trajectory`` (and its ``peak_speed_mps``): the plan's, if the caller built it already
        (a plan is used over several planning steps)."""
        traj = MinJerkTrajectory.from_plan_message(msg) if trajectory is None else trajectory
        return cls(msg.agent, traj, (msg.t_start_ns - now_ns) * 1e-9, msg.yaw_policy, msg.yaw_rad, camera,
                   position_sigma_m, peak_speed_mps, tracking_peak_m=msg.tracking_peak_m)


@dataclass(frozen=True, eq=False)
class PlannerInputs:
    """Everything one planning step needs, in W.

    ``p0_W, v0_W, a0_W``: start state (the current trajectory's reference state at now, or the
    measured state); ``yaw0_rad`` its yaw; ``T_W_B``: the current pose estimate (the camera
    frustum for sampling is taken there); ``goal_W``; ``points_W (m, 3)``: the fused feature map
    (``point_cov_W (m, 3, 3)`` optional, unused by the reward); ``depth``: the latest depth view or
    None (then nothing is known to be free and every candidate fails the static check);
    ``past_depth``: earlier depth views, consulted for what ``depth`` cannot judge;
    ``neighbours``: their latest trajectories.
    """

    p0_W: np.ndarray
    v0_W: np.ndarray
    a0_W: np.ndarray
    yaw0_rad: float
    T_W_B: np.ndarray
    goal_W: np.ndarray
    points_W: np.ndarray
    depth: DepthView | None = None
    neighbours: tuple[Neighbour, ...] = ()
    point_cov_W: np.ndarray | None = None
    obstacle_points_W: np.ndarray | None = None  # (k, 3) surfaces seen recently (agent.obstacle_memory)
    position_sigma_m: float = 0.0  # std of the own position estimate in W (m): widens the neighbour separation
    tracking_error_m: float = 0.0  # measured position minus the start state (m): widens the obstacle clearance
    tracking_peak_m: float = 0.0  # the own recent peak tracking error (m, agent.tracking_peak): widens the separation
    past_depth: tuple[DepthView, ...] = ()  # earlier views, newest first (agent.view_memory)

    @functools.cached_property
    def obstacle_tree(self):
        """``obstacle_points_W`` for clearance queries (:class:`agent.point_grid.PointGrid`), built
        once for every check on these inputs (None if empty)."""
        pts = self.obstacle_points_W
        if pts is None or len(pts) == 0:
            return None
        return PointGrid(pts)

    def __post_init__(self) -> None:
        for name in ("p0_W", "v0_W", "a0_W", "goal_W"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        T = np.asarray(self.T_W_B, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InputError("T_W_B", "expected a finite 4x4 transform")
        object.__setattr__(self, "T_W_B", T)
        pts = np.asarray(self.points_W, dtype=float).reshape(-1, 3) if np.size(self.points_W) else np.zeros((0, 3))
        if not np.isfinite(pts).all():
            raise InputError("points_W", "contains NaN or infinite values")
        object.__setattr__(self, "points_W", np.ascontiguousarray(pts))
        if not np.isfinite(self.yaw0_rad):
            raise InputError("yaw0_rad", "must be finite")
        _check_sigma(self.position_sigma_m, "position_sigma_m")
        _check_sigma(self.tracking_error_m, "tracking_error_m")
        _check_sigma(self.tracking_peak_m, "tracking_peak_m")
        object.__setattr__(self, "neighbours", tuple(self.neighbours))
        object.__setattr__(self, "past_depth", tuple(self.past_depth))


@dataclass(frozen=True, eq=False)
class Incumbent:
    """The rest of the trajectory being flown (re-timed: 0 = now) and its yaw: the runtime keeps
    it unless a candidate beats it by a margin, so the planner scores and checks it with the
    candidates (one batch instead of a second pass with its own fixed costs)."""

    trajectory: MinJerkTrajectory  # n == 1, in W
    yaw_policy: YawPolicy
    yaw_rad: float

    def __post_init__(self) -> None:
        if self.trajectory.n != 1:
            raise InputError("incumbent.trajectory", "expected a single trajectory")


class PlanStatus(enum.Enum):
    """Outcome of a planning step."""

    OK = "ok"
    NO_FEASIBLE_CANDIDATE = "no_feasible_candidate"
    NO_DEPTH_IMAGE = "no_depth_image"  # nothing known to be free: every candidate fails the static check
    # None passed, the current trajectory neither; the chosen one passed every check but the
    # inter-agent one and keeps more clearance than a brake would (SafetyConfig.least_shortfall).
    LEAST_SHORTFALL = "least_shortfall"


class CheckOutcome(enum.IntEnum):
    """Verdict of one check on one candidate."""

    NOT_EVALUATED = 0
    PASS = 1
    FAIL = 2


NOT_EVALUATED_DYNAMIC = -1  # code in ``PlanResult.dynamic`` for candidates never checked


@dataclass(frozen=True, eq=False)
class TrajectoryScores:
    """Objective terms of ``n`` trajectories: ``r_goal`` (m/s), ``r_perc`` (nats), ``total``;
    per pose ``(n, n_poses)``: times (s), visible and covisible feature counts;
    ``perception_weight``: the ``k_perc`` used in ``total`` (after the taper).

    Where perception was not scored (see ``PerceptionConfig.lazy_when_unweighted`` and
    ``lazy_below_floor``) ``r_perc`` is NaN and the counts -1; ``total`` too is NaN there when
    the weight is positive (such trajectories rank last within their tier)."""

    r_goal: np.ndarray
    r_perc: np.ndarray
    total: np.ndarray
    pose_times_s: np.ndarray
    visible: np.ndarray
    covisible: np.ndarray
    perception_weight: float = float("nan")
    eligible: np.ndarray | None = None  # (n,) bool: within the progress floor (None: all)

    def ranking(self) -> np.ndarray:
        """Indices by preference: eligible before the rest, then descending ``total``, then index.

        Algorithm 1's "descending reward" with the progress floor (see :mod:`agent.planner_config`).
        """
        n = self.total.shape[0]
        eligible = np.ones(n, dtype=bool) if self.eligible is None else self.eligible
        return np.lexsort((np.arange(n), -self.total, ~eligible))


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planning step's outcome; ``index`` is -1 unless ``status`` is OK or LEAST_SHORTFALL.

    Per-candidate verdicts, each ``(n,)`` and *as evaluated* (see the module docstring):
    ``dynamic`` holds :class:`InputFeasibility` codes (``INFEASIBLE_SPEED`` for the speed
    limits) or ``NOT_EVALUATED_DYNAMIC``; ``position``, ``static`` and ``inter_agent`` hold
    :class:`CheckOutcome` codes. ``order`` ranks all candidates by descending total reward.

    ``counters`` (for logs): ``candidates`` (n); ``evaluated``, the candidates whose checks ran
    (always the first ones of ``order``; all of them with ``CheckStrategy.ALL``);
    ``check_rounds``, the chunks it took; then, among the evaluated, how many passed each check
    *and all checks before it* (the cascade): ``input_feasible`` (speed limits and inputs),
    ``position_feasible``, ``static_free``, ``agents_clear``; and ``speed_limited``, how many
    failed the speed limits.
    """

    status: PlanStatus
    candidates: MinJerkTrajectory
    scores: TrajectoryScores
    order: np.ndarray  # candidate indices by descending total reward
    dynamic: np.ndarray  # (n,) InputFeasibility code, or NOT_EVALUATED_DYNAMIC
    position: np.ndarray  # (n,) CheckOutcome
    static: np.ndarray  # (n,) CheckOutcome
    inter_agent: np.ndarray  # (n,) CheckOutcome
    index: int
    yaw_policy: YawPolicy
    yaw_rad: float
    counters: dict[str, int] = field(default_factory=dict)
    checks: CheckStrategy = CheckStrategy.LAZY
    incumbent_total: float | None = None  # the incumbent's objective if it passed every check, else None

    @property
    def evaluated(self) -> np.ndarray:
        """``(n,)`` bool: the candidates whose checks ran (at least the dynamic one)."""
        return self.dynamic != NOT_EVALUATED_DYNAMIC

    @property
    def ok(self) -> bool:
        """A trajectory was chosen (``OK`` or ``LEAST_SHORTFALL``)."""
        return self.status in (PlanStatus.OK, PlanStatus.LEAST_SHORTFALL)

    @property
    def trajectory(self) -> MinJerkTrajectory | None:
        return self.candidates.take(self.index) if self.ok else None

    @property
    def visible_counts(self) -> np.ndarray | None:
        """Visible features per pose of the chosen trajectory, ``(n_poses,)``."""
        return self.scores.visible[self.index] if self.ok else None

    @property
    def covisible_counts(self) -> np.ndarray | None:
        return self.scores.covisible[self.index] if self.ok else None

    def to_plan_message(self, agent: str, seq: int, t_start_ns: int) -> TrajectoryPlan:
        if not self.ok:
            raise InputError("result", f"no trajectory to publish ({self.status.value})")
        return self.trajectory.to_plan_message(agent, seq, t_start_ns, self.yaw_policy, self.yaw_rad)
