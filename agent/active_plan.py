"""The trajectory an agent is executing, and the setpoints it yields.

An :class:`ActivePlan` is one minimum-jerk trajectory in W with its absolute start time, yaw
policy and kind: a plan chosen by the planner, a brake to hover, or a hold at a point. It is
immutable; the agent swaps the whole object when it replans, so the 50 Hz setpoint thread
always samples a consistent plan.

When the agent's estimate of W changes (a new alignment correction), the plan is carried into
the new W (:meth:`ActivePlan.moved`), so that it stays where it was relative to the vehicle and
to what the vehicle has seen.

Setpoints are produced in the vehicle's local ENU frame L (see
:class:`agent.agent_config.VehicleFrame`): ``p_L = T_L_W @ p_W``, velocity and acceleration
rotated by ``R_L_W``, yaw turned by the heading of ``R_L_W``.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from agent.attitude import yaw_along
from agent.geometry import wrap_angle, yaw_of
from agent.mavlink_frames import TrackingSetpoint
from agent.primitives import MinJerkTrajectory
from protocol.messages import TrajectoryPlan, YawPolicy

_POWERS = np.arange(6.0)  # t^0 .. t^5


class PlanKind(enum.Enum):
    PLANNED = "planned"  # chosen by the planner
    BRAKE = "brake"  # no feasible candidate: stop along the current motion
    HOLD = "hold"  # hover at a point (goal reached, waiting, taking off or landing)


@dataclass(frozen=True, eq=False)
class ActivePlan:
    trajectory: MinJerkTrajectory  # n == 1, in W
    t_start_ns: int
    yaw_policy: YawPolicy
    yaw_rad: float
    seq: int
    kind: PlanKind
    min_yaw_speed_mps: float = 0.3

    @property
    def duration_s(self) -> float:
        return float(self.trajectory.duration_s[0])

    @property
    def end_ns(self) -> int:
        return self.t_start_ns + round(self.duration_s * 1e9)

    def elapsed_s(self, now_ns: int) -> float:
        return (now_ns - self.t_start_ns) * 1e-9

    @functools.cached_property
    def _state_table(self) -> np.ndarray:
        """``(6, 9)``: p, v, a from the time powers (the 50 Hz setpoint's one product)."""
        return self.trajectory.derivative_table(2)[0]

    def reference(self, now_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(p_W, v_W, a_W, yaw_rad)`` at ``now_ns``, held at rest after the end.

        The semantics of :meth:`MinJerkTrajectory.sample_clamped` and :func:`yaw_along`, for one
        time: the setpoint stream calls this 50 times a second, so it costs one small product
        (and the yaw policy's general path only while the vehicle is slow).
        """
        t = self.elapsed_s(now_ns)
        T = self.duration_s
        tc = min(max(t, 0.0), T)
        state = (tc ** _POWERS) @ self._state_table
        p, v, a = state[0:3], state[3:6], state[6:9]
        if self.yaw_policy is YawPolicy.HOLD:
            psi = float(self.yaw_rad)
        elif v[0] * v[0] + v[1] * v[1] >= self.min_yaw_speed_mps ** 2:
            psi = math.atan2(v[1], v[0])
        else:
            psi = float(yaw_along(self.trajectory, np.array([tc]), self.yaw_policy, self.yaw_rad,
                                  self.min_yaw_speed_mps)[0][0, 0])
        if t > T:
            v, a = np.zeros(3), np.zeros(3)
        return p, v, a, psi

    def remaining(self, now_ns: int, min_remaining_s: float) -> MinJerkTrajectory | None:
        """The part still ahead (re-timed to start now), or None if less than ``min_remaining_s`` is left."""
        t = self.elapsed_s(now_ns)
        if t < 0.0 or self.duration_s - t < max(min_remaining_s, 1e-3):
            return None
        return self.trajectory.tail(t)

    def to_message(self, agent: str, tracking_peak_m: float = 0.0) -> TrajectoryPlan:
        """The plan as published; ``tracking_peak_m``: see :class:`protocol.messages.TrajectoryPlan`."""
        return self.trajectory.to_plan_message(agent, self.seq, self.t_start_ns, self.yaw_policy, self.yaw_rad,
                                               tracking_peak_m)

    def moved(self, T_new_old: np.ndarray, seq: int) -> ActivePlan:
        """This plan expressed in a new W, ``T_new_old`` mapping the old W into the new, as ``seq``.

        What the agent does when its correction changes (:meth:`agent.core.AgentCore.communicate`):
        the vehicle keeps flying the same motion, with the same start time, kind and yaw policy.
        """
        yaw = float(wrap_angle(self.yaw_rad + yaw_of(np.asarray(T_new_old)[:3, :3])))
        return replace(self, trajectory=self.trajectory.moved(T_new_old), yaw_rad=yaw, seq=seq)

    def setpoint(self, now_ns: int, T_L_W: np.ndarray) -> TrackingSetpoint:
        """The setpoint at ``now_ns`` in the vehicle frame L."""
        p, v, a, psi = self.reference(now_ns)
        return to_vehicle_frame(p, v, a, psi, T_L_W)


def to_vehicle_frame(p_W, v_W, a_W, yaw_W_rad: float, T_L_W: np.ndarray) -> TrackingSetpoint:
    """A W-frame reference state as a setpoint in the vehicle frame L."""
    R = T_L_W[:3, :3]
    yaw_L = float(wrap_angle(yaw_W_rad + yaw_of(R)))
    return TrackingSetpoint(p_W=R @ p_W + T_L_W[:3, 3], v_W=R @ v_W, a_W=R @ a_W, yaw_rad=yaw_L)


def hold_plan(p_W, yaw_rad: float, t_start_ns: int, seq: int, duration_s: float) -> ActivePlan:
    """Hover at ``p_W`` facing ``yaw_rad``: a constant trajectory (zero coefficients)."""
    z = np.zeros((1, 3))
    traj = MinJerkTrajectory(np.reshape(p_W, (1, 3)), z, z, z, z, z, np.array([duration_s]))
    return ActivePlan(traj, t_start_ns, YawPolicy.HOLD, float(yaw_rad), seq, PlanKind.HOLD)
