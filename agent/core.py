"""One agent's decision logic: what it does with its inputs on each of its clocks.

:class:`AgentCore` holds everything an agent knows (its VIO, depth image, persistent
correction, neighbours, the trajectory it flies, its mode) and exposes one method per loop:
:meth:`communicate` (10 Hz: align, share the map), :meth:`propose_plan` / :meth:`commit`
(every 0.1 s: plan), :meth:`setpoint` (50 Hz: what the vehicle should track) and
:meth:`status` (1 Hz). It does no I/O and reads no clock: time comes in as ``now_ns``. The
process runtime (:mod:`agent.runtime`) drives it from Zenoh and MAVLink on wall-clock time; the
batch evaluator drives the very same object in lockstep with the simulated world.

Replanning (issue 7's three user requests):

* **Never wait for neighbours**: planning needs only the agent's own VIO and depth image;
  neighbours' maps and plans are used when present.
* **Start state**: a replan starts from the current trajectory's reference state at the
  replan time (smooth setpoints), unless the measured (corrected) position is farther than
  ``tracking_error_threshold_m`` from that reference; then from the measured state.
* **Hysteresis**: the planner's best candidate replaces the current trajectory only if its
  objective exceeds that of the current trajectory's remaining part, scored by the same
  objective on the same inputs, by ``switch_margin``, and the remaining part still passes
  every check (a new depth image or a neighbour's new plan can invalidate it). Two nearly
  equal choices therefore cannot alternate.

If no candidate is feasible the agent keeps its current trajectory when that is still valid,
else brakes to hover (and says so in its status and records); once at rest with still nothing
feasible in view it turns in place towards the goal's side, since candidates can only be
sampled in, and checked against, what the camera and depth image currently see. Brakes, holds
and turns start from the current reference, or from the measured state when the estimate is
farther than ``tracking_error_threshold_m`` from it (:meth:`AgentCore._recovery_state`).

Missions. ``goal_W`` is one goal, or several waypoints ``(k, 3)`` visited in order; with
``cycle_goals`` the list repeats for ever (a patrol, ended by the runtime's duration). Reaching a
waypoint that is not the last switches the goal without stopping; the last one is hovered at,
then landed on.

Losing and regaining the vehicle. The runtime tells the core when the vehicle stops following
its setpoints (:meth:`suspend`: MAVLink link lost, a fail-safe or a pilot took it) and when it
does again (:meth:`resume`). While suspended the core plans nothing: it brakes to a hold where
its reference was, so the stream carries a safe, motionless setpoint. After :meth:`resume` it
keeps that hold until the vehicle is back within ``tracking_error_threshold_m`` of it (or
``resume_settle_timeout_s`` passed), then plans again: a vehicle that a fail-safe let sink
climbs straight back to where it was instead of being handed a plan from the floor. A vehicle
that came down before the mission ended is taken up again with :meth:`relaunch` (the runtime
decides when that is allowed).

Layout: the class is one object (one state, one lock), written in parts by concern: the vehicle's
phases (:mod:`agent.core_phases`), the communication step (:mod:`agent.core_comm`), what is flown
when no plan can be (:mod:`agent.core_recovery`), committing a step's proposal
(:mod:`agent.core_commit`); the inputs, the planning step itself, the setpoints and the status
are here. The steps' return types are in :mod:`agent.core_types`.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import replace
from typing import Any

import numpy as np

from agent.active_plan import ActivePlan, PlanKind, to_vehicle_frame
from agent.agent_config import AgentConfig, VehicleFrame
from agent.alignment_types import AlignmentResult
from agent.collision import DepthView, peak_speed
from agent.core_comm import CommunicationStep
from agent.core_commit import PlanCommit
from agent.core_phases import VehiclePhases
from agent.core_recovery import Recovery
from agent.core_types import Decision, OwnInputs, PlanProposal
from agent.geometry import invert_transform, yaw_of
from agent.landmark_memory import LandmarkMemory
from agent.mavlink_frames import TrackingSetpoint
from agent.neighbours import NeighbourTable
from agent.obstacle_memory import ObstacleMemory
from agent.persistent_correction import PersistentCorrection
from agent.planner import Incumbent, Neighbour, PlannerInputs, PlanStatus, plan
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory
from agent.tracking_peak import TrackingPeak
from agent.view_memory import ViewMemory
from protocol.messages import (
    AgentMode,
    AgentStatus,
    DepthImage,
    FeatureMap,
    HealthFlags,
    TrajectoryPlan,
    VioEstimate,
    VioHealth,
)

_VIO_HISTORY = 64  # VIO poses kept to pair depth images with the pose they were taken at


def position_sigma_m(pose_cov) -> float:
    """The RMS standard deviation (m) of the position part of a 6x6 pose covariance ``[rho, phi]``.

    Non-finite or negative diagonals (a broken covariance) count as zero: the check then falls
    back to ``d_safe_m`` rather than freezing.
    """
    d = np.diag(np.asarray(pose_cov, dtype=float))[:3]
    v = float(np.mean(d)) if np.all(np.isfinite(d)) else 0.0
    return float(np.sqrt(v)) if v > 0.0 else 0.0


class AgentCore(VehiclePhases, CommunicationStep, Recovery, PlanCommit):
    """See the module docstring. ``T_W_V0``: the VIO frame's initial placement in W."""

    def __init__(self, agent_id: str, goal_W, config: AgentConfig | None = None, *,
                 rng: np.random.Generator, T_W_V0: np.ndarray | None = None,
                 T_W_L: np.ndarray | None = None, cycle_goals: bool = False):
        self.id = agent_id
        self.goals_W = np.array(goal_W, dtype=float).reshape(-1, 3)  # waypoints (k, 3), in order
        if not (len(self.goals_W) and np.all(np.isfinite(self.goals_W))):
            raise ValueError("goal_W: need at least one finite goal")
        self.goal_index = 0
        self.goal_W = self.goals_W[0].copy()
        self.cycle_goals = bool(cycle_goals)
        self.config = config or AgentConfig()
        self.rng = rng
        self.correction = PersistentCorrection(self.config.correction, T_W_V0)
        self._T_W_L_fixed = np.eye(4) if T_W_L is None else np.array(T_W_L, dtype=float)
        self.neighbours = NeighbourTable(agent_id, self.config.behaviour.neighbour_timeout_s,
                                         self.config.behaviour.max_clock_skew_s, self.config.behaviour.departed_hold_s)
        self.obstacles = ObstacleMemory(self.config.obstacles)
        self.views = ViewMemory(self.config.views)
        self.landmarks = LandmarkMemory(self.config.landmarks)
        self._planner_by_count: dict[int, PlannerConfig] = {}
        # Per neighbour: its latest plan's (seq, start) key, trajectory and peak speed, which stay
        # the same over the planning steps that use that plan (only the time shift changes).
        self._nb_plans: dict[str, tuple[tuple[int, int], MinJerkTrajectory, float]] = {}
        self._plans_taken = 0  # neighbour plans accepted so far (the recheck's "anything new?")
        self.mode = AgentMode.INIT
        self.active: ActivePlan | None = None
        self._own = OwnInputs()
        # The setpoint stream (another thread in the runtime) reads the plan and the correction
        # together: a correction and the plan carried with it must never be seen half-applied.
        self._frame_lock = threading.Lock()
        self._map_W = np.zeros((0, 3))
        self._last_alignment: AlignmentResult | None = None
        self._seq = collections.Counter()
        self._hover_since_ns: int | None = None
        self._hover_view_for: int | None = -1  # the hover stay whose view was chosen
        self._turn_sign = 0.0  # direction of an ongoing recovery turn (0: none)
        self._retreat_since_ns: int | None = None  # since when the chosen candidates recede from the goal
        self.health = HealthFlags.NONE
        self.counters: collections.Counter[str] = collections.Counter()
        self._suspended: str | None = None  # why the vehicle is not following our setpoints
        self._settle_since_ns: int | None = None  # resumed: holding until the vehicle is back
        self.tracking = TrackingPeak(self.config.behaviour.tracking_window_s)  # shared in every plan
        self._tracking_peak_m = 0.0  # its value at the latest planning step
        self._takeoff_top_z: float | None = None  # the take-off's height in W (takeoff_plan)
        self._ground_z: float | None = None  # the height in W it took off from (the landing's end)
        self._takeoff_speed_mps = 1.0

    # --- inputs ----------------------------------------------------------------------------

    def on_vio(self, msg: VioEstimate, now_ns: int) -> bool:
        own = self._own
        if msg.agent != self.id:
            self.counters["vio_foreign"] += 1
            return False
        if own.vio is not None and (msg.stamp_ns, msg.seq) <= (own.vio.stamp_ns, own.vio.seq):
            self.counters["vio_out_of_order"] += 1
            return False
        own.vio, own.vio_rx_ns = msg, now_ns
        own.poses[msg.stamp_ns] = msg.T_V_B
        while len(own.poses) > _VIO_HISTORY:
            own.poses.popitem(last=False)
        if msg.health is not VioHealth.FAILED:  # a failed VIO's pose would misplace its features
            self.landmarks.add(msg.points_B, msg.T_V_B, msg.stamp_ns)
        return True

    def on_depth(self, msg: DepthImage, now_ns: int) -> bool:
        own = self._own
        if msg.agent != self.id:
            self.counters["depth_foreign"] += 1
            return False
        if own.depth is not None and (msg.stamp_ns, msg.seq) <= (own.depth.stamp_ns, own.depth.seq):
            self.counters["depth_out_of_order"] += 1
            return False
        own.depth, own.depth_rx_ns = msg, now_ns
        T_V_B = self._pose_at(msg.stamp_ns)
        if T_V_B is not None:
            self.obstacles.add(msg, T_V_B)
            if own.vio.health is VioHealth.FAILED:
                # A failed VIO drifts fast (decimetres a second): earlier views would no longer lie
                # where they were seen, and could free space that is not free.
                self.views.clear()
            else:
                self.views.add(msg, T_V_B)
        return True

    def _pose_at(self, stamp_ns: int) -> np.ndarray | None:
        """The VIO pose ``T_V_B`` at ``stamp_ns``, or the nearest one kept (None before any)."""
        poses = self._own.poses
        T_V_B = poses.get(stamp_ns)
        if T_V_B is None and poses:
            stamps = np.fromiter(poses.keys(), dtype=np.int64)
            T_V_B = poses[int(stamps[np.argmin(np.abs(stamps - stamp_ns))])]
            self.counters["depth_pose_nearest"] += 1
        return T_V_B

    def on_feature_map(self, msg: FeatureMap, now_ns: int) -> bool:
        vio = self._own.vio  # maps are stamped on the sensors' clock: judge their age on ours
        return self.neighbours.ingest_map(msg, now_ns, None if vio is None else vio.stamp_ns)

    def on_trajectory(self, msg: TrajectoryPlan, now_ns: int) -> bool:
        taken = self.neighbours.ingest_plan(msg, now_ns)
        self._plans_taken += int(taken)
        return taken

    def on_presence(self, agent: str, present: bool, now_ns: int | None = None) -> None:
        """Liveliness of ``agent`` changed (``now_ns``: when; a departed vehicle is avoided where
        its last plan had it then, see agent.neighbours)."""
        if present:
            self.neighbours.joined(agent)
        else:
            self.neighbours.left(agent, now_ns)

    # --- state ----------------------------------------------------------------------------

    def estimate(self, now_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """``(p_W, v_W, T_W_B, cov_W)`` from the latest VIO through the correction, the position
        extrapolated to ``now_ns`` with the estimated velocity."""
        vio = self._own.vio
        if vio is None:
            return None
        T_W_B, cov = self.correction.pose_in_world(vio.T_V_B, vio.pose_cov, vio.stamp_ns)
        v_W = self.correction.T_W_V[:3, :3] @ vio.v_V
        age_s = min(max((now_ns - vio.stamp_ns) * 1e-9, 0.0), self.config.behaviour.vio_timeout_s)
        return T_W_B[:3, 3] + v_W * age_s, v_W, T_W_B, cov

    def __getstate__(self) -> dict:  # copies (the evaluators' probes) get a lock of their own
        state = self.__dict__.copy()
        del state["_frame_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._frame_lock = threading.Lock()

    def T_L_W(self) -> np.ndarray:
        """Vehicle frame from W (see :class:`agent.agent_config.VehicleFrame`)."""
        if self.config.vehicle_frame is VehicleFrame.VIO:
            return invert_transform(self.correction.T_W_V)
        return invert_transform(self._T_W_L_fixed)

    def _next_seq(self, kind: str) -> int:
        s = self._seq[kind]
        self._seq[kind] += 1
        return s

    def _fresh(self, now_ns: int) -> tuple[bool, bool]:
        b = self.config.behaviour
        own = self._own
        vio_ok = own.vio is not None and now_ns - own.vio_rx_ns <= b.vio_timeout_s * 1e9
        depth_ok = own.depth is not None and now_ns - own.depth_rx_ns <= b.depth_timeout_s * 1e9
        return vio_ok, depth_ok

    # --- planning step --------------------------------------------------------------------

    def _neighbour_inputs(self, now_ns: int, *, count: bool = True) -> tuple[Neighbour, ...]:
        """The neighbours a step plans against (``count`` false: the recheck's second look, whose
        stale and unusable plans the step has counted already)."""
        maps = {m.agent: m for m in self.neighbours.live_maps(now_ns)}
        out = []
        # Departed vehicles, and live ones whose plan ended long ago, are held where they were left
        # (agent.neighbours) and avoided only: sees=False keeps them out of covisibility.
        plans = [(m, True) for m in self.neighbours.live_plans(now_ns, count=count)]
        plans += [(m, False) for m in self.neighbours.departed_plans(now_ns)]
        plans += [(m, False) for m in self.neighbours.stale_holds(now_ns)]
        for msg, sees in plans:
            m = maps.get(msg.agent)
            # Its uncertainty in W, as it shared it with its map (none known: trust the plan as is).
            sigma = 0.0 if m is None else position_sigma_m(m.pose_cov)
            try:
                traj, speed = self._neighbour_trajectory(msg)
                nb = Neighbour.from_plan_message(msg, now_ns, self.config.planner.camera, sigma,
                                                 trajectory=traj, peak_speed_mps=speed)
                out.append(nb if sees else replace(nb, sees=False))
            except ValueError:
                self.counters["plan_unusable"] += int(count)
        return tuple(out)

    def _neighbour_trajectory(self, msg: TrajectoryPlan) -> tuple[MinJerkTrajectory, float]:
        """The trajectory of a neighbour's plan and its peak speed, built once per plan."""
        key = (msg.seq, msg.t_start_ns)
        hit = self._nb_plans.get(msg.agent)
        if hit is None or hit[0] != key:
            traj = MinJerkTrajectory.from_plan_message(msg)
            hit = self._nb_plans[msg.agent] = (key, traj, float(peak_speed(traj)[0]))
        return hit[1], hit[2]

    def _depth_view(self) -> DepthView | None:
        depth = self._own.depth
        T_V_B = None if depth is None else self._pose_at(depth.stamp_ns)
        if T_V_B is None:
            return None
        return DepthView.from_message(depth, self.correction.T_W_V @ T_V_B)

    def _past_views(self, now_ns: int) -> tuple[DepthView, ...]:
        """The depth keyframes before the current image, in W (agent.view_memory)."""
        return self.views.views_W(now_ns, self.correction.T_W_V, before_ns=self._own.depth.stamp_ns)

    def _goal_reached(self, p_W: np.ndarray) -> bool:
        return float(np.linalg.norm(p_W - self.goal_W)) <= self.config.behaviour.goal_tolerance_m

    def propose_plan(self, now_ns: int, n_candidates: int | None = None) -> PlanProposal:
        """Run one planning step at ``now_ns``; the caller commits or discards the proposal.

        ``n_candidates``: sample this many candidates instead of the configured count (the
        runtime's :class:`agent.candidate_governor.CandidateGovernor`).
        """
        b = self.config.behaviour
        record: dict[str, Any] = {"t_ns": now_ns, "mode": self.mode.value}
        est = self.estimate(now_ns)
        reference = None if self.active is None else self.active.reference(now_ns)
        tracking_err = float("nan")
        if est is not None and reference is not None and self.mode is not AgentMode.INIT:
            tracking_err = float(np.linalg.norm(est[0] - reference[0]))
            self.tracking.add(now_ns, tracking_err)
        self._tracking_peak_m = self.tracking.peak(now_ns)
        if self.mode in (AgentMode.HOVER, AgentMode.LANDING):
            return self._hover_proposal(now_ns, record)
        if self.mode is not AgentMode.FLYING or est is None:
            return PlanProposal(now_ns, Decision.SKIP, None, record)
        p_est, v_est, T_W_B, cov_W = est
        record["p_W"] = p_est
        if self._suspended is not None:  # the vehicle is not ours right now: hold, plan nothing
            return self._brake_or_hold(now_ns, record, reason=f"vehicle_{self._suspended}")
        if self._settle_since_ns is not None:
            settling = self._settling(now_ns, p_est)
            if settling is not None:
                return settling
        for _ in range(len(self.goals_W)):  # bounded: a patrol whose points all lie here cannot spin
            if not self._goal_reached(p_est):
                break
            if not self._advance_goal():
                self.mode = AgentMode.HOVER
                self._hover_since_ns = now_ns
                record["goal_reached"] = True
                return self._hover_proposal(now_ns, record)
            record["waypoint_reached"] = int(self.goal_index)
        vio_ok, depth_ok = self._fresh(now_ns)
        self._set_health(HealthFlags.DEPTH_STALE, not depth_ok)
        if not vio_ok:  # flying blind: stop where the current plan would be now
            return self._brake_or_hold(now_ns, record, reason="vio_stale")
        # Start state: the reference of the current trajectory, or the measurement if far off.
        start = "measured"
        p0, v0, a0, yaw0 = p_est, v_est, np.zeros(3), float(yaw_of(T_W_B[:3, :3]))
        if reference is not None and tracking_err <= b.tracking_error_threshold_m:
            start, (p0, v0, a0, yaw0) = "reference", reference
        record.update(start=start, tracking_error_m=tracking_err, tracking_peak_m=self._tracking_peak_m)
        inputs = PlannerInputs(p0_W=p0, v0_W=v0, a0_W=a0, yaw0_rad=yaw0, T_W_B=T_W_B, goal_W=self.goal_W,
                               points_W=self._map_W, depth=self._depth_view() if depth_ok else None,
                               past_depth=self._past_views(now_ns) if depth_ok else (),
                               neighbours=self._neighbour_inputs(now_ns),
                               obstacle_points_W=self.obstacles.points_W(now_ns, self.correction.T_W_V),
                               position_sigma_m=position_sigma_m(cov_W),
                               tracking_error_m=tracking_err if start == "reference" else 0.0,
                               tracking_peak_m=self._tracking_peak_m)
        planner = self._planner_config(n_candidates)
        plans_taken = self._plans_taken
        record["n_candidates"] = planner.sampling.n_traj
        result = plan(inputs, planner, self.rng, self._incumbent(now_ns))
        record["nb_plans"] = self._nb_plan_seqs(inputs.neighbours)
        record.update(status=result.status.value, n_map=int(inputs.points_W.shape[0]),
                      n_neighbours=sum(nb.sees for nb in inputs.neighbours),
                      n_held=sum(not nb.sees for nb in inputs.neighbours), counters=result.counters)
        current = result.incumbent_total  # the rest of the current trajectory's objective, if still valid
        if result.ok:
            if result.status is PlanStatus.LEAST_SHORTFALL:  # no candidate clear of the neighbours: see SafetyConfig
                self.counters["plan_least_shortfall"] += 1
            best = float(result.scores.total[result.index])
            record.update(r_goal=float(result.scores.r_goal[result.index]),
                          r_perc=float(result.scores.r_perc[result.index]), total=best,
                          visible=result.visible_counts, covisible=result.covisible_counts)
            retreating = record["r_goal"] <= 0.0
            if not retreating:
                self._retreat_since_ns = None
            elif self._retreat_since_ns is None:
                self._retreat_since_ns = now_ns
            if retreating and self._should_face_goal(p_est, T_W_B, now_ns, result.trajectory):
                return self._face_goal(now_ns, est, record, result)
            if current is not None and best <= current + b.switch_margin:
                record.update(decision=Decision.KEEP.value, current_total=current)
                return PlanProposal(now_ns, Decision.KEEP, None, record, result)
            new = ActivePlan(result.trajectory, now_ns, result.yaw_policy, result.yaw_rad, self._next_seq("plan"),
                             PlanKind.PLANNED, self.config.planner.min_yaw_speed_mps)
            record.update(decision=Decision.NEW.value, current_total=current)
            return PlanProposal(now_ns, Decision.NEW, new, record, result, inputs, plans_taken)
        if current is not None:
            record.update(decision=Decision.KEEP.value, current_total=current)
            return PlanProposal(now_ns, Decision.KEEP, None, record, result)
        return self._brake_or_hold(now_ns, record, reason=result.status.value, result=result, inputs=inputs)

    def _planner_config(self, n_candidates: int | None) -> PlannerConfig:
        """The planner's configuration with ``n_candidates`` samples (built once per count)."""
        base = self.config.planner
        if n_candidates is None or n_candidates == base.sampling.n_traj:
            return base
        cfg = self._planner_by_count.get(n_candidates)
        if cfg is None:
            cfg = replace(base, sampling=replace(base.sampling, n_traj=int(n_candidates)))
            self._planner_by_count[n_candidates] = cfg
        return cfg

    def _settling(self, now_ns: int, p_est: np.ndarray) -> PlanProposal | None:
        """After :meth:`resume`: a HOLD proposal while the vehicle is still away from the hold point."""
        if self._settle_since_ns < 0:
            self._settle_since_ns = now_ns
        ref = None if self.active is None else self.active.reference(now_ns)[0]
        err = 0.0 if ref is None else float(np.linalg.norm(p_est - ref))
        waited_s = (now_ns - self._settle_since_ns) * 1e-9
        if err <= self.config.behaviour.tracking_error_threshold_m or \
                waited_s >= self.config.behaviour.resume_settle_timeout_s:
            self._settle_since_ns = None
            return None
        record = {"t_ns": now_ns, "mode": self.mode.value, "p_W": p_est, "decision": Decision.KEEP.value,
                  "reason": "settling", "tracking_error_m": err}
        return PlanProposal(now_ns, Decision.KEEP, None, record)

    def _incumbent(self, now_ns: int) -> Incumbent | None:
        """The current planned trajectory's remaining part, for the planner to score and check."""
        if self.active is None or self.active.kind is not PlanKind.PLANNED:
            return None
        tail = self.active.remaining(now_ns, self.config.behaviour.min_remaining_s)
        if tail is None:
            return None
        return Incumbent(tail, self.active.yaw_policy, self.active.yaw_rad)

    # --- execution and status -------------------------------------------------------------

    def setpoint(self, now_ns: int) -> TrackingSetpoint | None:
        """What the vehicle should track now, in its own frame L; None before there is a plan."""
        with self._frame_lock:
            plan_, T_L_W = self.active, self.T_L_W()
        if plan_ is None:
            return None
        return plan_.setpoint(now_ns, T_L_W)

    def hold_setpoint(self, now_ns: int) -> TrackingSetpoint | None:
        """Hold the current estimated position (used before the first plan)."""
        with self._frame_lock:  # the estimate in W and the map to L from one correction
            est, T_L_W = self.estimate(now_ns), self.T_L_W()
        if est is None:
            return None
        return to_vehicle_frame(est[0], np.zeros(3), np.zeros(3), float(yaw_of(est[2][:3, :3])), T_L_W)

    def _set_health(self, flag: HealthFlags, on: bool) -> None:
        self.health = (self.health | flag) if on else (self.health & ~flag)

    def status(self, now_ns: int, extra_counters: dict[str, int] | None = None,
               extra_health: HealthFlags = HealthFlags.NONE) -> AgentStatus:
        est = self.estimate(now_ns)
        vio = self._own.vio
        health = self.health & ~(HealthFlags.VIO_OK | HealthFlags.VIO_DEGRADED | HealthFlags.VIO_FAILED)
        if vio is not None:
            health |= {VioHealth.OK: HealthFlags.VIO_OK, VioHealth.DEGRADED: HealthFlags.VIO_DEGRADED,
                       VioHealth.FAILED: HealthFlags.VIO_FAILED}[vio.health]
        counters = {**{k: int(v) for k, v in self.counters.items()},
                    **{f"neighbours_{k}": int(v) for k, v in self.neighbours.counters.items()},
                    **(extra_counters or {})}
        return AgentStatus(agent=self.id, seq=self._next_seq("status"), stamp_ns=now_ns, mode=self.mode,
                           goal_W=self.goal_W, p_W=np.zeros(3) if est is None else est[0],
                           health=int(health | extra_health), counters=counters)
