"""One planning step: Algorithm 1 of the paper over a sampled candidate set, vectorised.

``plan(inputs, config, rng)`` samples ``n_traj`` minimum-jerk candidates in the camera's view
(:mod:`agent.candidates`, timed to respect the speed limits), scores them all at once with
``k_goal R_goal + k_perc_eff R_perc`` (:mod:`agent.rewards`; ``k_perc_eff`` tapers near the
goal, see :mod:`agent.planner_config`), and returns the highest-scoring one that is
dynamically feasible (speed limits and the T-RO input test), position feasible (half-spaces,
with the vehicle radius as margin), free in the depth image, with room to stop after its end
(``SafetyConfig.stop_check``: the stop that follows it passes the half-space and depth checks
too), and clear of every neighbour by ``d_safe`` -- exactly the candidate that Algorithm 1
would keep after seeing the same set (ties go to the lower index). If none passes the result
says so; the runtime then brakes to hover (:func:`agent.brake.brake_trajectory`).

Checks run lazily by default (``CheckStrategy.LAZY``): on the best candidates in descending
reward, in chunks of ``first_check_chunk`` that double in size, each chunk as a cascade (each
check only on the candidates that passed the previous ones), until a chunk holds a candidate
that passes everything. The first such candidate in reward order is Algorithm 1's answer. The
per-candidate verdicts of :class:`PlanResult` are therefore *as evaluated*: ``NOT_EVALUATED``
(``NOT_EVALUATED_DYNAMIC`` in ``dynamic``) for candidates that were never reached or that failed
an earlier check. ``CheckStrategy.ALL`` runs every check on every candidate instead (no
cascade), and :func:`check_trajectories` does so for any trajectories.

``score_trajectories`` scores arbitrary trajectories with the same objective. The runtime's
hysteresis passes the rest of its current trajectory as ``plan(..., incumbent=)``: it is scored
and checked in the candidates' batch and its objective returned (``incumbent_total``).

Frames: everything in W (consensus frame). Times: 0 is the planning instant ("now");
neighbours' trajectories carry their start relative to now.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, field, replace

import numpy as np

from agent.attitude import camera_poses, sample_poses
from agent.brake import brake_trajectory, terminal_stops
from agent.camera import CameraConfig
from agent.candidates import goal_candidates, sample_candidates
from agent.collision import DepthView, inter_agent_clear, peak_speed, separation_shortfall, static_free
from agent.feasibility import GRAVITY_W, InputFeasibility, dynamic_feasibility, peak_speeds, position_feasible
from agent.planner_config import CheckStrategy, MemoryScope, PlannerConfig
from agent.point_grid import PointGrid
from agent.primitives import MinJerkTrajectory
from agent.rewards import CameraViews, NeighbourViews, goal_reward, perception_scores, pose_times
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


def _neighbour_views(inputs: PlannerInputs, config: PlannerConfig, t: np.ndarray) -> list[NeighbourViews]:
    """Each neighbour's camera poses at the candidates' pose times ``t (n, k)`` (held after its end).

    Neighbours that share a yaw policy and a camera mount are evaluated as one batch (one
    trajectory per neighbour, each at its own times ``t - start_rel_s``): with seven
    neighbours, one call per neighbour cost a fifth of a planning step. Every operation is
    per element, so the poses are those of one call per neighbour.
    """
    nbs = [nb for nb in inputs.neighbours if nb.sees]
    cams = [nb.camera or config.camera for nb in nbs]
    groups: dict[tuple, list[int]] = {}
    for q, (nb, cam) in enumerate(zip(nbs, cams, strict=True)):
        groups.setdefault((nb.yaw_policy, cam.T_B_C.tobytes()), []).append(q)
    T_W_C: list[np.ndarray | None] = [None] * len(nbs)
    flat = t.reshape(1, -1)
    for (policy, _), members in groups.items():
        trajs = MinJerkTrajectory.concatenate([nbs[q].trajectory for q in members])
        times = flat - np.array([nbs[q].start_rel_s for q in members])[:, None]
        yaw = np.array([nbs[q].yaw_rad for q in members], dtype=float)
        poses = camera_poses(trajs, times, policy, yaw, cams[members[0]].T_B_C, config.min_yaw_speed_mps)
        for row, q in enumerate(members):
            T_W_C[q] = poses[row].reshape(*t.shape, 4, 4)
    return [NeighbourViews(T, cam) for T, cam in zip(T_W_C, cams, strict=True)]


def score_trajectories(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig,
                       yaw_policy: YawPolicy | None = None, yaw_rad=None, perception: bool = True) -> TrajectoryScores:
    """``k_goal R_goal + k_perc_eff R_perc`` of given trajectories (time 0 = now), with counts.

    ``k_perc_eff`` is ``config.perception_weight`` at the distance from ``inputs.p0_W`` to the
    goal. Yaw defaults to the configured policy from ``inputs.yaw0_rad``. The perception terms
    and counts are computed for every trajectory, also when the weight is 0, unless
    ``perception=False``: then ``r_perc`` is NaN and the counts are -1 (see :func:`plan`, which
    scores the perception of its choice alone when the weight is 0).
    """
    policy = config.yaw_policy if yaw_policy is None else yaw_policy
    yaw = inputs.yaw0_rad if yaw_rad is None else yaw_rad
    t = pose_times(trajs, config.perception.n_poses)
    r_goal = goal_reward(trajs, inputs.goal_W)
    k_perc = perception_weight(inputs, config)
    if perception:
        poses = sample_poses(trajs, t, policy, yaw, config.min_yaw_speed_mps)
        views = CameraViews.from_poses(poses, config.camera.T_B_C)
        perc = perception_scores(views, inputs.points_W, config.camera, config.perception,
                                 _neighbour_views(inputs, config, t))
        r_perc, visible, covisible = perc.r_perc, perc.visible, perc.covisible
        total = config.k_goal * r_goal + k_perc * r_perc
    else:
        r_perc, visible, covisible = np.full(trajs.n, np.nan), np.full(t.shape, -1), np.full(t.shape, -1)
        total = config.k_goal * r_goal + k_perc * np.zeros(trajs.n)  # the arithmetic of a zero-weight sum
    return TrajectoryScores(r_goal, r_perc, total, t, visible, covisible, k_perc,
                            progress_eligible(r_goal, config.progress_floor))


def perception_weight(inputs: PlannerInputs, config: PlannerConfig) -> float:
    """``k_perc_eff``: ``config.perception_weight`` at the distance from ``inputs.p0_W`` to the goal."""
    return config.perception_weight(float(np.linalg.norm(inputs.goal_W - inputs.p0_W)))


def _perception_counts(inputs: PlannerInputs, config: PlannerConfig) -> bool:
    """Whether every candidate's perception must be scored (a positive weight, or not lazy)."""
    return perception_weight(inputs, config) > 0.0 or not config.perception.lazy_when_unweighted


def _perceive(pooled: TrajectoryScores, idx: np.ndarray, pool: MinJerkTrajectory, inputs: PlannerInputs,
              config: PlannerConfig, yaw=None, *, totals: bool = True) -> TrajectoryScores:
    """``pooled`` with the perception terms, counts and (unless ``totals`` is False) totals of
    trajectories ``idx`` scored.

    ``yaw``: the pool's per-trajectory initial yaw (None: ``inputs.yaw0_rad``). Each
    trajectory's score is its own (the information kernel culls per trajectory, the sums are per
    pose), so scoring a subset gives the values that scoring the whole pool would. With no
    weight on perception the totals are already right and stay as they are (``totals=False``:
    the records of the agnostic choice).
    """
    if idx.size == 0:
        return pooled
    sub = score_trajectories(pool.take(idx), inputs, config, yaw_rad=None if yaw is None else yaw[idx])
    names = ("r_perc", "total", "visible", "covisible") if totals else ("r_perc", "visible", "covisible")
    out = {name: getattr(pooled, name).copy() for name in names}
    for name, values in out.items():
        values[idx] = getattr(sub, name)
    return replace(pooled, **out)


def required_separation(safety, sigma_self_m: float, sigma_neighbour_m: float, tracking_self_m: float = 0.0,
                        tracking_neighbour_m: float = 0.0) -> float:
    """The separation (m) two plans must keep so that the true positions keep ``d_safe_m``.

    Between a plan and the vehicle that flies it lie two errors, and each vehicle has both:
    its estimate is off the truth, and its measured position is off the plan.

    * Estimation: ``separation_sigma_k`` standard deviations of the relative position
      (independent errors: ``hypot`` of the two sigmas), at least ``separation_margin_min_m``
      (reported covariances can be over-confident: two corrected estimates 0.1 m apart in
      relative error came 0.53 m close with a 3-sigma margin of ~2 cm) and at most
      ``separation_margin_max_m`` (a diverged estimate must not push every neighbour out of a
      corridor).
    * Tracking: the sum of the two vehicles' recent peak tracking errors
      (:mod:`agent.tracking_peak`; the two may fly off towards each other), at most
      ``separation_tracking_max_m``.
    """
    margin = safety.separation_sigma_k * float(np.hypot(sigma_self_m, sigma_neighbour_m))
    tracking = min(safety.separation_tracking_max_m, tracking_self_m + tracking_neighbour_m)
    return (safety.d_safe_m + min(safety.separation_margin_max_m, max(safety.separation_margin_min_m, margin))
            + tracking)


def progress_eligible(r_goal: np.ndarray, progress_floor: float) -> np.ndarray:
    """``(n,)`` bool: ``R_goal >= R_max - (1 - rho) |R_max|`` with ``R_max`` the best ``R_goal`` of the set.

    ``rho = progress_floor`` (0: every candidate is eligible). For ``R_max > 0`` this is
    ``R_goal >= rho R_max``; when every candidate recedes it keeps those within the same
    fraction of the least bad one.
    """
    r_goal = np.asarray(r_goal, dtype=float)
    if progress_floor <= 0.0 or r_goal.size == 0:
        return np.ones(r_goal.shape, dtype=bool)
    r_max = float(r_goal.max())
    return r_goal >= r_max - (1.0 - progress_floor) * abs(r_max)


def _peak_speed_of(nb: Neighbour) -> float:
    return float(peak_speed(nb.trajectory)[0]) if nb.peak_speed_mps is None else nb.peak_speed_mps


class _Checks:
    """The checks of Algorithm 1 on a candidate set, run on demand and remembered.

    What the checks share is computed once: each candidate's exact peak speeds (the speed limit,
    and the sample spacing of both collision checks) and each neighbour's peak speed.
    """

    def __init__(self, cands: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig,
                 may_remember: np.ndarray | None = None):
        self.cands, self.inputs, self.config = cands, inputs, config
        n = cands.n
        # Which trajectories the depth check may judge by earlier views (SafetyConfig.memory_scope;
        # None: all of them).
        self.may_remember = np.ones(n, dtype=bool) if may_remember is None else np.asarray(may_remember, dtype=bool)
        self.dynamic = np.full(n, NOT_EVALUATED_DYNAMIC, dtype=np.int8)
        self.position = np.full(n, int(CheckOutcome.NOT_EVALUATED), dtype=np.int8)
        self.static = self.position.copy()
        self.inter_agent = self.position.copy()
        self.speed_bound = np.full(n, np.nan)
        self._neighbours = None
        self._stops = self._stop_speed = None

    def stops(self, idx: np.ndarray) -> tuple[MinJerkTrajectory, np.ndarray]:
        """The terminal stops (:func:`agent.brake.terminal_stops`) of candidates ``idx`` and
        their peak speeds (:func:`agent.collision.peak_speed`, the sample spacing of both checks).

        Built once for the whole set on first use: both the depth and the inter-agent checks
        need them, and for the handful of candidates a check round reaches the work is all
        per-call overhead, so one batch of all costs about what one of a few does. Each stop
        and its speed depend on its own candidate alone, so the rows equal those of a batch of
        ``idx``.
        """
        if self._stops is None:
            s = self.config.safety
            self._stops = terminal_stops(self.cands, s.stop_decel_mps2, s.stop_overshoot_s)
            self._stop_speed = peak_speed(self._stops)
        return self._stops.take(idx), self._stop_speed[idx]

    @property
    def remembered(self):
        return self.inputs.obstacle_tree

    def neighbours(self):
        """``(trajectory, start_rel_s, peak speed, required separation)`` per neighbour."""
        if self._neighbours is None:
            s = self.config.safety
            self._neighbours = [(nb.trajectory, nb.start_rel_s, _peak_speed_of(nb),
                                 required_separation(s, self.inputs.position_sigma_m, nb.position_sigma_m,
                                                     self.inputs.tracking_peak_m, nb.tracking_peak_m))
                                for nb in self.inputs.neighbours]
        return self._neighbours

    def _mark(self, target: np.ndarray, idx: np.ndarray, passed: np.ndarray) -> None:
        target[idx] = np.where(passed, int(CheckOutcome.PASS), int(CheckOutcome.FAIL))

    def bound_speeds(self, idx: np.ndarray, sub: MinJerkTrajectory | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Peak speeds (total, vertical) of candidates ``idx`` (``sub``: their trajectories, if
        taken already); the total, just above, becomes their ``speed_bound``, which sets the
        sample spacing of the depth and inter-agent checks."""
        sub = self.cands.take(idx) if sub is None else sub
        speed, vertical = peak_speeds(sub, -GRAVITY_W / np.linalg.norm(GRAVITY_W))
        self.speed_bound[idx] = speed * (1.0 + 1e-9) + 1e-3
        return speed, vertical

    def dynamic_on(self, idx: np.ndarray) -> np.ndarray:
        sub = self.cands.take(idx)
        speed, vertical = self.bound_speeds(idx, sub)
        self.dynamic[idx] = dynamic_feasibility(sub, self.config.limits, peaks=(speed, vertical))
        return self.dynamic[idx] == int(InputFeasibility.FEASIBLE)

    def position_on(self, idx: np.ndarray) -> np.ndarray:
        s = self.config.safety
        # Recovering: a vehicle already outside a half-space (past a fence) may only head back.
        ok = position_feasible(self.cands.take(idx), s.half_spaces, s.vehicle_radius_m, recovering=True)
        self._mark(self.position, idx, ok)
        return ok

    def static_on(self, idx: np.ndarray) -> np.ndarray:
        s = self.config.safety
        # The depth margin covers tracking errors up to its size; beyond it the clearance grows.
        margin = min(max(s.depth_margin_m, self.inputs.tracking_error_m), s.depth_margin_m + s.tracking_margin_max_m)
        common = dict(vehicle_radius_m=s.vehicle_radius_m, depth_margin_m=margin,
                      start_free_radius_m=s.start_free_radius_m, start_self_radius_m=s.start_self_radius_m,
                      spacing_m=s.collision_spacing_m,
                      remembered=self.remembered)
        ok = np.zeros(idx.size, dtype=bool)
        remember = self.may_remember[idx]
        for part, past in ((~remember, ()), (remember, self.inputs.past_depth)):
            if part.any():
                ok[part] = self._static_free(idx[part], dict(common, past=past))
        self._mark(self.static, idx, ok)
        return ok

    def _static_free(self, idx: np.ndarray, common: dict) -> np.ndarray:
        s = self.config.safety
        sub = self.cands.take(idx)
        ok = static_free(sub, self.inputs.depth, self.inputs.p0_W, speed_bound=self.speed_bound[idx], **common)
        if s.stop_check and ok.any():
            # Room to stop after the end (see SafetyConfig): the same checks on the stop that follows.
            stops, speed = self.stops(idx[ok])
            tail_ok = position_feasible(stops, s.half_spaces, s.vehicle_radius_m, recovering=True)
            if tail_ok.any():
                tail_ok[tail_ok] = static_free(stops.take(tail_ok), self.inputs.depth, self.inputs.p0_W,
                                               speed_bound=speed[tail_ok], **common)
            ok[ok] = tail_ok
        return ok

    def inter_agent_on(self, idx: np.ndarray) -> np.ndarray:
        s = self.config.safety
        sub = self.cands.take(idx)
        ok = inter_agent_clear(sub, self.neighbours(), s.d_safe_m, s.collision_spacing_m,
                               speed_bound=self.speed_bound[idx])
        if s.stop_check and ok.any() and self.neighbours():
            # The stop after the end too (as for the static checks): a candidate that ends at
            # speed 1 m short of a neighbour's path is clear over its duration, but no later plan
            # could stop in time (two vehicles head-on in an 8-agent soak came 0.29 m close so).
            stops, speed = self.stops(idx[ok])
            ok[ok] = inter_agent_clear(stops, self.neighbours(), s.d_safe_m, s.collision_spacing_m, speed_bound=speed,
                                       t0_s=self.cands.duration_s[idx[ok]])
        self._mark(self.inter_agent, idx, ok)
        return ok

    def shortfall_on(self, idx: np.ndarray) -> np.ndarray:
        """:func:`agent.collision.separation_shortfall` of candidates ``idx`` (already through the
        dynamic check), the least of the candidate's and its terminal stop's; ``(len(idx),)`` m."""
        s = self.config.safety
        short = separation_shortfall(self.cands.take(idx), self.neighbours(), s.d_safe_m, s.collision_spacing_m,
                                     speed_bound=self.speed_bound[idx])
        if s.stop_check:
            stops, speed = self.stops(idx)
            short = np.minimum(short, separation_shortfall(stops, self.neighbours(), s.d_safe_m, s.collision_spacing_m,
                                                           speed_bound=speed, t0_s=self.cands.duration_s[idx]))
        return short

    def cascade(self, idx: np.ndarray) -> np.ndarray:
        """All checks on ``idx``, each on the survivors of the previous ones; ``(len(idx),)`` bool."""
        alive = idx
        for check in (self.dynamic_on, self.position_on, self.static_on, self.inter_agent_on):
            if not alive.size:
                break
            alive = alive[check(alive)]
        return np.isin(idx, alive)

    def everything(self) -> np.ndarray:
        """Every check on every candidate (no cascade); ``(n,)`` bool: passed all."""
        idx = np.arange(self.cands.n)
        ok = self.dynamic_on(idx)
        ok &= self.position_on(idx)
        ok &= self.static_on(idx)
        ok &= self.inter_agent_on(idx)
        return ok


def check_trajectories(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig) -> dict[str, np.ndarray]:
    """Every check on every trajectory: ``dynamic`` (:class:`InputFeasibility` codes, including
    ``INFEASIBLE_SPEED``), ``position``, ``static``, ``inter_agent`` (bool), each ``(n,)``. The
    depth check may use the earlier views of ``inputs`` unless ``memory_scope`` is ``NONE``."""
    remember = config.safety.memory_scope is not MemoryScope.NONE
    checks = _Checks(trajs, inputs, config, np.full(trajs.n, remember))
    checks.everything()
    passed = int(CheckOutcome.PASS)
    return {"dynamic": checks.dynamic.copy(), "position": checks.position == passed,
            "static": checks.static == passed, "inter_agent": checks.inter_agent == passed}


def neighbours_clear(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig) -> np.ndarray:
    """The inter-agent check of :func:`plan` alone (with its terminal stop, as
    ``SafetyConfig.stop_check`` says), against ``inputs.neighbours``; ``(n,)`` bool.

    For the runtime's recheck (:meth:`agent.core.AgentCore.recheck`): a plan chosen against
    the neighbours' plans at the step's start, checked again against those that arrived while
    the step ran. Only the neighbours, sigmas and tracking margins of ``inputs`` matter.
    """
    checks = _Checks(trajs, inputs, config)
    idx = np.arange(trajs.n)
    checks.bound_speeds(idx)  # as the dynamic check would, for the sample spacing
    return checks.inter_agent_on(idx)


def neighbour_shortfall(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig) -> np.ndarray:
    """By how much each trajectory, held at rest after its end, keeps the separation that the
    inter-agent check requires from ``inputs.neighbours`` (:func:`agent.collision.separation_shortfall`
    with :func:`required_separation`); ``(n,)`` m, negative where it comes too close, ``+inf``
    with no neighbours. For stops (the brake, :mod:`agent.evasive_brake`), whose own end is
    their terminal stop."""
    s = config.safety
    return separation_shortfall(trajs, _Checks(trajs, inputs, config).neighbours(), s.d_safe_m, s.collision_spacing_m)


def _first_passing(checks: _Checks, order: np.ndarray, first_chunk: int,
                   extra: np.ndarray | None = None) -> tuple[int, int, int, np.ndarray]:
    """Algorithm 1, lazily: ``(index or -1, candidates evaluated, rounds, extra passed)``.

    ``extra``: indices outside ``order`` (the incumbent) checked along with the first chunk, so
    that every check runs once on them and the chunk together; their verdicts come back as a bool
    array and never take part in the choice.
    """
    pending = np.zeros(0, dtype=np.intp) if extra is None else np.asarray(extra, dtype=np.intp)
    extra_ok = np.zeros(pending.size, dtype=bool)
    start, size, rounds = 0, first_chunk, 0
    while start < order.size:
        idx = order[start:start + size]
        rounds += 1
        passed = checks.cascade(np.concatenate([idx, pending]) if pending.size else idx)
        if pending.size:
            passed, extra_ok, pending = passed[:idx.size], passed[idx.size:], pending[:0]
        if passed.any():
            return int(idx[np.argmax(passed)]), start + idx.size, rounds, extra_ok
        start += idx.size
        size *= 2
    if pending.size:
        extra_ok = checks.cascade(pending)
    return -1, order.size, rounds, extra_ok


def _head(scores: TrajectoryScores, n: int, progress_floor: float) -> TrajectoryScores:
    """The scores of the first ``n`` trajectories, with the progress floor taken over them alone."""
    return TrajectoryScores(scores.r_goal[:n], scores.r_perc[:n], scores.total[:n], scores.pose_times_s[:n],
                            scores.visible[:n], scores.covisible[:n], scores.perception_weight,
                            progress_eligible(scores.r_goal[:n], progress_floor))


def _least_shortfall(checks: _Checks, order: np.ndarray, inputs: PlannerInputs, config: PlannerConfig) -> int:
    """The candidate to fly instead of a brake when none passed, or -1; ``order`` ranks the
    ``n`` candidates (the first ``n`` of the checks' pool).

    Only candidates that passed every check but the inter-agent one qualify (after a failed
    step the cascade has run on all of them). The one with the largest
    :meth:`_Checks.shortfall_on` wins if that beats the brake from the start state (the
    runtime's fallback, :func:`agent.brake.brake_trajectory`, held at rest after its end) by
    ``least_shortfall_gain_m``; ties go to the better-ranked candidate.
    """
    n = order.size
    if not checks.neighbours():
        return -1
    only_agents = np.flatnonzero((checks.dynamic[:n] == int(InputFeasibility.FEASIBLE))
                                 & (checks.position[:n] == int(CheckOutcome.PASS))
                                 & (checks.static[:n] == int(CheckOutcome.PASS))
                                 & (checks.inter_agent[:n] == int(CheckOutcome.FAIL)))
    if not only_agents.size:
        return -1
    s = config.safety
    brake = brake_trajectory(inputs.p0_W, inputs.v0_W, inputs.a0_W, config.limits)
    brake_short = float(separation_shortfall(brake, checks.neighbours(), s.d_safe_m, s.collision_spacing_m)[0])
    short = checks.shortfall_on(only_agents)
    rank = np.empty(n, dtype=np.intp)
    rank[order] = np.arange(n)
    best = int(np.lexsort((rank[only_agents], -short))[0])
    return int(only_agents[best]) if short[best] >= brake_short + s.least_shortfall_gain_m else -1


def plan(inputs: PlannerInputs, config: PlannerConfig, rng: np.random.Generator,
         incumbent: Incumbent | None = None) -> PlanResult:
    """One planning step (Algorithm 1); see the module docstring.

    ``incumbent``: the rest of the current trajectory; the result's ``incumbent_total`` is its
    objective if it passes every check (else None). It never affects the choice among the
    candidates, which depend on ``rng`` alone (and the inputs).
    """
    cands = sample_candidates(inputs.p0_W, inputs.v0_W, inputs.a0_W, inputs.T_W_B, config.camera, config.sampling, rng,
                              limits=config.limits, up_W=-GRAVITY_W / np.linalg.norm(GRAVITY_W))
    stops = goal_candidates(inputs.p0_W, inputs.v0_W, inputs.a0_W, inputs.goal_W, config.sampling, config.limits)
    if stops is not None:
        cands = MinJerkTrajectory.concatenate([cands, stops])
    n = cands.n
    # With no weight on perception (the agnostic planner, or at the goal) the information of the
    # candidates cannot change the choice: only the chosen one's is computed, for the records.
    perceive = _perception_counts(inputs, config)
    # The incumbent joins the batch when it shares the candidates' yaw policy (its own held yaw
    # goes in per trajectory); otherwise it is scored and checked on its own.
    batched = incumbent is not None and incumbent.yaw_policy is config.yaw_policy
    if batched:
        pool = MinJerkTrajectory.concatenate([cands, incumbent.trajectory])
        yaw = np.append(np.full(n, float(inputs.yaw0_rad)), float(incumbent.yaw_rad))
        extra = np.array([n], dtype=np.intp)
    else:
        pool, yaw, extra = cands, None, None
    # Candidates within the progress floor rank before all others whatever their rewards, so the
    # others' perception matters only if none of the first passes the checks (lazy_below_floor).
    tiered = perceive and config.checks is CheckStrategy.LAZY and config.perception.lazy_below_floor
    pooled = score_trajectories(pool, inputs, config, yaw_rad=yaw, perception=perceive and not tiered)
    if tiered:
        first = np.append(progress_eligible(pooled.r_goal[:n], config.progress_floor), np.ones(pool.n - n, bool))
        pooled = _perceive(replace(pooled, total=np.full(pool.n, np.nan)), np.flatnonzero(first), pool, inputs,
                           config, yaw)
    scores = _head(pooled, n, config.progress_floor)
    order = scores.ranking()
    checks = _Checks(pool, inputs, config, _may_remember(config.safety.memory_scope, pool.n, n - (
        0 if stops is None else stops.n)))
    if config.checks is CheckStrategy.ALL:
        passed = checks.everything()
        ranked = order[passed[order]]
        index, n_evaluated, rounds = (int(ranked[0]) if ranked.size else -1), n, 1
        extra_ok = passed[n:]
    elif tiered:
        n_first = int(scores.eligible.sum())
        index, n_evaluated, rounds, extra_ok = _first_passing(checks, order[:n_first], config.first_check_chunk,
                                                              extra)
        if index < 0 and n_first < n:
            pooled = _perceive(pooled, np.flatnonzero(~scores.eligible), pool, inputs, config, yaw)
            scores = _head(pooled, n, config.progress_floor)
            order = scores.ranking()  # the first tier's order is unchanged
            index, more, more_rounds, _ = _first_passing(checks, order[n_first:], config.first_check_chunk)
            n_evaluated, rounds = n_evaluated + more, rounds + more_rounds
    else:
        index, n_evaluated, rounds, extra_ok = _first_passing(checks, order, config.first_check_chunk, extra)
    incumbent_total = None
    if batched:
        incumbent_total = float(pooled.total[n]) if bool(extra_ok[0]) else None
    elif incumbent is not None:
        incumbent_total = _score_if_clear(incumbent, inputs, config)
    status = PlanStatus.OK
    if index < 0 and incumbent_total is None and config.safety.least_shortfall:
        index = _least_shortfall(checks, order, inputs, config)
        if index >= 0:
            status = PlanStatus.LEAST_SHORTFALL
    if index >= 0:
        if not perceive:
            scores = _perceive(scores, np.array([index]), cands, inputs, config, totals=False)
    else:
        status = PlanStatus.NO_DEPTH_IMAGE if inputs.depth is None else PlanStatus.NO_FEASIBLE_CANDIDATE
    dynamic, position, static, inter = (a[:n] for a in (checks.dynamic, checks.position, checks.static,
                                                        checks.inter_agent))
    evaluated = dynamic != NOT_EVALUATED_DYNAMIC
    feasible = dynamic == int(InputFeasibility.FEASIBLE)
    pos_ok = feasible & (position == int(CheckOutcome.PASS))
    static_ok = pos_ok & (static == int(CheckOutcome.PASS))
    counters = {
        "candidates": n,
        "evaluated": int(n_evaluated),
        "check_rounds": int(rounds),
        "input_feasible": int(np.sum(feasible)),
        "position_feasible": int(np.sum(pos_ok)),
        "static_free": int(np.sum(static_ok)),
        "agents_clear": int(np.sum(static_ok & (inter == int(CheckOutcome.PASS)))),
        "speed_limited": int(np.sum(evaluated & (dynamic == int(InputFeasibility.INFEASIBLE_SPEED)))),
    }
    return PlanResult(status, cands, scores, order, dynamic, position, static, inter,
                      index, config.yaw_policy, float(inputs.yaw0_rad), counters, config.checks, incumbent_total)


def _may_remember(scope: MemoryScope, n_pool: int, n_sampled: int) -> np.ndarray:
    """``(n_pool,)``: which of the pool may use earlier views. The pool is the ``n_sampled``
    frustum candidates, then the stops at the goal, then (if batched) the incumbent."""
    if scope is MemoryScope.ALL:
        return np.ones(n_pool, dtype=bool)
    mask = np.zeros(n_pool, dtype=bool)
    if scope is MemoryScope.GOAL_STOPS:
        mask[n_sampled:] = True
    return mask


def _score_if_clear(incumbent: Incumbent, inputs: PlannerInputs, config: PlannerConfig) -> float | None:
    """The incumbent's objective if it passes every check, else None (scored on its own)."""
    verdict = check_trajectories(incumbent.trajectory, inputs, config)
    if verdict["dynamic"][0] != int(InputFeasibility.FEASIBLE) or not all(
            bool(verdict[k][0]) for k in ("position", "static", "inter_agent")):
        return None
    scores = score_trajectories(incumbent.trajectory, inputs, config, incumbent.yaw_policy, incumbent.yaw_rad,
                                perception=_perception_counts(inputs, config))
    return float(scores.total[0])
