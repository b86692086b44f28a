"""What :class:`agent.core.AgentCore` flies when it cannot fly a plan: brakes, holds, turns in
place to look elsewhere, facing the goal when the best candidates recede from it, and the hover
at the goal before landing.

Every recovery starts from the current reference (continuous setpoints), or from the measured
state when the estimate is far from it (:meth:`Recovery._recovery_state`).
"""

from __future__ import annotations

import numpy as np

from agent.active_plan import ActivePlan, PlanKind, hold_plan
from agent.brake import brake_trajectory
from agent.core_types import Decision, PlanProposal
from agent.evasive_brake import evasive_brake
from agent.feasibility import position_feasible
from agent.geometry import wrap_angle, yaw_of
from agent.hover_view import best_hover_yaw
from agent.landmark_memory import add_new_places
from agent.planner import PlannerInputs, PlanResult
from agent.primitives import MinJerkTrajectory
from protocol.messages import AgentMode, HealthFlags, YawPolicy

# A goal this far inside the image's upper or lower edge counts as in view: the stops at it must
# project into the image with some room (6 degrees: 0.1 m at 1 m).
VERTICAL_VIEW_MARGIN_RAD = 0.1


def _elevation(offset_W: np.ndarray) -> float:
    """Elevation (rad, up positive) of a point at ``offset_W`` (W, m) above the horizontal plane."""
    return float(np.arctan2(offset_W[2], np.hypot(offset_W[0], offset_W[1])))


class Recovery:
    """Mixin of :class:`agent.core.AgentCore` (its state; see there): braking, holding, turning."""

    def _brake_or_hold(self, now_ns: int, record: dict, *, reason: str, result: PlanResult | None = None,
                       inputs: PlannerInputs | None = None):
        """No valid trajectory. Moving: brake to rest along the current motion (out of a
        neighbour's way, with the step's ``inputs``: :mod:`agent.evasive_brake`). At rest: turn
        in place (``recovery_turn_rad`` towards the goal's side) so the camera and the depth image
        see somewhere else: candidates are sampled in, and checked against, the current view."""
        b = self.config.behaviour
        self._set_health(HealthFlags.NO_FEASIBLE_PLAN, True)
        self.counters[f"no_plan_{reason}"] += 1
        record.update(reason=reason)
        est = self.estimate(now_ns)
        stopping, (p, yaw) = self._come_to_rest(now_ns, est, record, result, "brakes",
                                                measured_ok=reason != "vio_stale", inputs=inputs)
        if stopping is not None:
            return stopping
        if reason == "vio_stale" or self._suspended is not None or b.recovery_turn_rad == 0.0:
            record["decision"] = Decision.KEEP.value  # hold where we are
            return PlanProposal(now_ns, Decision.KEEP, None, record, result)
        measured_yaw = float(yaw_of(est[2][:3, :3]))
        if abs(float(wrap_angle(measured_yaw - yaw))) > 0.2:  # still turning to the last target
            record["decision"] = Decision.KEEP.value
            return PlanProposal(now_ns, Decision.KEEP, None, record, result)
        if self._turn_sign == 0.0:  # a new recovery: start towards the goal's side, then keep that way round
            to_goal = float(np.arctan2(*(self.goal_W[1::-1] - p[1::-1])))
            self._turn_sign = 1.0 if wrap_angle(to_goal - yaw) >= 0.0 else -1.0
        new = hold_plan(p, float(wrap_angle(yaw + self._turn_sign * b.recovery_turn_rad)), now_ns,
                        self._next_seq("plan"), b.hover_plan_duration_s)
        record["decision"] = Decision.TURN.value
        self.counters["recovery_turns"] += 1
        return PlanProposal(now_ns, Decision.TURN, new, record, result)

    def _should_face_goal(self, p_est: np.ndarray, T_W_B: np.ndarray, now_ns: int,
                          plan: MinJerkTrajectory | None = None) -> bool:
        """Not facing the goal, while the best candidate recedes from it: near the goal, or after
        retreating for ``max_retreat_s``. Candidates end in the camera's view, and a stop at a
        goal out of view fails the depth check, so an agent that passes its goal (or arrives
        beside it) would otherwise circle it with candidates that recede from it; farther out, an
        agent whose recovery turn left the goal behind (a blocked corner) would otherwise fly the
        least receding candidates all the way back. ``plan``: the receding best candidate (one
        trajectory), whose end decides near a goal outside the vertical field of view."""
        b = self.config.behaviour
        offset = self.goal_W - p_est
        near = bool(b.goal_approach_radius_m) and float(np.linalg.norm(offset)) <= b.goal_approach_radius_m
        since = self._retreat_since_ns
        long_retreat = bool(b.max_retreat_s) and since is not None and now_ns - since >= b.max_retreat_s * 1e9
        if not (near or long_retreat):
            return False
        if float(np.hypot(offset[0], offset[1])) <= b.goal_tolerance_m:
            return False  # straight above or below: facing it means nothing
        if not self._goal_in_vertical_view(offset) and (
                plan is None or abs(_elevation(self.goal_W - plan.final_state()[0][0])) < abs(_elevation(offset))):
            # Too steep below or above: no yaw brings it into view, so facing it cannot help,
            # while a receding plan that backs off can (then the goal comes into view, and the
            # stops at it can be checked). Table III, hallway, agnostic, seed 74: an agent 0.6 m
            # above and 0.4 m beside its goal turned to face it, found nothing feasible, turned
            # away, and had its receding plans replaced by the turn back, for 40 s. Only a plan
            # whose end sees the goal less steeply, though: one that climbs away from a goal
            # below brings it no nearer to the view.
            return False
        to_goal = float(np.arctan2(offset[1], offset[0]))
        return abs(float(wrap_angle(to_goal - yaw_of(T_W_B[:3, :3])))) > b.facing_tolerance_rad

    def _goal_in_vertical_view(self, offset_W: np.ndarray) -> bool:
        """Whether a goal at ``offset_W`` (goal minus position, W, m) lies within the camera's
        vertical field of view, less ``VERTICAL_VIEW_MARGIN_RAD``, at some yaw: its elevation
        against the camera's pitch and the image's upper and lower half-angles."""
        cam = self.config.planner.camera
        elevation = _elevation(offset_W)
        up = float(np.arctan2(cam.cy_px, cam.fy_px)) - cam.pitch_down_rad
        down = float(np.arctan2(cam.height_px - cam.cy_px, cam.fy_px)) + cam.pitch_down_rad
        return -down + VERTICAL_VIEW_MARGIN_RAD <= elevation <= up - VERTICAL_VIEW_MARGIN_RAD

    def _come_to_rest(self, now_ns: int, est, record: dict, result: PlanResult | None, counter: str,
                      measured_ok: bool = True, inputs: PlannerInputs | None = None):
        """The first part of every recovery: keep braking, or start a brake if moving (or still on a
        planned trajectory). Returns ``(proposal or None once at rest, (p_W, yaw_rad))`` of where the
        recovery starts (:meth:`_recovery_state`; while a brake runs on, its reference, since no
        recovery starts then); ``counter`` counts new brakes; ``inputs``: as for :meth:`_brake_plan`."""
        active = self.active
        if active is not None and active.kind is PlanKind.BRAKE and now_ns < active.end_ns:
            record["decision"] = Decision.KEEP.value  # still braking
            p, _, _, yaw = active.reference(now_ns)
            return PlanProposal(now_ns, Decision.KEEP, None, record, result), (p, yaw)
        p, v, a, yaw = self._recovery_state(now_ns, est, measured_ok)
        if active is None or active.kind is PlanKind.PLANNED or float(np.linalg.norm(v)) > 0.05:
            new = self._brake_plan(now_ns, p, v, a, yaw, inputs, record)
            record["decision"] = Decision.BRAKE.value
            self.counters[counter] += 1
            return PlanProposal(now_ns, Decision.BRAKE, new, record, result, inputs), (p, yaw)
        return None, (p, yaw)

    def _recovery_state(self, now_ns: int, est, measured_ok: bool = True):
        """Where a recovery (brake, hold, turn) starts: ``(p_W, v_W, a_W, yaw_rad)``.

        The current reference, so the setpoints stay continuous; but the measured position and
        velocity (at the reference's yaw, so a turn in progress keeps its target) when the
        estimate is farther than ``tracking_error_threshold_m`` from it, as for a replan. A hold
        at a reference the vehicle is far from is an unchecked flight back to it: in Table III
        (hallway, agnostic, seed 74) a VIO failure left the estimate 0.95 m off its hold point,
        and once the alignment had corrected the estimate the vehicle flew that metre straight
        at its landing neighbour, to 0.50 m. Not while the vehicle is suspended: then the hold
        must stay where the reference was, to climb back to after :meth:`resume`; nor when the
        VIO is stale (``measured_ok`` False): then the estimate is no measurement; nor where
        planning could not go on from the brake's end (:meth:`_may_rest_from`).
        """
        active = self.active
        if active is None:
            return est[0], est[1], np.zeros(3), float(yaw_of(est[2][:3, :3]))
        p, v, a, yaw = active.reference(now_ns)
        far = est is not None and float(np.linalg.norm(est[0] - p)) > self.config.behaviour.tracking_error_threshold_m
        if far and measured_ok and self._suspended is None and self._may_rest_from(est[0], est[1]):
            return est[0], est[1], np.zeros(3), yaw
        return p, v, a, yaw

    def _may_rest_from(self, p_W: np.ndarray, v_W: np.ndarray) -> bool:
        """Whether a brake from the measured ``(p_W, v_W)`` comes to rest where planning can go
        on: keeping the half-spaces (floor, ceiling, fence) with the vehicle radius plus the depth
        margin, the clearance the depth check keeps from every seen surface (a floor is one).

        A vehicle that a link loss's fail-safe let sink before the loss was noticed
        (tests/test_faults_e2e.py) must climb back to its reference, not rest down there: one
        caught at 0.46 m, sinking, braked to rest at 0.39 m; there the floor lay inside that
        0.4 m clearance, every candidate failed the static check, and it turned in place for
        75 s. With the vehicle radius alone (the test here before) it had held on the floor."""
        s = self.config.planner.safety
        rest = brake_trajectory(p_W, v_W, np.zeros(3), self.config.planner.limits)
        return bool(position_feasible(rest, s.half_spaces, s.vehicle_radius_m + s.depth_margin_m)[0])

    def _brake_plan(self, now_ns: int, p, v, a, yaw: float, inputs: PlannerInputs | None = None,
                    record: dict | None = None) -> ActivePlan:
        """The brake from ``(p, v, a)`` (W) at ``now_ns``. With the step's ``inputs`` (neighbours
        timed from ``now_ns``, depth): the evasive brake (:mod:`agent.evasive_brake`), whose
        vertical offset (``brake_climb_m``) and clearance (``brake_shortfall_m``, the plain
        brake's) go into ``record``."""
        if inputs is None or not inputs.neighbours:
            traj = brake_trajectory(p, v, a, self.config.planner.limits)
        else:
            choice = evasive_brake(p, v, a, inputs, self.config.planner)
            traj = choice.trajectory
            if record is not None:
                record.update(brake_climb_m=choice.climb_m, brake_shortfall_m=choice.brake_shortfall_m)
        return ActivePlan(traj, now_ns, YawPolicy.HOLD, yaw, self._next_seq("plan"), PlanKind.BRAKE)

    def _face_goal(self, now_ns: int, est, record: dict, result: PlanResult) -> PlanProposal:
        """Brake to rest, then turn in place towards the goal (see :meth:`_should_face_goal`)."""
        record.update(reason="facing_goal")
        stopping, (p, yaw) = self._come_to_rest(now_ns, est, record, result, "approach_brakes")
        if stopping is not None:
            return stopping
        to_goal = float(np.arctan2(self.goal_W[1] - p[1], self.goal_W[0] - p[0]))
        if abs(float(wrap_angle(to_goal - yaw))) <= 1e-3:  # already commanded: the vehicle is turning
            record["decision"] = Decision.KEEP.value
            return PlanProposal(now_ns, Decision.KEEP, None, record, result)
        new = hold_plan(p, to_goal, now_ns, self._next_seq("plan"), self.config.behaviour.hover_plan_duration_s)
        record["decision"] = Decision.TURN.value
        self.counters["approach_turns"] += 1
        self._retreat_since_ns = None  # facing the goal again: a later retreat gets its own time
        return PlanProposal(now_ns, Decision.TURN, new, record, result)

    def _hover_proposal(self, now_ns: int, record: dict) -> PlanProposal:
        """At the goal: hold there, and after ``hover_before_land_s`` ask to land."""
        b = self.config.behaviour
        if self.mode is AgentMode.HOVER and now_ns - (self._hover_since_ns or now_ns) >= b.hover_before_land_s * 1e9:
            self.mode = AgentMode.LANDING
        yaw = self.active.reference(now_ns)[3] if self.active is not None else 0.0
        if b.hover_view_yaws and self._hover_view_for != self._hover_since_ns:
            # Once per stay: turn to the view that keeps the VIO fed (the arrival heading may face
            # a blank wall); the hold plan then carries that yaw.
            self._hover_view_for = self._hover_since_ns
            p = self.config.planner
            # The current map, and where the own VIO found features before (behind the vehicle,
            # which the current map has forgotten): agent.landmark_memory.
            known = add_new_places(self._map_W, self.landmarks.points_W(now_ns, self.correction.T_W_V),
                                   self.config.landmarks.voxel_m)
            yaw, record["hover_view"] = best_hover_yaw(self.goal_W, yaw, known, p.camera, p.perception,
                                                       n_yaws=b.hover_view_yaws)
            record["hover_view"]["n_known"] = int(known.shape[0])
        new = hold_plan(self.goal_W, yaw, now_ns, self._next_seq("plan"), b.hover_plan_duration_s)
        record.update(decision=Decision.HOLD.value, mode=self.mode.value)
        return PlanProposal(now_ns, Decision.HOLD, new, record)
