"""A PX4-like multicopter commander: modes, arming, offboard rules, failsafe, takeoff and landing.

Pure logic with the clock as an argument (``now_s``, seconds on any monotonic clock): no
sockets, no threads. :class:`~sim_world.mavlink_endpoint.SimVehicleEndpoint` feeds it decoded
MAVLink requests and the vehicle's measured state; it answers with MAVLink results, STATUSTEXT
events and the setpoint for :mod:`sim_world.dynamics`. All positions are in the world W (ENU).

What it reproduces (PX4 Commander, navigator and land detector, as observed on PX4 SITL):

* Boot: pre-arm checks pass ``prearm_delay_s`` after start (4 s observed); until then the local
  position is invalid and arming is refused. Before arming the vehicle is in AUTO.LOITER.
* Mode changes are always accepted while disarmed (PX4's user-mode intention). While armed a
  mode must be able to run: OFFBOARD needs a live setpoint stream, stick modes need RC (the
  simulator has none), MISSION needs a mission (none). Refusals answer TEMPORARILY_REJECTED
  with "Switching to <mode> is currently not available".
* Arming runs the checks for the current mode: refused (TEMPORARILY_REJECTED, "Arming denied:
  Resolve system health failures first") before pre-arm passes, in OFFBOARD without a stream,
  in stick modes and in AUTO modes that cannot arm. Disarming in the air needs the force code.
* Offboard: the stream counts as alive while the newest setpoint is younger than COM_OF_LOSS_T.
  Losing it while armed in OFFBOARD triggers the COM_OBL_RC_ACT fail-safe ("Failsafe
  activated"); the default (0, Position mode) reports POSCTL and, without sticks, lands. The
  fail-safe holds until the user selects a mode again or the vehicle disarms.
* Takeoff (COM_SPOOLUP_TIME spool-up, then PX4's MPC_TKO_RAMP_T ramp of the climb-rate limit)
  for OFFBOARD and AUTO.TAKEOFF; AUTO.TAKEOFF climbs to MIS_TAKEOFF_ALT at MPC_TKO_SPEED and
  switches to AUTO.LOITER. AUTO.LAND descends at MPC_LAND_SPEED; AUTO.RTL returns at
  MPC_XY_CRUISE at the current altitude, then lands.
* Land detector: "Takeoff detected" when the vehicle leaves the ground, "Landing detected"
  after ``land_detect_time_s`` of ground contact; auto-disarm COM_DISARM_LAND after landing and
  COM_DISARM_PRFLT after arming without taking off.
"""

from __future__ import annotations

import math

import numpy as np

from sim_world.dynamics import Setpoint
from sim_world.px4_modes import FlightMode, SetModeOutcome, mode_from_set_mode_request
from sim_world.px4_vehicle_types import (
    FORCE_ARM_DISARM_CODE,
    OFFBOARD_LOSS_ACTIONS,
    CommandResult,
    FailsafeAction,
    LandedState,
    Px4VehicleConfig,
    Severity,
    StatusText,
    VehicleCommand,
)

__all__ = [
    "FORCE_ARM_DISARM_CODE",
    "CommandResult",
    "FailsafeAction",
    "LandedState",
    "Px4Vehicle",
    "Px4VehicleConfig",
    "Severity",
    "StatusText",
    "VehicleCommand",
]

# Modes PX4 can arm in (given their other requirements).
_ARMABLE = {FlightMode.OFFBOARD, FlightMode.AUTO_LOITER, FlightMode.AUTO_TAKEOFF}
# Modes that can never run here while armed: they need sticks, a mission or a target.
_CANNOT_RUN = {FlightMode.AUTO_MISSION, FlightMode.AUTO_FOLLOW_TARGET}
_LANDING_MODES = {FlightMode.AUTO_LAND, FlightMode.AUTO_PRECLAND}


class Px4Vehicle:
    """The commander of one simulated PX4 vehicle. Call :meth:`update` once per control step
    with the measured state, then :meth:`command` for the dynamics; requests may come in at any
    time in between. STATUSTEXT events accumulate in :attr:`outbox` until drained."""

    def __init__(self, config: Px4VehicleConfig | None = None, *, start_s: float = 0.0):
        self.config = config or Px4VehicleConfig()
        self.start_s = float(start_s)
        self.outbox: list[StatusText] = []
        self.armed = False
        self.user_mode = FlightMode.AUTO_LOITER
        self.failsafe: tuple[FlightMode, FailsafeAction] | None = None
        self.landed = True
        self.home_W: np.ndarray | None = None
        # measured state (last update)
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._yaw = 0.0
        self._on_ground = True
        self._now = self.start_s
        # offboard stream
        self._offboard_sp: Setpoint | None = None
        self._offboard_t: float | None = None
        # arming and land detection timers
        self._armed_at: float | None = None
        self._taken_off_since_arming = False
        self._landed_at: float | None = None
        self._contact_since: float | None = None
        self._ground_z = 0.0
        self._takeoff_trigger_at: float | None = None
        # mode targets
        self._hold_p: np.ndarray | None = None
        self._hold_yaw = 0.0
        self._takeoff_target_z: float | None = None
        self._takeoff_requested_z: float | None = None
        self._landing_xy: np.ndarray | None = None
        self._rtl_phase_landing = False

    # --- status ---------------------------------------------------------------------

    def booted(self, now_s: float) -> bool:
        return now_s - self.start_s >= self.config.boot_time_s

    def prearm_ok(self, now_s: float) -> bool:
        """Pre-arm checks passed (and the local position is valid)."""
        return now_s - self.start_s >= self.config.prearm_delay_s

    @property
    def reported_mode(self) -> FlightMode:
        """The mode in HEARTBEAT: the fail-safe's while one is active, else the user's."""
        return self.failsafe[0] if self.failsafe is not None else self.user_mode

    def stream_alive(self, now_s: float) -> bool:
        """An offboard setpoint arrived within COM_OF_LOSS_T."""
        return self._offboard_t is not None and now_s - self._offboard_t < self.config.offboard_loss_timeout_s

    def landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self.reported_mode is FlightMode.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if self._landing_active():
            return LandedState.LANDING
        return LandedState.IN_AIR

    # --- requests ---------------------------------------------------------------------

    def arm(self, now_s: float) -> CommandResult:
        if self.armed:
            return CommandResult.ACCEPTED
        if not self._can_arm(now_s):
            self._say(Severity.CRITICAL, "Arming denied: Resolve system health failures first")
            return CommandResult.TEMPORARILY_REJECTED
        self.armed = True
        self._armed_at = now_s
        self._taken_off_since_arming = False
        self._takeoff_trigger_at = None
        self.home_W = self._p.copy()
        self._say(Severity.INFO, "Armed by external command")
        self._enter(self.user_mode, now_s)
        return CommandResult.ACCEPTED

    def disarm(self, now_s: float, *, forced: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult.ACCEPTED
        if not forced and not (self.landed or self._on_ground):
            self._say(Severity.CRITICAL, "Disarming denied: not landed")
            return CommandResult.TEMPORARILY_REJECTED
        self._disarm("external command")
        return CommandResult.ACCEPTED

    def set_mode(self, now_s: float, base_mode: int, main: int, sub: int) -> CommandResult:
        """MAV_CMD_DO_SET_MODE (params already cast to bytes) or the SET_MODE message."""
        outcome, mode = mode_from_set_mode_request(base_mode, main, sub)
        if outcome is SetModeOutcome.NO_CHANGE:
            return CommandResult.ACCEPTED
        if outcome is SetModeOutcome.UNSUPPORTED_AUTO:
            self._say(Severity.CRITICAL, "Unsupported auto mode")
            return CommandResult.TEMPORARILY_REJECTED
        return self._change_mode(mode, now_s)

    def takeoff(self, now_s: float, target_z_W: float | None = None) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF: AUTO.TAKEOFF to ``target_z_W`` (m, W), or MIS_TAKEOFF_ALT above home."""
        self._takeoff_requested_z = None if target_z_W is None or not math.isfinite(target_z_W) else float(target_z_W)
        return self._change_mode(FlightMode.AUTO_TAKEOFF, now_s)

    def land(self, now_s: float) -> CommandResult:
        result = self._change_mode(FlightMode.AUTO_LAND, now_s)
        if result is CommandResult.ACCEPTED:
            self._say(Severity.INFO, "Landing at current position")
        return result

    def return_to_launch(self, now_s: float) -> CommandResult:
        result = self._change_mode(FlightMode.AUTO_RTL, now_s)
        if result is CommandResult.ACCEPTED:
            self._say(Severity.INFO, "Returning to launch")
        return result

    def offboard_setpoint(self, now_s: float, setpoint: Setpoint) -> None:
        """A valid SET_POSITION_TARGET_*: it keeps the stream alive in every mode and is tracked
        in OFFBOARD."""
        self._offboard_sp = setpoint
        self._offboard_t = now_s

    # --- the control step ---------------------------------------------------------------

    def update(self, now_s: float, p_W: np.ndarray, v_W: np.ndarray, yaw_rad: float, on_ground: bool) -> None:
        """Advance timers and detectors with the measured state (W, ENU)."""
        self._now = now_s
        self._p = np.array(p_W, dtype=float)
        self._v = np.array(v_W, dtype=float)
        self._yaw = float(yaw_rad)
        self._on_ground = bool(on_ground)
        if self.home_W is None and self.prearm_ok(now_s):
            self.home_W = self._p.copy()  # PX4 sets home once the position is valid
        self._detect_land_state(now_s)
        if not self.armed:
            return
        self._check_offboard_loss(now_s)
        self._auto_disarm(now_s)
        if self.armed:
            self._advance_auto_modes(now_s)

    def command(self, now_s: float) -> VehicleCommand:
        """The setpoint and motor state for the dynamics until the next update."""
        if not self.armed:
            return VehicleCommand(None, False)
        if self.landed and self._armed_at is not None and now_s - self._armed_at < self.config.spoolup_time_s:
            return VehicleCommand(None, True)  # motors spooling up
        if self.failsafe is not None:
            action = self.failsafe[1]
            if action is FailsafeAction.LAND:
                return VehicleCommand(self._landing_setpoint(), True)
            if action is FailsafeAction.RTL:
                return VehicleCommand(self._rtl_setpoint(), True)
            return VehicleCommand(self._hold_setpoint(), True)
        mode = self.user_mode
        if mode is FlightMode.OFFBOARD:
            return VehicleCommand(self._offboard_command(now_s), True)
        if mode is FlightMode.AUTO_TAKEOFF:
            return VehicleCommand(self._takeoff_setpoint(now_s), True)
        if mode in _LANDING_MODES:
            return VehicleCommand(self._landing_setpoint(), True)
        if mode is FlightMode.AUTO_RTL:
            return VehicleCommand(self._rtl_setpoint(), True)
        return VehicleCommand(self._hold_setpoint(), True)

    def drain_outbox(self) -> list[StatusText]:
        out, self.outbox = self.outbox, []
        return out

    # --- rules ------------------------------------------------------------------------

    def _can_arm(self, now_s: float) -> bool:
        if not self.prearm_ok(now_s):
            return False
        mode = self.user_mode
        if mode not in _ARMABLE:
            return False
        return mode is not FlightMode.OFFBOARD or self.stream_alive(now_s)

    def _can_run(self, mode: FlightMode, now_s: float) -> bool:
        if mode.manual_control or mode in _CANNOT_RUN:
            return False
        if mode is FlightMode.OFFBOARD:
            return self.stream_alive(now_s)
        return True

    def _change_mode(self, mode: FlightMode, now_s: float) -> CommandResult:
        # PX4 always lets the user pick a mode while disarmed; arming then checks it.
        if self.armed and not self._can_run(mode, now_s):
            self._say(Severity.CRITICAL, f"Switching to {mode.label} is currently not available")
            return CommandResult.TEMPORARILY_REJECTED
        self.user_mode = mode
        self.failsafe = None  # a user mode selection takes over from a fail-safe
        if self.armed:
            self._enter(mode, now_s)
        return CommandResult.ACCEPTED

    def _enter(self, mode: FlightMode, now_s: float) -> None:
        """Capture the targets a mode needs when it starts running (armed)."""
        if mode is FlightMode.AUTO_TAKEOFF:
            base = self.home_W if self.home_W is not None else self._p
            target = self._takeoff_requested_z
            self._takeoff_target_z = target if target is not None else float(base[2] + self.config.takeoff_altitude_m)
            self._hold_p = np.array([self._p[0], self._p[1], self._takeoff_target_z])
            self._hold_yaw = self._yaw
        elif mode in _LANDING_MODES:
            self._start_landing()
        elif mode is FlightMode.AUTO_RTL:
            self._rtl_phase_landing = False
            self._hold_p = self._p.copy()
            self._hold_yaw = self._yaw
        elif mode is not FlightMode.OFFBOARD:
            self._hold_p = self._p.copy()
            self._hold_yaw = self._yaw

    def _start_landing(self) -> None:
        self._landing_xy = self._p[:2].copy()
        self._hold_yaw = self._yaw

    def _landing_active(self) -> bool:
        if self.failsafe is not None:
            return self.failsafe[1] is FailsafeAction.LAND or (
                self.failsafe[1] is FailsafeAction.RTL and self._rtl_phase_landing)
        return self.user_mode in _LANDING_MODES or (self.user_mode is FlightMode.AUTO_RTL and self._rtl_phase_landing)

    def _check_offboard_loss(self, now_s: float) -> None:
        if self.user_mode is not FlightMode.OFFBOARD or self.failsafe is not None or self.stream_alive(now_s):
            return
        reported, action = OFFBOARD_LOSS_ACTIONS[self.config.offboard_loss_action]
        self._say(Severity.CRITICAL, "Failsafe activated")
        if action is FailsafeAction.DISARM:
            self._disarm("failsafe")
            return
        self.failsafe = (reported, action)
        if action is FailsafeAction.LAND:
            self._start_landing()
        elif action is FailsafeAction.RTL:
            self._rtl_phase_landing = False
        self._hold_p = self._p.copy()
        self._hold_yaw = self._yaw

    def _detect_land_state(self, now_s: float) -> None:
        cfg = self.config
        if self._on_ground:
            if self._contact_since is None:
                self._contact_since = now_s
                self._ground_z = float(self._p[2])
        else:
            self._contact_since = None
        if self.landed:
            airborne = not self._on_ground and self._p[2] - self._ground_z > cfg.takeoff_detect_height_m
            if airborne and self.armed:
                self.landed = False
                self._landed_at = None
                self._taken_off_since_arming = True
                self._say(Severity.INFO, "Takeoff detected")
        elif self._contact_since is not None and now_s - self._contact_since >= cfg.land_detect_time_s:
            self.landed = True
            self._landed_at = now_s
            self._say(Severity.INFO, "Landing detected")
        if not self.armed and self._on_ground:
            self.landed = True  # a disarmed vehicle resting on the ground is landed

    def _auto_disarm(self, now_s: float) -> None:
        cfg = self.config
        if not self.landed:
            return
        if self._taken_off_since_arming:
            if cfg.disarm_land_delay_s > 0 and self._landed_at is not None \
                    and now_s - self._landed_at >= cfg.disarm_land_delay_s:
                self._disarm("landing")
        elif cfg.disarm_preflight_s > 0 and self._armed_at is not None \
                and now_s - self._armed_at >= cfg.disarm_preflight_s:
            self._disarm("auto preflight disarming")

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.failsafe = None
        self._armed_at = None
        self._takeoff_trigger_at = None
        self._say(Severity.INFO, f"Disarmed by {reason}")

    def _advance_auto_modes(self, now_s: float) -> None:
        if self.failsafe is None and self.user_mode is FlightMode.AUTO_TAKEOFF and not self.landed \
                and self._takeoff_target_z is not None \
                and abs(self._p[2] - self._takeoff_target_z) <= self.config.takeoff_acceptance_m:
            self.user_mode = FlightMode.AUTO_LOITER  # keeps holding the takeoff target
        rtl = (self.failsafe is not None and self.failsafe[1] is FailsafeAction.RTL) or (
            self.failsafe is None and self.user_mode is FlightMode.AUTO_RTL)
        if rtl and not self._rtl_phase_landing and self.home_W is not None:
            if np.hypot(*(self.home_W[:2] - self._p[:2])) < 0.5 and np.hypot(*self._v[:2]) < 0.5:
                self._rtl_phase_landing = True
                self._start_landing()
                self._landing_xy = self.home_W[:2].copy()

    # --- setpoints ----------------------------------------------------------------------

    def _hold_setpoint(self) -> Setpoint | None:
        if self.landed:
            return None  # armed on the ground: idle
        p = self._hold_p if self._hold_p is not None else self._p
        return Setpoint(p_W=p, yaw_rad=self._hold_yaw)

    def _landing_setpoint(self) -> Setpoint | None:
        if self.landed:
            return None
        xy = self._landing_xy if self._landing_xy is not None else self._p[:2]
        return Setpoint(p_W=[xy[0], xy[1], np.nan], v_W=[np.nan, np.nan, -self.config.land_speed_mps],
                        yaw_rad=self._hold_yaw)

    def _rtl_setpoint(self) -> Setpoint | None:
        if self._rtl_phase_landing or self.landed:
            return self._landing_setpoint()  # idle once landed
        home = self.home_W if self.home_W is not None else self._p
        z = self._hold_p[2] if self._hold_p is not None else self._p[2]
        d = home[:2] - self._p[:2]
        dist = float(np.hypot(*d))
        speed = self.config.cruise_speed_mps
        if dist * 0.95 <= speed:  # within reach of the position loop (MPC_XY_P 0.95): plain hold
            return Setpoint(p_W=[home[0], home[1], z], yaw_rad=self._hold_yaw)
        v = d / dist * speed
        return Setpoint(p_W=[np.nan, np.nan, z], v_W=[v[0], v[1], np.nan], yaw_rad=self._hold_yaw)

    def _takeoff_setpoint(self, now_s: float) -> Setpoint | None:
        target = self._hold_p if self._hold_p is not None else self._p
        sp = Setpoint(p_W=target, yaw_rad=self._hold_yaw)
        return self._limit_climb(sp, now_s, self.config.takeoff_speed_mps)

    def _offboard_command(self, now_s: float) -> Setpoint | None:
        sp = self._offboard_sp
        if sp is None:
            return self._hold_setpoint()
        if self.landed and not self._wants_takeoff(sp):
            return None  # ready for takeoff: idle until the setpoint asks to climb
        return self._limit_climb(sp, now_s, self.config.max_speed_up_mps)

    def _wants_takeoff(self, sp: Setpoint) -> bool:
        """PX4 starts a takeoff when the setpoint demands an upward motion."""
        if sp.p_W is not None and math.isfinite(sp.p_W[2]):
            return sp.p_W[2] - self._p[2] > 0.2  # beyond PX4's takeoff trigger threshold
        if sp.v_W is not None and math.isfinite(sp.v_W[2]):
            return sp.v_W[2] > 0.3
        if sp.a_W is not None and math.isfinite(sp.a_W[2]):
            return sp.a_W[2] > 0.0
        return False

    def _limit_climb(self, sp: Setpoint, now_s: float, speed_up_mps: float) -> Setpoint | None:
        """Apply PX4's takeoff handling: the climb rate is capped at ``speed_up_mps``, ramped up
        over MPC_TKO_RAMP_T after a takeoff starts from the ground.

        When the cap binds, the vertical axis is handed to the dynamics as a velocity command
        computed with MPC_Z_P; otherwise the setpoint passes unchanged.
        """
        cfg = self.config
        if self.landed and self._takeoff_trigger_at is None:
            self._takeoff_trigger_at = now_s
        limit = speed_up_mps
        if self._takeoff_trigger_at is not None:
            ramp_t = now_s - self._takeoff_trigger_at
            if ramp_t < cfg.takeoff_ramp_s:
                limit = speed_up_mps * ramp_t / cfg.takeoff_ramp_s
            elif not self.landed:
                self._takeoff_trigger_at = None  # takeoff done
        has_pz = sp.p_W is not None and math.isfinite(sp.p_W[2])
        has_vz = sp.v_W is not None and math.isfinite(sp.v_W[2])
        if not has_pz and not has_vz:
            return sp
        v_ff = float(sp.v_W[2]) if has_vz else 0.0
        v_des = cfg.pos_gain_z * (float(sp.p_W[2]) - self._p[2]) + v_ff if has_pz else v_ff
        if v_des <= limit:
            return sp
        p = None if sp.p_W is None else [sp.p_W[0], sp.p_W[1], np.nan]
        v = [np.nan, np.nan, limit] if sp.v_W is None else [sp.v_W[0], sp.v_W[1], limit]
        a = None if sp.a_W is None else [sp.a_W[0], sp.a_W[1], np.nan]
        return Setpoint(p_W=p, v_W=v, a_W=a, yaw_rad=sp.yaw_rad, yaw_rate_radps=sp.yaw_rate_radps)

    def _say(self, severity: Severity, text: str) -> None:
        self.outbox.append(StatusText(severity, text))
