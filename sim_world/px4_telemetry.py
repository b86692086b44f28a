"""What a simulated PX4 says about itself: telemetry messages and its parameter table.

:class:`TelemetryFrame` turns one snapshot of the simulated vehicle (true state in W plus the
commander's status) into the MAVLink messages PX4 streams: HEARTBEAT, SYS_STATUS,
EXTENDED_SYS_STATE, LOCAL_POSITION_NED, ATTITUDE(_QUATERNION), GLOBAL_POSITION_INT, GPS_RAW_INT,
HOME_POSITION, AUTOPILOT_VERSION. Positions are given in the vehicle's local NED frame (origin
where it booted) and, for the global messages, on a flat-earth projection around a geodetic
origin of the world (PX4 SITL's default home in Zurich unless configured).

:class:`Px4Parameters` is the small parameter set a client may read or set, with PX4's types;
integers travel byte for byte in PARAM_VALUE's float field, as PX4 sends them
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_frames import LocalFrame, attitude_to_ned, position_to_ned, vector_to_ned
from sim_world.px4_modes import heartbeat_base_mode
from sim_world.px4_vehicle import Px4Vehicle, Px4VehicleConfig

EARTH_RADIUS_M = 6_371_000.0

# SYS_STATUS sensors PX4 SITL reports present and enabled; they turn healthy once pre-arm
# passes. GPS healthy is what MAVSDK's is_global_position_ok / is_local_position_ok read, and
# PREARM_CHECK (bit 28) is its is_armable. No RC receiver: the simulator has none.
_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
)
_HEALTHY_AT_BOOT = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
)
PREARM_CHECK_BIT = mavlink2.MAV_SYS_STATUS_PREARM_CHECK

CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
# PX4 v1.16.0, development build: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_DEV.
FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 0


@dataclass(frozen=True)
class GeodeticOrigin:
    """Latitude/longitude (deg) and altitude AMSL (m) of the world origin. Default: PX4 SITL home."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def to_global(self, p_W: np.ndarray) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of a world ENU point (flat-earth, exact at the origin)."""
        lat = self.lat_deg + math.degrees(float(p_W[1]) / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(float(p_W[0]) / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_m + float(p_W[2])

    def z_W_from_amsl(self, alt_m: float) -> float:
        return float(alt_m) - self.alt_m


class TelemetryFrame:
    """The messages describing one instant of one vehicle, built lazily and shared by all links."""

    def __init__(self, mav, *, now_s: float, vehicle: Px4Vehicle, frame: LocalFrame, origin: GeodeticOrigin,
                 p_W, v_W, R_W_B, omega_B, system_id: int):
        self._mav = mav
        self.vehicle = vehicle
        self.now_s = now_s
        self.time_boot_ms = max(0, int((now_s - vehicle.start_s) * 1000.0)) & 0xFFFFFFFF
        self.frame = frame
        self.origin = origin
        self.p_W = np.asarray(p_W, dtype=float)
        self.v_W = np.asarray(v_W, dtype=float)
        self.R_W_B = np.asarray(R_W_B, dtype=float)
        self.omega_B = np.asarray(omega_B, dtype=float)
        self.system_id = system_id
        self.position_valid = vehicle.prearm_ok(now_s)
        self._cache: dict[str, object] = {}

    def message(self, name: str):
        """The message of that name (e.g. ``"LOCAL_POSITION_NED"``), or None if there is none now."""
        if name not in self._cache:
            self._cache[name] = getattr(self, "_" + name.lower())()
        return self._cache[name]

    # -- helpers
    def _ned(self):
        if "_ned" not in self._cache:
            p = position_to_ned(self.frame, self.p_W)
            v = vector_to_ned(self.frame, self.v_W)
            q = attitude_to_ned(self.frame, self.R_W_B)
            w_frd = self.omega_B * np.array([1.0, -1.0, -1.0])  # FLU -> FRD body rates
            self._cache["_ned"] = (p, v, q, w_frd)
        return self._cache["_ned"]

    # -- messages
    def _heartbeat(self):
        veh = self.vehicle
        if not veh.prearm_ok(self.now_s):
            status = mavlink2.MAV_STATE_BOOT
        elif veh.failsafe is not None:
            status = mavlink2.MAV_STATE_CRITICAL
        elif veh.armed:
            status = mavlink2.MAV_STATE_ACTIVE
        else:
            status = mavlink2.MAV_STATE_STANDBY
        mode = veh.reported_mode
        return self._mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                          heartbeat_base_mode(mode, veh.armed), mode.custom_mode, status, 3)

    def _sys_status(self):
        health = _HEALTHY_AT_BOOT
        if self.position_valid:
            health = _SENSORS | PREARM_CHECK_BIT
        present = _SENSORS | PREARM_CHECK_BIT
        return self._mav.sys_status_encode(present, present, health, 250, 16200, -1, 100, 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self):
        return self._mav.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, int(self.vehicle.landed_state()))

    def _local_position_ned(self):
        if not self.position_valid:
            return None
        p, v, _, _ = self._ned()
        return self._mav.local_position_ned_encode(self.time_boot_ms, *map(float, p), *map(float, v))

    def _attitude_quaternion(self):
        _, _, q, w = self._ned()
        return self._mav.attitude_quaternion_encode(self.time_boot_ms, *map(float, q), *map(float, w), [0.0] * 4)

    def _attitude(self):
        _, _, q, w = self._ned()
        qw, qx, qy, qz = (float(c) for c in q)
        roll = math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (qw * qy - qz * qx))))
        yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        return self._mav.attitude_encode(self.time_boot_ms, roll, pitch, yaw, *map(float, w))

    def _global(self):
        lat, lon, alt = self.origin.to_global(self.p_W)
        return round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0)

    def _global_position_int(self):
        if not self.position_valid:
            return None
        lat, lon, alt_mm = self._global()
        _, v, _, _ = self._ned()
        home = self.vehicle.home_W
        rel_mm = round(float(self.p_W[2] - (home[2] if home is not None else self.p_W[2])) * 1000.0)
        yaw_ned = math.degrees(math.atan2(self.R_W_B[0, 0], self.R_W_B[1, 0])) % 360.0  # heading from north
        vx, vy, vz = (round(float(c) * 100.0) for c in v)
        return self._mav.global_position_int_encode(self.time_boot_ms, lat, lon, alt_mm, rel_mm, vx, vy, vz,
                                                    int(yaw_ned * 100.0) % 36000)

    def _gps_raw_int(self):
        time_usec = int(self.time_boot_ms) * 1000
        if not self.position_valid:
            return self._mav.gps_raw_int_encode(time_usec, mavlink2.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535,
                                                65535, 65535, 0)
        lat, lon, alt_mm = self._global()
        speed = float(np.hypot(self.v_W[0], self.v_W[1]))
        cog = (math.degrees(math.atan2(self.v_W[0], self.v_W[1])) % 360.0) if speed > 0.2 else 0.0
        return self._mav.gps_raw_int_encode(time_usec, mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt_mm, 70, 100,
                                            int(speed * 100.0), int(cog * 100.0) % 36000, 12, alt_mm, 400, 600,
                                            200, 0, 0)

    def _home_position(self):
        home = self.vehicle.home_W
        if home is None:
            return None
        lat, lon, alt = self.origin.to_global(home)
        x, y, z = (float(c) for c in position_to_ned(self.frame, home))
        return self._mav.home_position_encode(round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0),
                                              x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                              int(self.time_boot_ms) * 1000)

    def _autopilot_version(self):
        uid = 0x5349_4D00_0000_0000 | self.system_id  # "SIM" + system id
        return self._mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, b"covis\0\0\0",
                                                  [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)


# --- parameters ---------------------------------------------------------------------------

_INT32 = mavlink2.MAV_PARAM_TYPE_INT32
_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True)
class ParamSpec:
    """One PX4 parameter: its MAVLink type, and the Px4VehicleConfig field it drives (if any)."""

    name: str
    param_type: int
    default: float
    config_field: str | None = None


def param_table(system_id: int, config: Px4VehicleConfig) -> tuple[ParamSpec, ...]:
    """The parameters the simulated vehicle exposes, in PX4's alphabetical order."""
    c = config
    specs = [
        ParamSpec("COM_DISARM_LAND", _REAL32, c.disarm_land_delay_s, "disarm_land_delay_s"),
        ParamSpec("COM_DISARM_PRFLT", _REAL32, c.disarm_preflight_s, "disarm_preflight_s"),
        ParamSpec("COM_OBL_RC_ACT", _INT32, c.offboard_loss_action, "offboard_loss_action"),
        ParamSpec("COM_OF_LOSS_T", _REAL32, c.offboard_loss_timeout_s, "offboard_loss_timeout_s"),
        ParamSpec("COM_RC_IN_MODE", _INT32, 1),
        ParamSpec("COM_SPOOLUP_TIME", _REAL32, c.spoolup_time_s, "spoolup_time_s"),
        ParamSpec("MAV_COMP_ID", _INT32, 1),
        ParamSpec("MAV_PROTO_VER", _INT32, 0),
        ParamSpec("MAV_SYS_ID", _INT32, system_id),
        ParamSpec("MAV_TYPE", _INT32, mavlink2.MAV_TYPE_QUADROTOR),
        ParamSpec("MIS_TAKEOFF_ALT", _REAL32, c.takeoff_altitude_m, "takeoff_altitude_m"),
        ParamSpec("MPC_LAND_SPEED", _REAL32, c.land_speed_mps, "land_speed_mps"),
        ParamSpec("MPC_TKO_RAMP_T", _REAL32, c.takeoff_ramp_s, "takeoff_ramp_s"),
        ParamSpec("MPC_TKO_SPEED", _REAL32, c.takeoff_speed_mps, "takeoff_speed_mps"),
        ParamSpec("MPC_XY_CRUISE", _REAL32, c.cruise_speed_mps, "cruise_speed_mps"),
        ParamSpec("MPC_XY_VEL_MAX", _REAL32, 12.0),
        ParamSpec("MPC_Z_P", _REAL32, c.pos_gain_z, "pos_gain_z"),
        ParamSpec("MPC_Z_VEL_MAX_DN", _REAL32, 1.5),
        ParamSpec("MPC_Z_VEL_MAX_UP", _REAL32, c.max_speed_up_mps, "max_speed_up_mps"),
        ParamSpec("NAV_DLL_ACT", _INT32, 0),
        ParamSpec("NAV_MC_ALT_RAD", _REAL32, c.takeoff_acceptance_m, "takeoff_acceptance_m"),
        ParamSpec("NAV_RCL_ACT", _INT32, 2),
        ParamSpec("SYS_AUTOSTART", _INT32, 10040),  # SIH quadcopter X
    ]
    return tuple(sorted(specs, key=lambda s: s.name))


def int_to_param_float(value: int) -> float:
    """The float whose four bytes are the int32 ``value`` (PX4's byte-wise parameter encoding)."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def param_float_to_int(value: float) -> int:
    """Inverse of :func:`int_to_param_float`."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


class Px4Parameters:
    """A vehicle's parameter values; settable ones update its :class:`Px4VehicleConfig`."""

    def __init__(self, system_id: int, vehicle: Px4Vehicle):
        self._vehicle = vehicle
        self.specs = param_table(system_id, vehicle.config)
        self._index = {s.name: i for i, s in enumerate(self.specs)}
        self._values = {s.name: s.default for s in self.specs}

    def __len__(self) -> int:
        return len(self.specs)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def wire_value(self, i: int) -> tuple[str, float, int]:
        """(name, value as sent in PARAM_VALUE.param_value, MAV_PARAM_TYPE) of parameter ``i``."""
        spec = self.specs[i]
        value = self._values[spec.name]
        if spec.param_type == _INT32:
            return spec.name, int_to_param_float(int(value)), spec.param_type
        return spec.name, float(value), spec.param_type

    def set_from_wire(self, name: str, wire_value: float, param_type: int) -> bool:
        """Apply a PARAM_SET; False (and nothing changes) if the name, type or value is not valid."""
        i = self._index.get(name)
        if i is None:
            return False
        spec = self.specs[i]
        if param_type != spec.param_type:
            return False
        value: float = param_float_to_int(wire_value) if spec.param_type == _INT32 else float(wire_value)
        if not math.isfinite(value):
            return False
        if spec.config_field is not None:
            current = self._vehicle.config
            try:
                new_value = int(value) if isinstance(getattr(current, spec.config_field), int) else float(value)
                self._vehicle.config = dataclasses.replace(current, **{spec.config_field: new_value})
            except ValueError:  # ConfigError: the new value violates the config's constraints
                return False
        self._values[name] = value
        return True
