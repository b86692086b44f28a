"""The flight phases of :class:`agent.offboard_client.OffboardClient`: a non-blocking state
machine that the client's I/O thread steps at every tick (see the client's module docstring for
the phases and their order).

DISCONNECTED -> IDLE -> PRESTREAM -> SET_OFFBOARD -> ARMING -> TAKEOFF -> TRACKING -> LANDING ->
LANDED, with OVERRIDDEN when the vehicle leaves OFFBOARD on its own and FAILED when a command
is refused for good. Every command goes through the client's :class:`agent.mavlink_link.CommandSender`
(acknowledged, retried); its result arrives as a callback on the same thread, so the phases
never wait. PX4's rules that they honour are in ``docs/mavlink.md``.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_frames import TrackingSetpoint
from agent.offboard_types import ClientPhase, EventKind, ReclaimPolicy

_PX4_OFFBOARD_MAIN_MODE = 6
_MODE_FLAG_CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_AIRBORNE_STATES = (mavlink2.MAV_LANDED_STATE_IN_AIR, mavlink2.MAV_LANDED_STATE_TAKEOFF,
                    mavlink2.MAV_LANDED_STATE_LANDING)


class FlightPhases:
    """Mixin of :class:`agent.offboard_client.OffboardClient` (its state; see there): the phases."""

    def _set_phase(self, phase: ClientPhase, now: float, why: str = "") -> None:
        if phase is self._phase:
            return
        self._phase = phase
        self._phase_t = now
        self._event(EventKind.PHASE, now, f"{phase.value}{': ' + why if why else ''}")

    def _fail(self, now: float, what: str) -> None:
        self.counters.command_failures += 1
        self._event(EventKind.COMMAND_FAILED, now, what)
        self._set_phase(ClientPhase.FAILED, now, what)

    def _step_phase(self, now: float) -> None:
        cfg = self.config
        phase = self._phase
        if phase is ClientPhase.DISCONNECTED:
            if self._link_ok:
                self._set_phase(ClientPhase.IDLE, now)
            return
        if phase in (ClientPhase.LANDED, ClientPhase.FAILED):
            if self._fly_requested and not self._armed:
                self._set_phase(ClientPhase.IDLE, now, "fly again")
            return
        if self._land_requested and phase in (ClientPhase.PRESTREAM, ClientPhase.SET_OFFBOARD, ClientPhase.ARMING,
                                              ClientPhase.TAKEOFF, ClientPhase.TRACKING, ClientPhase.OVERRIDDEN):
            if self._armed or phase in (ClientPhase.TAKEOFF, ClientPhase.TRACKING, ClientPhase.OVERRIDDEN):
                self._start_landing(now)
            else:
                self._commands.clear()
                self._set_phase(ClientPhase.LANDED, now, "landing requested before takeoff")
            return
        if phase is ClientPhase.IDLE:
            if self._fly_requested and self._p is None:
                if self._fly_requested_at is None:
                    self._fly_requested_at = now
                elif now - self._fly_requested_at > cfg.arm_timeout_s:
                    self._fly_requested = False
                    self._fail(now, "no local position from the vehicle (is its estimator up?)")
            elif self._fly_requested:
                self._fly_requested = False
                self._fly_requested_at = None
                self._hold = TrackingSetpoint(self._p.copy(), yaw_rad=self._yaw())
                self._set_phase(ClientPhase.PRESTREAM, now)
        elif phase is ClientPhase.PRESTREAM:
            if now - self._phase_t >= cfg.prestream_s:
                self._resume_phase = ClientPhase.ARMING
                self._request_offboard(now)
        elif phase is ClientPhase.ARMING:
            self._step_arming(now)
        elif phase in (ClientPhase.TAKEOFF, ClientPhase.TRACKING):
            self._watch_mode(now)
            if self._phase is ClientPhase.TAKEOFF:
                self._step_takeoff(now)
        elif phase is ClientPhase.OVERRIDDEN:
            in_offboard = (self._custom_mode >> 16) & 0xFF == _PX4_OFFBOARD_MAIN_MODE
            if not self._armed and now - self._phase_t > cfg.mode_grace_s:
                self._set_phase(ClientPhase.LANDED, now, "vehicle disarmed")
            elif in_offboard and self._armed:  # handed back (e.g. the pilot switched to OFFBOARD again)
                self._grace_from = now
                resume = self._resume_phase if self._resume_phase in (ClientPhase.TAKEOFF, ClientPhase.TRACKING) \
                    else ClientPhase.TRACKING
                self._set_phase(resume, now, "vehicle back in OFFBOARD")
            elif self._may_reclaim():
                self._reclaim(now)
        elif phase is ClientPhase.LANDING:
            if self._land_sent and not self._armed and now - self._phase_t > 1.0:
                self._set_phase(ClientPhase.LANDED, now, "disarmed")

    def _request_offboard(self, now: float) -> None:
        self._set_phase(ClientPhase.SET_OFFBOARD, now)

        def done(result: int | None) -> None:
            t = self._clock()
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                self._grace_from = t
                self._link_lost_since_offboard = False
                if self._resume_phase is ClientPhase.ARMING:
                    self._arm_deadline = t + self.config.arm_timeout_s
                self._set_phase(self._resume_phase, t, "OFFBOARD accepted")
            else:
                self._fail(t, f"DO_SET_MODE OFFBOARD: {_result_name(result)}")

        # param1: base mode with the custom-mode flag; param2: PX4 main mode; param3: sub mode.
        self._queue_command(mavlink2.MAV_CMD_DO_SET_MODE, (_MODE_FLAG_CUSTOM, _PX4_OFFBOARD_MAIN_MODE, 0), done)

    def _step_arming(self, now: float) -> None:
        if self._commands.busy:
            return
        if self._armed:
            self._begin_takeoff(now)
            return
        if now > self._arm_deadline:
            self._fail(now, "arming: refused until the deadline (pre-arm checks, or no setpoint stream)")
            return
        if now < self._arm_retry_at or self._prearm is False:
            return  # PX4 says its pre-arm checks fail: arming now would only be refused

        def done(result: int | None) -> None:
            t = self._clock()
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                self._armed = True  # the heartbeat will confirm
                self._grace_from = t
                self._begin_takeoff(t)
            elif result in (mavlink2.MAV_RESULT_TEMPORARILY_REJECTED, None) and t < self._arm_deadline:
                self._arm_retry_at = t + self.config.rejected_retry_s  # stay in ARMING and try again
            else:
                self._fail(t, f"arm: {_result_name(result)}")

        self._queue_command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0), done)

    def _begin_takeoff(self, now: float) -> None:
        if self._landed_state in _AIRBORNE_STATES:
            # Already flying (fly() on a hovering vehicle, or one a fail-safe is letting down):
            # hold here and track; a takeoff would climb its full height on top.
            self._set_phase(ClientPhase.TRACKING, now, "already in the air")
            return
        p0 = self._p.copy() if self._p is not None else self._hold.p_W.copy()
        target = float(p0[2] + self.config.takeoff_altitude_m)
        self._takeoff = (now, p0, target, self._yaw())
        self._set_phase(ClientPhase.TAKEOFF, now)

    def _step_takeoff(self, now: float) -> None:
        t0, p0, target, yaw = self._takeoff
        if self._p is None:
            return
        ramp_done = p0[2] + self.config.takeoff_speed_mps * (now - t0) >= target
        if ramp_done and abs(self._p[2] - target) <= self.config.takeoff_tolerance_m and \
                (self._v is None or abs(self._v[2]) < 0.2):
            self._hold = TrackingSetpoint([p0[0], p0[1], target], yaw_rad=yaw)
            self._set_phase(ClientPhase.TRACKING, now, f"at {target:.2f} m")

    def _watch_mode(self, now: float) -> None:
        """In TAKEOFF/TRACKING the vehicle must stay armed and in OFFBOARD."""
        if now - self._grace_from < self.config.mode_grace_s or not self._link_ok:
            return
        in_offboard = (self._custom_mode >> 16) & 0xFF == _PX4_OFFBOARD_MAIN_MODE
        if in_offboard and self._armed:
            return
        if not self._armed:
            self._set_phase(ClientPhase.LANDED, now, "vehicle disarmed itself")
            return
        self._resume_phase = self._phase
        if self._may_reclaim():
            self._reclaim(now)
        else:
            self._event(EventKind.OVERRIDDEN, now, f"vehicle left OFFBOARD for {self._mode}")
            self._set_phase(ClientPhase.OVERRIDDEN, now, self._mode)

    def _may_reclaim(self) -> bool:
        policy = self.config.reclaim
        if not self._link_ok or not self._armed:
            return False
        return policy is ReclaimPolicy.ALWAYS or (
            policy is ReclaimPolicy.AFTER_LINK_LOSS and self._link_lost_since_offboard)

    def _reclaim(self, now: float) -> None:
        self._event(EventKind.RECLAIM, now, f"requesting OFFBOARD again (vehicle in {self._mode})")
        if self._resume_phase not in (ClientPhase.TAKEOFF, ClientPhase.TRACKING):
            self._resume_phase = ClientPhase.TRACKING
        self._request_offboard(now)

    def _start_landing(self, now: float) -> None:
        self._commands.clear()
        self._land_requested = False
        self._land_sent = False
        if self._p is not None:
            self._hold = TrackingSetpoint(self._p.copy(), yaw_rad=self._yaw())
        self._set_phase(ClientPhase.LANDING, now)

        def done(result: int | None) -> None:
            t = self._clock()
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                self._land_sent = True
            else:
                self._fail(t, f"NAV_LAND: {_result_name(result)}")

        self._queue_command(mavlink2.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan), done)


def _result_name(result: int | None) -> str:
    if result is None:
        return "no COMMAND_ACK (timeout)"
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"
