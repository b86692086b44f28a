"""One planning step: Algorithm 1 of the paper over a sampled candidate set, vectorised.

``plan(inputs, config, rng)`` samples ``n_traj`` minimum-jerk candidates in the camera's view
(:mod:`agent.candidates`), scores them all at once with ``k_goal R_goal + k_perc R_perc``
(:mod:`agent.rewards`), and returns the highest-scoring one that is input feasible (T-RO
recursion), position feasible (half-spaces, with the vehicle radius as margin), free in the
depth image and clear of every neighbour by ``d_safe`` — exactly the candidate that
Algorithm 1 would keep after seeing the same set (ties go to the lower index). The checks run
as a cascade on the candidates still in the running, so verdicts are reported for every
candidate as far as they were evaluated. If none passes the result says so; the runtime then
brakes to hover. ``score_trajectories`` scores arbitrary trajectories with the same objective
(the runtime's hysteresis scores the rest of its current trajectory with it), and
``check_trajectories`` runs every check on them.

Frames: everything in W (consensus frame). Times: 0 is the planning instant ("now");
neighbours' trajectories carry their start relative to now.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from agent.attitude import sample_poses
from agent.camera import CameraConfig
from agent.candidates import sample_candidates
from agent.collision import DepthView, inter_agent_clear, static_free
from agent.feasibility import InputFeasibility, input_feasibility, position_feasible
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory
from agent.rewards import CameraViews, NeighbourViews, goal_reward, perception_scores, pose_times
from protocol.errors import InputError
from protocol.messages import TrajectoryPlan, YawPolicy


def _vec3(value, name: str) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InputError(name, f"expected 3 finite numbers, got {np.shape(value)}")
    return a


@dataclass(frozen=True, eq=False)
class Neighbour:
    """A neighbour's latest shared trajectory, in W, starting ``start_rel_s`` from now."""

    agent: str
    trajectory: MinJerkTrajectory
    start_rel_s: float
    yaw_policy: YawPolicy = YawPolicy.VELOCITY
    yaw_rad: float = 0.0
    camera: CameraConfig | None = None  # None: assume the planning agent's own camera

    def __post_init__(self) -> None:
        if self.trajectory.n != 1:
            raise InputError("neighbours.trajectory", "a neighbour shares one trajectory")
        if not np.isfinite(self.start_rel_s):
            raise InputError("neighbours.start_rel_s", "must be finite")

    @classmethod
    def from_plan_message(cls, msg: TrajectoryPlan, now_ns: int, camera: CameraConfig | None = None) -> Neighbour:
        """From a received plan (already in W) and the receiver's current time on the same clock."""
        return cls(msg.agent, MinJerkTrajectory.from_plan_message(msg), (msg.t_start_ns - now_ns) * 1e-9,
                   msg.yaw_policy, msg.yaw_rad, camera)


@dataclass(frozen=True, eq=False)
class PlannerInputs:
    """Everything one planning step needs, in W.

    ``p0_W, v0_W, a0_W``: start state (the current trajectory's reference state at now, or the
    measured state); ``yaw0_rad`` its yaw; ``T_W_B``: the current pose estimate (the camera
    frustum for sampling is taken there); ``goal_W``; ``points_W (m, 3)``: the fused feature map
    (``point_cov_W (m, 3, 3)`` optional, unused by the reward); ``depth``: the latest depth view or
    None (then nothing is known to be free and every candidate fails the static check);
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
        object.__setattr__(self, "neighbours", tuple(self.neighbours))


class PlanStatus(enum.Enum):
    """Outcome of a planning step."""

    OK = "ok"
    NO_FEASIBLE_CANDIDATE = "no_feasible_candidate"
    NO_DEPTH_IMAGE = "no_depth_image"  # nothing known to be free: every candidate fails the static check


class CheckOutcome(enum.IntEnum):
    """Verdict of one check on one candidate."""

    NOT_EVALUATED = 0
    PASS = 1
    FAIL = 2


NOT_EVALUATED_DYNAMIC = -1  # code in ``PlanResult.dynamic`` for candidates never checked


@dataclass(frozen=True, eq=False)
class TrajectoryScores:
    """Objective terms of ``n`` trajectories: ``r_goal`` (m/s), ``r_perc`` (nats), ``total``;
    per pose ``(n, n_poses)``: times (s), visible and covisible feature counts."""

    r_goal: np.ndarray
    r_perc: np.ndarray
    total: np.ndarray
    pose_times_s: np.ndarray
    visible: np.ndarray
    covisible: np.ndarray


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planning step's outcome; ``index`` is -1 unless ``status`` is OK."""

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

    @property
    def ok(self) -> bool:
        return self.status is PlanStatus.OK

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


def _neighbour_views(inputs: PlannerInputs, config: PlannerConfig, t: np.ndarray) -> list[NeighbourViews]:
    views = []
    for nb in inputs.neighbours:
        cam = nb.camera or config.camera
        ps = sample_poses(nb.trajectory, (t - nb.start_rel_s).reshape(1, -1), nb.yaw_policy, nb.yaw_rad,
                          config.min_yaw_speed_mps, clamped=True)
        views.append(NeighbourViews(ps.T_W_C(cam.T_B_C).reshape(*t.shape, 4, 4), cam))
    return views


def score_trajectories(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig,
                       yaw_policy: YawPolicy | None = None, yaw_rad=None) -> TrajectoryScores:
    """``k_goal R_goal + k_perc R_perc`` of given trajectories (time 0 = now), with counts.

    Yaw defaults to the configured policy from ``inputs.yaw0_rad``. The perception terms and
    counts are computed even when ``k_perc == 0`` (evaluations compare the counts).
    """
    policy = config.yaw_policy if yaw_policy is None else yaw_policy
    yaw = inputs.yaw0_rad if yaw_rad is None else yaw_rad
    t = pose_times(trajs, config.perception.n_poses)
    poses = sample_poses(trajs, t, policy, yaw, config.min_yaw_speed_mps)
    views = CameraViews.from_poses(poses, config.camera.T_B_C)
    perc = perception_scores(views, inputs.points_W, config.camera, config.perception,
                             _neighbour_views(inputs, config, t))
    r_goal = goal_reward(trajs, inputs.goal_W)
    total = config.k_goal * r_goal + config.k_perc * perc.r_perc
    return TrajectoryScores(r_goal, perc.r_perc, total, t, perc.visible, perc.covisible)


def _static(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig):
    s = config.safety
    return static_free(trajs, inputs.depth, inputs.p0_W, vehicle_radius_m=s.vehicle_radius_m,
                       depth_margin_m=s.depth_margin_m, start_free_radius_m=s.start_free_radius_m,
                       spacing_m=s.collision_spacing_m)


def check_trajectories(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig) -> dict[str, np.ndarray]:
    """Every check on every trajectory: ``dynamic`` (InputFeasibility codes), ``position``,
    ``static``, ``inter_agent`` (bool), each ``(n,)``."""
    s = config.safety
    return {
        "dynamic": input_feasibility(trajs, config.limits),
        "position": position_feasible(trajs, s.half_spaces, s.vehicle_radius_m),
        "static": _static(trajs, inputs, config),
        "inter_agent": inter_agent_clear(trajs, [(nb.trajectory, nb.start_rel_s) for nb in inputs.neighbours],
                                         s.d_safe_m, s.collision_spacing_m),
    }


def _outcome(mask_evaluated: np.ndarray, passed: np.ndarray) -> np.ndarray:
    out = np.full(mask_evaluated.shape, int(CheckOutcome.NOT_EVALUATED), dtype=np.int8)
    out[mask_evaluated] = np.where(passed, int(CheckOutcome.PASS), int(CheckOutcome.FAIL))
    return out


def plan(inputs: PlannerInputs, config: PlannerConfig, rng: np.random.Generator) -> PlanResult:
    """One planning step (Algorithm 1); see the module docstring."""
    cands = sample_candidates(inputs.p0_W, inputs.v0_W, inputs.a0_W, inputs.T_W_B, config.camera, config.sampling, rng)
    scores = score_trajectories(cands, inputs, config)
    n = cands.n
    order = np.lexsort((np.arange(n), -scores.total))  # descending reward, ties by index
    s = config.safety
    # Cascade: each check only on the candidates that passed the previous ones.
    dynamic = input_feasibility(cands, config.limits)
    alive = dynamic == int(InputFeasibility.FEASIBLE)
    ev = alive.copy()
    pos_ok = position_feasible(cands.take(np.flatnonzero(ev)), s.half_spaces, s.vehicle_radius_m) if ev.any() else []
    position = _outcome(ev, np.asarray(pos_ok, dtype=bool))
    alive = position == int(CheckOutcome.PASS)
    ev = alive.copy()
    st_ok = _static(cands.take(np.flatnonzero(ev)), inputs, config) if ev.any() else []
    static = _outcome(ev, np.asarray(st_ok, dtype=bool))
    alive = static == int(CheckOutcome.PASS)
    ev = alive.copy()
    neigh = [(nb.trajectory, nb.start_rel_s) for nb in inputs.neighbours]
    ia_ok = (inter_agent_clear(cands.take(np.flatnonzero(ev)), neigh, s.d_safe_m, s.collision_spacing_m)
             if ev.any() else [])
    inter = _outcome(ev, np.asarray(ia_ok, dtype=bool))
    passed = inter == int(CheckOutcome.PASS)
    ranked = order[passed[order]]
    if ranked.size:
        status, index = PlanStatus.OK, int(ranked[0])
    else:
        status = PlanStatus.NO_DEPTH_IMAGE if inputs.depth is None else PlanStatus.NO_FEASIBLE_CANDIDATE
        index = -1
    counters = {
        "candidates": n,
        "input_feasible": int(np.sum(dynamic == int(InputFeasibility.FEASIBLE))),
        "position_feasible": int(np.sum(position == int(CheckOutcome.PASS))),
        "static_free": int(np.sum(static == int(CheckOutcome.PASS))),
        "agents_clear": int(np.sum(passed)),
    }
    return PlanResult(status, cands, scores, order, dynamic, position, static, inter, index, config.yaw_policy,
                      float(inputs.yaw0_rad), counters)
