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

Layout: the inputs and outputs are in :mod:`agent.planner_types`, the objective in
:mod:`agent.planner_scoring`, the checks in :mod:`agent.planner_checks`; this module runs the step
(Algorithm 1's lazy search, the least-shortfall fallback) and re-exports the public names.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agent.brake import brake_trajectory
from agent.candidates import goal_candidates, sample_candidates
from agent.collision import separation_shortfall
from agent.feasibility import GRAVITY_W, InputFeasibility
from agent.planner_checks import (
    _Checks,
    check_trajectories,
    neighbour_shortfall,
    neighbours_clear,
    required_separation,
)
from agent.planner_config import CheckStrategy, MemoryScope, PlannerConfig
from agent.planner_scoring import (
    _perceive,
    _perception_counts,
    perception_weight,
    progress_eligible,
    score_trajectories,
)
from agent.planner_types import (
    NOT_EVALUATED_DYNAMIC,
    CheckOutcome,
    Incumbent,
    Neighbour,
    PlannerInputs,
    PlanResult,
    PlanStatus,
    TrajectoryScores,
)
from agent.primitives import MinJerkTrajectory

__all__ = [
    "NOT_EVALUATED_DYNAMIC",
    "CheckOutcome",
    "Incumbent",
    "Neighbour",
    "PlanResult",
    "PlanStatus",
    "PlannerInputs",
    "TrajectoryScores",
    "check_trajectories",
    "neighbour_shortfall",
    "neighbours_clear",
    "perception_weight",
    "plan",
    "progress_eligible",
    "required_separation",
    "score_trajectories",
]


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
