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
"""

from __future__ import annotations

import collections
import enum
import threading
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from agent.active_plan import ActivePlan, PlanKind, hold_plan, to_vehicle_frame
from agent.agent_config import AgentConfig, VehicleFrame
from agent.alignment import align
from agent.alignment_types import AgentMapInput, AlignmentResult, AlignmentStatus
from agent.brake import brake_trajectory
from agent.collision import DepthView, peak_speed
from agent.evasive_brake import evasive_brake
from agent.feasibility import position_feasible
from agent.geometry import invert_transform, transform_points, wrap_angle, yaw_of
from agent.hover_view import best_hover_yaw
from agent.landmark_memory import LandmarkMemory, add_new_places
from agent.mavlink_frames import TrackingSetpoint
from agent.neighbours import NeighbourTable
from agent.obstacle_memory import ObstacleMemory
from agent.persistent_correction import PersistentCorrection
from agent.planner import Incumbent, Neighbour, PlannerInputs, PlanResult, PlanStatus, neighbours_clear, plan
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
    YawPolicy,
)

_LAND_SPEED_MPS = 0.7  # PX4's MPC_LAND_SPEED default: the descent announced while landing
_VIO_HISTORY = 64  # VIO poses kept to pair depth images with the pose they were taken at
# A goal this far inside the image's upper or lower edge counts as in view: the stops at it must
# project into the image with some room (6 degrees: 0.1 m at 1 m).
VERTICAL_VIEW_MARGIN_RAD = 0.1


def _elevation(offset_W: np.ndarray) -> float:
    """Elevation (rad, up positive) of a point at ``offset_W`` (W, m) above the horizontal plane."""
    return float(np.arctan2(offset_W[2], np.hypot(offset_W[0], offset_W[1])))


def position_sigma_m(pose_cov) -> float:
    """The RMS standard deviation (m) of the position part of a 6x6 pose covariance ``[rho, phi]``.

    Non-finite or negative diagonals (a broken covariance) count as zero: the check then falls
    back to ``d_safe_m`` rather than freezing.
    """
    d = np.diag(np.asarray(pose_cov, dtype=float))[:3]
    v = float(np.mean(d)) if np.all(np.isfinite(d)) else 0.0
    return float(np.sqrt(v)) if v > 0.0 else 0.0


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
class _Own:
    vio: VioEstimate | None = None
    vio_rx_ns: int = 0
    depth: DepthImage | None = None
    depth_rx_ns: int = 0
    poses: collections.OrderedDict = field(default_factory=collections.OrderedDict)  # stamp -> T_V_B


class AgentCore:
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
        self._own = _Own()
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

    # --- vehicle phases (told by the runtime, which owns the vehicle link) -----------------

    @property
    def ready_to_fly(self) -> bool:
        """VIO and depth have arrived: the vehicle may take off."""
        return self._own.vio is not None and self._own.depth is not None

    def takeoff_started(self, now_ns: int | None = None, climb_m: float | None = None,
                        climb_speed_mps: float = 1.0) -> None:
        """The vehicle is taking off (first time or a relaunch). With ``now_ns`` and ``climb_m``
        (the autopilot link's climb above where the vehicle stands, at ``climb_speed_mps``)
        the agent announces the climb (:meth:`takeoff_plan`) and, when it lands, the descent to
        the height it took off from (:meth:`_plan_message`)."""
        if self.mode in (AgentMode.INIT, AgentMode.TAKEOFF):
            self.mode = AgentMode.TAKEOFF
        est = None if now_ns is None or climb_m is None else self.estimate(now_ns)
        self._ground_z = None if est is None else float(est[0][2])
        self._takeoff_top_z = None if est is None else float(est[0][2] + climb_m)
        self._takeoff_speed_mps = float(climb_speed_mps)

    def takeoff_plan(self, now_ns: int) -> TrajectoryPlan | None:
        """While taking off: the climb as a plan for the neighbours, or None.

        The autopilot link flies the take-off, not a plan, so without this a vehicle that is
        climbing, or already hovering at its take-off height waiting to be handed over,
        publishes nothing, and its neighbours plan through it: in a 2-core bench swarm an agent
        that took off 1 s earlier flew at one still in its take-off, both estimates 0.34 m
        apart at the closest (d_safe 0.6). The announced climb runs from the current estimate
        straight up to the take-off height, at rest there after the remaining climb at the
        climb speed plus 1 s; the runtime renews it every planning period. It is only
        published: the vehicle keeps flying the link's own take-off."""
        if self.mode is not AgentMode.TAKEOFF or self._takeoff_top_z is None:
            return None
        plan_ = self._vertical_plan(now_ns, self._takeoff_top_z, self._takeoff_speed_mps)
        if plan_ is None:
            return None
        self.counters["takeoff_plans"] += 1
        return plan_.to_message(self.id, self._tracking_peak_m)

    def _vertical_plan(self, now_ns: int, z_W: float, speed_mps: float) -> ActivePlan | None:
        """From the current estimate straight up or down to height ``z_W``, at rest there after the
        height difference at ``speed_mps`` plus 1 s (None without an estimate)."""
        est = self.estimate(now_ns)
        if est is None:
            return None
        p, v = est[0], est[1]
        end = np.array([p[0], p[1], z_W])
        duration_s = abs(z_W - p[2]) / max(speed_mps, 0.1) + 1.0
        path = MinJerkTrajectory.from_boundary(p, v, np.zeros(3), end, duration_s, vf=np.zeros(3), af=np.zeros(3))
        return ActivePlan(path, now_ns, YawPolicy.HOLD, float(yaw_of(est[2][:3, :3])), self._next_seq("plan"),
                          PlanKind.HOLD)

    def airborne(self, now_ns: int) -> None:
        """The vehicle is in the air and tracking our setpoints: start planning."""
        if self.mode in (AgentMode.INIT, AgentMode.TAKEOFF):
            self.mode = AgentMode.FLYING
            est = self.estimate(now_ns)
            if est is not None:
                self.active = hold_plan(est[0], yaw_of(est[2][:3, :3]), now_ns, self._next_seq("plan"), 0.5)

    @property
    def wants_to_land(self) -> bool:
        return self.mode is AgentMode.LANDING

    def landed(self) -> None:
        self.mode = AgentMode.LANDED

    @property
    def mission_done(self) -> bool:
        """The last waypoint was reached (hovering there, landing or landed after it)."""
        return self._hover_since_ns is not None

    def relaunch(self) -> None:
        """The vehicle came down before the mission ended: take off again, towards the current goal.

        The correction, the neighbours and the goal are kept (the VIO went on); the trajectory,
        the hold and any suspension are dropped. The runtime calls :meth:`airborne` when the
        vehicle is back in the air, as after the first takeoff.
        """
        self.mode = AgentMode.TAKEOFF
        self.active = None
        self._suspended = None
        self._settle_since_ns = None
        self._turn_sign = 0.0
        self.counters["relaunches"] += 1

    @property
    def suspended(self) -> str | None:
        """Why the vehicle does not follow our setpoints now (None: it does)."""
        return self._suspended

    def suspend(self, reason: str) -> None:
        """The vehicle stopped following our setpoints (``reason``: e.g. ``link_lost``,
        ``overridden``): brake to a hold and plan nothing until :meth:`resume`."""
        if self._suspended is None:
            self.counters["suspensions"] += 1
        self._suspended = reason
        self._settle_since_ns = None

    def resume(self) -> None:
        """The vehicle follows our setpoints again: hold until it is back at the hold, then plan."""
        if self._suspended is not None:
            self._suspended = None
            self._settle_since_ns = -1  # set to the first planning step's time

    def _advance_goal(self) -> bool:
        """Switch to the next waypoint, if any (patrols wrap around); False at the last one."""
        k = len(self.goals_W)
        if self.goal_index + 1 >= k and not self.cycle_goals:
            return False
        self.goal_index = (self.goal_index + 1) % k
        self.goal_W = self.goals_W[self.goal_index].copy()
        self.counters["waypoints_reached"] += 1
        return True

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

    # --- communication step ---------------------------------------------------------------

    def _own_map_input(self) -> AgentMapInput | None:
        vio = self._own.vio
        if vio is None:
            return None
        T_W_B, cov = self.correction.pose_in_world(vio.T_V_B, vio.pose_cov, vio.stamp_ns)
        return AgentMapInput(self.id, T_W_B, cov, vio.descriptors, vio.points_B, vio.point_cov_B,
                             vio.landmark_ids, vio.seq, vio.stamp_ns)

    def communicate(self, now_ns: int, *, run_alignment: bool = True) -> CommOutcome:
        """Align with the live neighbours' latest maps (unless ``run_alignment`` is False: the runtime
        paces alignments by their cost), update the correction, and share our map."""
        b = self.config.behaviour
        dropped = self.neighbours.prune(now_ns)
        own = self._own_map_input()
        record: dict[str, Any] = {"t_ns": now_ns, "dropped_neighbours": dropped}
        if own is None:
            return CommOutcome(None, None, {**record, "skipped": "no_vio"})
        result = None
        maps = self.neighbours.live_maps(now_ns) if b.share_maps else []
        if maps and not run_alignment:
            record.update(neighbours=[m.agent for m in maps], status="not_this_step")
        elif maps:
            inputs = [own] + [AgentMapInput.from_feature_map(m) for m in maps]
            result = align(inputs, self.config.alignment)
            vio = self._own.vio
            with self._frame_lock:
                T_W_V_before = self.correction.T_W_V
                applied = self.correction.apply(result, self.id, vio_cov=vio.pose_cov, stamp_ns=vio.stamp_ns)
                if applied:
                    record["plan_moved_m"] = self._carry_plan(T_W_V_before, now_ns)
            self._last_alignment = result
            self._map_W = np.ascontiguousarray(result.union.points_W)
            mine = result.agent(self.id)
            aligned = mine.status is AlignmentStatus.ALIGNED
            self._set_health(HealthFlags.ALIGNED, aligned)
            self.counters["alignments"] += 1
            self.counters["alignments_applied"] += int(applied)
            record.update(
                neighbours=[m.agent for m in maps], status=mine.status.value, applied=applied,
                xi=mine.xi, n_union=len(result.union), n_fused=result.n_fused,
                edges=[{"agents": e.agents, "status": e.status.value, "inliers": e.n_inliers} for e in result.edges],
                iterations=result.solver.iterations, error=result.error,
            )
        else:
            self._set_health(HealthFlags.ALIGNED, False)
            self._map_W = transform_points(own.T_W_B, own.points_B) if len(own.points_B) else np.zeros((0, 3))
            record.update(neighbours=[], status="alone", n_union=int(self._map_W.shape[0]))
        T_W_V = self.correction.T_W_V
        record["T_W_V_translation_m"] = T_W_V[:3, 3]
        record["T_W_V_yaw_rad"] = float(yaw_of(T_W_V[:3, :3]))
        return CommOutcome(self._feature_map_message(), result, record)

    def _carry_plan(self, T_W_V_before: np.ndarray, now_ns: int) -> float:
        """Carry the flown plan into the corrected W; returns how far its current reference moved in W (m).

        Where the autopilot controls in V (:class:`VehicleFrame.VIO`), a setpoint ``p_W`` goes out
        as ``T_V_W @ p_W``: left in W, the plan would turn a correction into motion of the vehicle,
        a step of the setpoint that no check has passed (decimetres when an alignment first
        succeeds after a long gap), towards whatever the plan was never checked against. Carried,
        the plan keeps its place in V, where the depth images and both memories have it, and
        the next planning step (which starts from it) goes towards the goal's corrected place
        through every check. With a FIXED frame a correction moves no setpoint, so nothing moves.
        """
        if self.active is None or self.config.vehicle_frame is not VehicleFrame.VIO:
            return 0.0
        T_new_old = self.correction.T_W_V @ invert_transform(T_W_V_before)
        before = self.active.reference(now_ns)[0]
        self.active = self.active.moved(T_new_old, self._next_seq("plan"))
        self.counters["plan_carried"] += 1
        return float(np.linalg.norm(self.active.reference(now_ns)[0] - before))

    def _feature_map_message(self) -> FeatureMap:
        vio = self._own.vio
        T_W_B, cov = self.correction.pose_in_world(vio.T_V_B, vio.pose_cov, vio.stamp_ns)
        keep = slice(None)
        m = vio.descriptors.shape[0]
        cap = self.config.behaviour.max_shared_features
        if m > cap:  # keep the nearest features: the best-measured and most likely shared
            keep = np.sort(np.argsort(np.linalg.norm(vio.points_B, axis=1), kind="stable")[:cap])
        ids = None if vio.landmark_ids is None else vio.landmark_ids[keep]
        return FeatureMap(agent=self.id, seq=self._next_seq("features"), stamp_ns=vio.stamp_ns, T_W_B=T_W_B,
                          pose_cov=cov, descriptors=vio.descriptors[keep], points_B=vio.points_B[keep],
                          point_cov_B=vio.point_cov_B[keep], landmark_ids=ids)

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
