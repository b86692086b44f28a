"""The offboard client's vocabulary: its configuration, phases, events, telemetry and counters.

Kept apart from :mod:`agent.offboard_client` so the agent runtime and launchers can build and
validate configurations (``protocol.config.load_config(OffboardClientConfig, ...)``) without
the client's I/O machinery.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_frames import TrackingSetpoint
from protocol.config import require

SetpointProvider = Callable[[float], TrackingSetpoint | None]
"""Called in the I/O thread at each tick with the client clock (s); returns the setpoint to send."""


class ClientPhase(enum.Enum):
    """Where the client is in a flight (see :mod:`agent.offboard_client`)."""

    DISCONNECTED = "disconnected"
    IDLE = "idle"
    PRESTREAM = "prestream"
    SET_OFFBOARD = "set_offboard"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    TRACKING = "tracking"
    LANDING = "landing"
    LANDED = "landed"
    OVERRIDDEN = "overridden"
    FAILED = "failed"


class ReclaimPolicy(enum.Enum):
    """When the client switches the vehicle back to OFFBOARD after it left it.

    ``NEVER``: never (a pilot or fail-safe owns it). ``AFTER_LINK_LOSS``: only when the client
    itself saw the link drop (the vehicle's offboard-loss fail-safe is then the client's fault
    to repair), else as NEVER. ``ALWAYS``: whenever it is not in OFFBOARD (simulation only).
    """

    NEVER = "never"
    AFTER_LINK_LOSS = "after_link_loss"
    ALWAYS = "always"


class EventKind(enum.Enum):
    CONNECTED = "connected"
    LINK_LOST = "link_lost"
    LINK_RESTORED = "link_restored"
    PHASE = "phase"
    COMMAND_FAILED = "command_failed"
    STATUSTEXT = "statustext"
    OVERRIDDEN = "overridden"
    RECLAIM = "reclaim"


@dataclass(frozen=True)
class ClientEvent:
    kind: EventKind
    stamp_s: float
    text: str


@dataclass(frozen=True)
class OffboardClientConfig:
    """How to reach and fly one PX4 vehicle. Defaults follow PX4 SITL instance 0.

    ``url``: pymavlink connection string (``udpin:0.0.0.0:14540``, ``udpout:host:port``,
    ``tcp:host:port``, ``/dev/ttyACM0``); ``serial_baud`` for serial devices.
    ``target_system`` / ``target_component``: the autopilot (PX4 instance i: i+1 / 1).
    ``source_system`` / ``source_component``: this client (255 / 191, an onboard computer).
    ``local_origin_W`` (m, ENU) and ``local_yaw_rad``: where PX4's local NED origin is in the
    world W and how its north is turned (see :class:`~agent.mavlink_frames.LocalFrame`).
    Timing: ``setpoint_rate_hz`` (PX4 needs > 2 Hz), ``heartbeat_rate_hz``, ``link_timeout_s``
    (no vehicle heartbeat -> link lost), ``stream_timeout_s`` (nothing at all from a vehicle that
    was streaming telemetry -> link lost; 0: heartbeats only; see below), ``prestream_s``
    (stream before asking for OFFBOARD), ``command_timeout_s`` per attempt and
    ``command_retries`` resends, ``rejected_retry_s`` between retries of a TEMPORARILY_REJECTED
    command, ``arm_timeout_s`` to keep trying to arm (pre-arm checks may take seconds after
    boot), ``mode_grace_s`` after an accepted mode change before heartbeats are trusted (they
    are 1 Hz), ``setpoint_stale_s`` after which a slot setpoint that was not refreshed is
    replaced by a hold at its position.
    Flight: ``takeoff_altitude_m`` above the start point, climbing at ``takeoff_speed_mps``,
    done within ``takeoff_tolerance_m``. ``telemetry_rates_hz``: SET_MESSAGE_INTERVAL requests
    sent on connection (empty: keep the vehicle's rates); a rate of 0 turns a stream off. By
    default the streams the client reads are set and the ones PX4's onboard link sends but the
    client never reads (ATTITUDE at 100 Hz, GLOBAL_POSITION_INT, GPS_RAW_INT) are turned off:
    less to decode on the companion computer, less to carry on a radio or serial link.

    Why ``stream_timeout_s`` (0.5 s) besides the heartbeat's 3 s: a link that drops both ways
    starves PX4 of setpoints, and after COM_OF_LOSS_T (1 s) its fail-safe takes the vehicle
    down. Told only by the 1 Hz heartbeat, the agent learnt of it 2 s into the descent and had
    spent them replanning from the sinking estimate, down to where nothing was feasible
    (tests/test_faults_e2e.py). PX4 streams LOCAL_POSITION_NED at 30 Hz on the offboard link, so
    half a second without any frame is 15 missed position messages: a lost link, noticed before
    the fail-safe begins. Only fast telemetry arms the rule (8 frames within the timeout, with
    such a stream asked for), so a vehicle that sends heartbeats or slow telemetry alone keeps
    the heartbeat rule only.
    """

    url: str = "udpin:0.0.0.0:14540"
    serial_baud: int = 921600
    target_system: int = 1
    target_component: int = 1
    source_system: int = 255
    source_component: int = 191
    local_origin_W: tuple[float, float, float] = (0.0, 0.0, 0.0)
    local_yaw_rad: float = 0.0
    setpoint_rate_hz: float = 50.0
    heartbeat_rate_hz: float = 1.0
    link_timeout_s: float = 3.0
    stream_timeout_s: float = 0.5
    prestream_s: float = 1.0
    command_timeout_s: float = 0.5
    command_retries: int = 5
    rejected_retry_s: float = 1.0
    arm_timeout_s: float = 20.0
    mode_grace_s: float = 2.5
    setpoint_stale_s: float = 0.5
    takeoff_altitude_m: float = 1.5
    takeoff_speed_mps: float = 1.0
    takeoff_tolerance_m: float = 0.15
    reclaim: ReclaimPolicy = ReclaimPolicy.AFTER_LINK_LOSS
    telemetry_rates_hz: tuple[tuple[str, float], ...] = (
        ("LOCAL_POSITION_NED", 30.0), ("ATTITUDE_QUATERNION", 50.0),
        ("ATTITUDE", 0.0), ("GLOBAL_POSITION_INT", 0.0), ("GPS_RAW_INT", 0.0))

    def __post_init__(self):
        require(bool(self.url), "url", "must not be empty")
        for name in ("target_system", "source_system"):
            require(1 <= getattr(self, name) <= 255, name, "must be in 1..255")
        for name in ("target_component", "source_component"):
            require(0 <= getattr(self, name) <= 255, name, "must be in 0..255")
        require(self.setpoint_rate_hz > 2.0, "setpoint_rate_hz", "must exceed 2 Hz (PX4's offboard minimum)")
        for name in ("heartbeat_rate_hz", "link_timeout_s", "command_timeout_s", "rejected_retry_s", "arm_timeout_s",
                     "setpoint_stale_s", "takeoff_altitude_m", "takeoff_speed_mps", "takeoff_tolerance_m"):
            require(getattr(self, name) > 0, name, "must be positive")
        for name in ("prestream_s", "mode_grace_s", "stream_timeout_s"):
            require(getattr(self, name) >= 0, name, "must be non-negative")
        require(self.command_retries >= 0, "command_retries", "must be non-negative")
        require(len(self.local_origin_W) == 3, "local_origin_W", "must have 3 values")
        for msg, rate in self.telemetry_rates_hz:
            require(hasattr(mavlink2, f"MAVLINK_MSG_ID_{msg}"), "telemetry_rates_hz", f"unknown message {msg!r}")
            require(rate >= 0, "telemetry_rates_hz", f"rate of {msg} must be non-negative (0: off)")


@dataclass(frozen=True)
class VehicleTelemetry:
    """What the client knows about the vehicle, in W (ENU/FLU). Stamps are client-clock seconds;
    None where nothing has arrived yet."""

    stamp_s: float
    link_ok: bool
    heartbeat_age_s: float | None
    armed: bool
    mode: str  # PX4 mode name as pymavlink reports it ("OFFBOARD", "LOITER", "POSCTL", ...)
    custom_mode: int
    landed_state: int  # MAV_LANDED_STATE
    prearm_ok: bool | None  # PX4's MAV_SYS_STATUS_PREARM_CHECK health bit (None: not reported)
    p_W: np.ndarray | None
    v_W: np.ndarray | None
    position_stamp_s: float | None
    R_W_B: np.ndarray | None
    q_xyzw: np.ndarray | None
    omega_B: np.ndarray | None
    attitude_stamp_s: float | None
    home_W: np.ndarray | None


@dataclass
class ClientCounters:
    setpoints_sent: int = 0
    heartbeats_sent: int = 0
    late_ticks: int = 0  # setpoint ticks that started more than one period late
    provider_errors: int = 0
    stale_holds: int = 0  # times a stale slot setpoint was replaced by a hold
    wrong_system: int = 0  # messages from another system (ignored)
    foreign_address: int = 0  # UDP datagrams from another address than the vehicle's (ignored)
    link_losses: int = 0
    commands_sent: int = 0  # including resends
    command_failures: int = 0
    link_errors: int = 0  # OS errors reading or writing the link
    bad_values: int = 0  # telemetry with NaN/inf fields (ignored)
    internal_errors: int = 0  # exceptions caught in the I/O thread (logged; the stream goes on)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)
