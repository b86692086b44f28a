"""Adopting a planning step's proposal (:class:`agent.core.AgentCore`): the recheck against
neighbour plans that arrived while the step ran, commit, discard, the late commit of an
overrun step that found the current trajectory unsafe, and the plan message as published."""

from __future__ import annotations

from dataclasses import replace

from agent.active_plan import PlanKind
from agent.core_types import Decision, PlanProposal
from agent.planner import PlanStatus, neighbours_clear
from protocol.messages import AgentMode, HealthFlags, TrajectoryPlan

_LAND_SPEED_MPS = 0.7  # PX4's MPC_LAND_SPEED default: the descent announced while landing


class PlanCommit:
    """Mixin of :class:`agent.core.AgentCore` (its state; see there): committing proposals."""

    def _nb_plan_seqs(self, neighbours) -> dict[str, int]:
        """``{agent: seq}`` of the neighbour plans a step checked against (for the records)."""
        return {nb.agent: self._nb_plans[nb.agent][0][0] for nb in neighbours if nb.agent in self._nb_plans}

    def recheck(self, proposal: PlanProposal) -> PlanProposal:
        """The recheck of check-recheck (MADER, Tordesillas and How 2021), before a commit.

        A step checks its candidates against the neighbours' plans it had when it began; a
        neighbour that replanned meanwhile made its new plan against the trajectory this agent
        flies now, not against the one this step is about to publish. Adopting both is how two
        vehicles came head-on into conflict in an 8-agent soak (docs/planner.md). So a new plan
        (``PlanStatus.OK``) is checked once more against the neighbour plans that arrived while
        the step ran (the caller takes them in first); if it is no longer clear of them it is
        dropped and the current trajectory, which those neighbours planned against, continues
        (``decision`` keep, ``recheck`` "fail" in the record, counter ``plan_recheck_failed``);
        when the current trajectory is no longer valid either (the step found no objective for
        its rest), the vehicle brakes or holds as when nothing is feasible (reason
        ``recheck_failed``).
        Nothing new arrived: the proposal stands as it is (``recheck`` absent). A least-shortfall
        plan is not rechecked: it is flown because nothing is clear of the neighbours.
        """
        if (proposal.decision is not Decision.NEW or proposal.inputs is None or proposal.result is None
                or proposal.result.status is not PlanStatus.OK or proposal.plans_taken == self._plans_taken):
            return proposal
        fresh = self._neighbour_inputs(proposal.now_ns, count=False)
        proposal.record["recheck_plans"] = self._nb_plan_seqs(fresh)
        inputs = replace(proposal.inputs, neighbours=fresh)
        planner = self._planner_config(proposal.record.get("n_candidates"))
        if bool(neighbours_clear(proposal.plan.trajectory, inputs, planner)[0]):
            proposal.record["recheck"] = "pass"
            return proposal
        self.counters["plan_recheck_failed"] += 1
        proposal.record["recheck"] = "fail"
        if proposal.record.get("current_total") is None:  # the current trajectory is no longer valid
            return self._brake_or_hold(proposal.now_ns, proposal.record, reason="recheck_failed",
                                       result=proposal.result, inputs=inputs)
        proposal.record["decision"] = Decision.KEEP.value
        return PlanProposal(proposal.now_ns, Decision.KEEP, None, proposal.record, proposal.result)

    def commit(self, proposal: PlanProposal) -> TrajectoryPlan | None:
        """Adopt a proposal; returns the plan to publish (the current one when kept)."""
        if proposal.plan is not None:
            self.active = proposal.plan
            if proposal.decision is Decision.NEW:
                self._set_health(HealthFlags.NO_FEASIBLE_PLAN, False)
                self._turn_sign = 0.0
        self.counters[f"plan_{proposal.decision.value}"] += 1
        if proposal.decision is Decision.BRAKE and proposal.record.get("brake_climb_m"):
            self.counters["evasive_brakes"] += 1  # (agent.evasive_brake)
        self._set_health(HealthFlags.PLAN_OVERRUN, False)
        return self._plan_message(proposal.now_ns)

    def discard(self, proposal: PlanProposal) -> TrajectoryPlan | None:
        """A proposal that came too late: the previous trajectory continues."""
        self.counters["plan_overrun"] += 1
        self._set_health(HealthFlags.PLAN_OVERRUN, True)
        return self._plan_message(proposal.now_ns)

    def _plan_message(self, now_ns: int | None = None) -> TrajectoryPlan | None:
        """The flown plan as published, with the vehicle's recent peak tracking error.

        While landing, the autopilot flies the descent (MAV_CMD_NAV_LAND), not the hold above
        the goal: published instead is the descent from the current estimate straight down to
        the height the vehicle took off from, at PX4's default landing speed (MPC_LAND_SPEED
        0.7 m/s), renewed every step. The hold was also wrong where the landing was not at the
        goal (a stop or the end of the duration): in a bench swarm a vehicle landing 4.6 m from
        its goal published a hold at the goal."""
        if self.active is None:
            return None
        if self.mode is AgentMode.LANDING and self._ground_z is not None and now_ns is not None:
            descent = self._vertical_plan(now_ns, self._ground_z, _LAND_SPEED_MPS)
            if descent is not None:
                self.counters["landing_plans"] += 1
                return descent.to_message(self.id, self._tracking_peak_m)
        return self.active.to_message(self.id, self._tracking_peak_m)

    def commit_late(self, proposal: PlanProposal, now_ns: int) -> TrajectoryPlan | None:
        """A proposal that came after the step's budget, at ``now_ns``.

        Normally it is discarded (:meth:`discard`): its start state is a reference that the
        vehicle has since flown past, and the previous trajectory is still valid. Two proposals
        are adopted anyway, because the step found the previous trajectory *unsafe*, and flying
        on along it for another step (or, under sustained overload, for many) is what brings a
        vehicle into the obstacle it just saw:

        * a **brake**: rebuilt from the current trajectory's reference at ``now_ns``, so the
          stop starts from where the setpoints are now, not from where they were at the step's
          start (and its evasive choice made again against the neighbours' plans as they are
          then);
        * a **new plan** that replaces a planned trajectory whose remaining part failed the
          checks, or that was chosen instead of a brake (``PlanStatus.LEAST_SHORTFALL``):
          adopted as planned (every check holds along it from its start; the vehicle's
          setpoint jumps by the two trajectories' divergence over the overrun, a few
          centimetres).

        And the stationary ones, whose start state does not age: a **turn** in place (proposed
        only at rest, a hold at the reference with a new heading) and a **hold** at the goal.
        Discarding them cost the turn's whole purpose: on a computer where every step overran
        (8 agents on 2 cores, ``covis bench soak``), an agent that found nothing feasible ahead
        proposed 2,084 turns in 590 s, had every one discarded, and never turned away from its
        blocked view. For the same reason a **new plan** is adopted when the current trajectory
        (a brake, a hold or a plan) had ended before the step began: its reference stood still,
        so the new plan's start state is exact. Discarding those froze an overloaded agent where
        its last brake ended: in a 90 s 8-agent soak one hovered 0.9 m from its waypoint for the
        last 60 s (94 new plans discarded) and reached no waypoint.

        Returns the plan to publish, as :meth:`commit`. ``proposal.record`` gets ``late_commit``.
        """
        active = self.active
        current_invalid = (active is not None and active.kind is PlanKind.PLANNED and proposal.result is not None
                           and proposal.result.incumbent_total is None)
        # The current trajectory (a brake, a hold, a plan) had ended when the step began: its
        # reference stood still, so the new plan's start state has not aged either.
        at_rest = active is not None and active.end_ns <= proposal.now_ns
        # Chosen over the brake (a brake's own stand-in), because braking would close in more.
        least_short = proposal.result is not None and proposal.result.status is PlanStatus.LEAST_SHORTFALL
        if proposal.decision is Decision.BRAKE and proposal.plan is not None:
            est = self.estimate(now_ns)
            p, v, a, yaw = (self._recovery_state(now_ns, est, proposal.record.get("reason") != "vio_stale")
                            if active is not None and est is not None else proposal.plan.reference(now_ns))
            # Out of the neighbours' way as they are now (their plans timed from the commit).
            inputs = (None if proposal.inputs is None
                      else replace(proposal.inputs, neighbours=self._neighbour_inputs(now_ns, count=False)))
            late = PlanProposal(now_ns, Decision.BRAKE, self._brake_plan(now_ns, p, v, a, yaw, inputs, proposal.record),
                                proposal.record, proposal.result)
        elif proposal.decision is Decision.NEW and (current_invalid or at_rest or least_short):
            late = proposal
        elif proposal.decision in (Decision.TURN, Decision.HOLD) and proposal.plan is not None:
            late = proposal
        else:
            return self.discard(proposal)
        proposal.record["late_commit"] = True
        self.counters["plan_late_commit"] += 1
        msg = self.commit(late)
        self._set_health(HealthFlags.PLAN_OVERRUN, True)  # commit clears it; this step did overrun
        return msg
