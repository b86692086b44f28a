"""The checks of Algorithm 1 (:class:`_Checks`): dynamic feasibility, half-spaces, the depth
check with the room to stop after the end, and the inter-agent separation, run on demand over a
candidate set and remembered; and the same checks for arbitrary trajectories
(:func:`check_trajectories`, :func:`neighbours_clear`, :func:`neighbour_shortfall`)."""

from __future__ import annotations

import numpy as np

from agent.brake import terminal_stops
from agent.collision import inter_agent_clear, peak_speed, separation_shortfall, static_free
from agent.feasibility import GRAVITY_W, InputFeasibility, dynamic_feasibility, peak_speeds, position_feasible
from agent.planner_config import MemoryScope, PlannerConfig
from agent.planner_types import NOT_EVALUATED_DYNAMIC, CheckOutcome, Neighbour, PlannerInputs
from agent.primitives import MinJerkTrajectory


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
