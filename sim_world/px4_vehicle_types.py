"""The simulated PX4 commander's vocabulary (:mod:`sim_world.px4_vehicle`): command results,
landed states, STATUSTEXT severities, fail-safe actions, the commander's configuration
(PX4's parameters and defaults), what it says and what it commands the vehicle to do."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from protocol.config import require
from sim_world.dynamics import Setpoint
from sim_world.px4_modes import FlightMode

FORCE_ARM_DISARM_CODE = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 magic number


class CommandResult(enum.IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(enum.IntEnum):
    """MAV_SEVERITY of a STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class FailsafeAction(enum.Enum):
    """What the vehicle does while a fail-safe is active."""

    HOLD = "hold"
    LAND = "land"
    RTL = "rtl"
    DISARM = "disarm"


# COM_OBL_RC_ACT -> (mode reported while the fail-safe is active, what is done). Stick modes
# land because the simulator never has stick input (PX4 then falls through to its RC-loss land).
OFFBOARD_LOSS_ACTIONS = {
    0: (FlightMode.POSCTL, FailsafeAction.LAND),
    1: (FlightMode.ALTCTL, FailsafeAction.LAND),
    2: (FlightMode.MANUAL, FailsafeAction.LAND),
    3: (FlightMode.AUTO_RTL, FailsafeAction.RTL),
    4: (FlightMode.AUTO_LAND, FailsafeAction.LAND),
    5: (FlightMode.AUTO_LOITER, FailsafeAction.HOLD),
    6: (FlightMode.AUTO_LOITER, FailsafeAction.DISARM),  # flight termination
    7: (FlightMode.AUTO_LOITER, FailsafeAction.DISARM),
}


@dataclass(frozen=True)
class Px4VehicleConfig:
    """Timing and behaviour of the simulated PX4. Defaults are PX4's (parameter in brackets).

    ``boot_time_s``: start to the first HEARTBEAT (about 1 s on SITL).
    ``prearm_delay_s``: start to pre-arm checks passing and a valid local position (about 4 s).
    ``offboard_loss_timeout_s`` [COM_OF_LOSS_T] and ``offboard_loss_action`` [COM_OBL_RC_ACT, 0-7].
    ``disarm_land_delay_s`` [COM_DISARM_LAND], ``disarm_preflight_s`` [COM_DISARM_PRFLT]
    (<= 0 disables each). ``spoolup_time_s`` [COM_SPOOLUP_TIME], ``takeoff_ramp_s``
    [MPC_TKO_RAMP_T], ``takeoff_speed_mps`` [MPC_TKO_SPEED], ``takeoff_altitude_m``
    [MIS_TAKEOFF_ALT], ``takeoff_acceptance_m`` [NAV_MC_ALT_RAD], ``land_speed_mps``
    [MPC_LAND_SPEED], ``cruise_speed_mps`` [MPC_XY_CRUISE], ``max_speed_up_mps``
    [MPC_Z_VEL_MAX_UP], ``pos_gain_z`` [MPC_Z_P] (for the climb-rate limits applied above the
    dynamics' own position loop).
    Land detector: airborne once ``takeoff_detect_height_m`` above the ground contact point;
    "Landing detected" after ``land_detect_time_s`` of continuous ground contact (PX4 needs low
    thrust and three hysteresis stages; 4.5 s reproduces SITL's 8-10 s from NAV_LAND at 2.5 m).
    """

    boot_time_s: float = 1.0
    prearm_delay_s: float = 4.0
    offboard_loss_timeout_s: float = 1.0
    offboard_loss_action: int = 0
    disarm_land_delay_s: float = 2.0
    disarm_preflight_s: float = 10.0
    spoolup_time_s: float = 1.0
    takeoff_ramp_s: float = 3.0
    takeoff_speed_mps: float = 1.5
    takeoff_altitude_m: float = 2.5
    takeoff_acceptance_m: float = 0.8
    land_speed_mps: float = 0.7
    cruise_speed_mps: float = 5.0
    max_speed_up_mps: float = 3.0
    pos_gain_z: float = 1.0
    takeoff_detect_height_m: float = 0.1
    land_detect_time_s: float = 4.5

    def __post_init__(self):
        for name in ("boot_time_s", "prearm_delay_s", "spoolup_time_s", "takeoff_ramp_s", "land_detect_time_s"):
            require(getattr(self, name) >= 0, name, "must be non-negative")
        require(self.prearm_delay_s >= self.boot_time_s, "prearm_delay_s", "must not precede boot_time_s")
        for name in ("offboard_loss_timeout_s", "takeoff_speed_mps", "takeoff_altitude_m", "takeoff_acceptance_m",
                     "land_speed_mps", "cruise_speed_mps", "max_speed_up_mps", "pos_gain_z",
                     "takeoff_detect_height_m"):
            require(getattr(self, name) > 0, name, "must be positive")
        require(self.offboard_loss_action in OFFBOARD_LOSS_ACTIONS, "offboard_loss_action",
                f"must be one of {sorted(OFFBOARD_LOSS_ACTIONS)} (COM_OBL_RC_ACT)")


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT the vehicle emits."""

    severity: Severity
    text: str


@dataclass(frozen=True)
class VehicleCommand:
    """What the dynamics get for the next step: a setpoint (None = idle or hold) and the motor state."""

    setpoint: Setpoint | None
    armed: bool
