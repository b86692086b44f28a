"""The vehicle's phases as the runtime reports them to :class:`agent.core.AgentCore`: take-off
(and the climb it announces to the neighbours), airborne, landing, relaunch, suspension by a
link loss or a pilot, and the mission's waypoints.

The runtime owns the vehicle link (:mod:`agent.offboard_client`); the core only hears what the
vehicle does, through these methods, and decides what to publish and plan meanwhile.
"""

from __future__ import annotations

import numpy as np

from agent.active_plan import ActivePlan, PlanKind, hold_plan
from agent.geometry import yaw_of
from agent.primitives import MinJerkTrajectory
from protocol.messages import AgentMode, TrajectoryPlan, YawPolicy


class VehiclePhases:
    """Mixin of :class:`agent.core.AgentCore` (its state; see there): the vehicle's phases."""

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
