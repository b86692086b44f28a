"""The world's ground-station reader: vehicle poses from the MAVLink stream on UDP 14550.

For runs on real PX4 SITL (``covis launch --px4``) the world does not simulate the vehicles'
dynamics; it takes each vehicle's pose from what the autopilots send to the ground-station
port, told apart by system id, and builds the VIO outputs from it. The simulated endpoints
(:mod:`sim_world.mavlink_endpoint`) feed the same port, so this path runs in tests too.

PX4's ground-station link streams LOCAL_POSITION_NED at only 1 Hz, so on first hearing a
vehicle the reader asks for higher rates with MAV_CMD_SET_MESSAGE_INTERVAL (resent until
acknowledged), and it sends a GCS heartbeat to every vehicle it knows at 1 Hz. On SITL the
"true" pose is PX4's estimate, which tracks the simulator's truth to centimetres.

Non-blocking: the world server calls :meth:`GroundStationReader.poll` from its loop.
Positions and attitudes are returned in W (ENU/FLU) through each vehicle's
:class:`~agent.mavlink_frames.LocalFrame`.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from agent.geometry import quat_xyzw_from_matrix, so3_exp
from agent.mavlink_frames import LocalFrame, attitude_from_ned, position_from_ned, vector_from_ned
from agent.mavlink_wire import MavlinkCodec, WireCounters
from protocol.config import require


@dataclass(frozen=True)
class GcsReaderConfig:
    """``listen_host:listen_port`` to bind (PX4 SITL sends to 14550); ``source_system`` /
    ``source_component`` of the reader (a GCS: 255 / 190); ``request_rates_hz``: message rates
    asked of every vehicle (empty: none); ``request_retry_s`` between unacknowledged requests,
    at most ``request_attempts`` times; ``stale_after_s``: a vehicle without a pose newer than
    this is reported stale."""

    listen_host: str = "0.0.0.0"
    listen_port: int = 14550
    source_system: int = 255
    source_component: int = 190
    request_rates_hz: tuple[tuple[str, float], ...] = (("LOCAL_POSITION_NED", 50.0), ("ATTITUDE_QUATERNION", 50.0))
    request_retry_s: float = 1.0
    request_attempts: int = 10
    stale_after_s: float = 0.5

    def __post_init__(self):
        require(0 <= self.listen_port <= 65535, "listen_port", "must be a UDP port (0-65535)")
        require(1 <= self.source_system <= 255, "source_system", "must be in 1..255")
        require(self.request_retry_s > 0, "request_retry_s", "must be positive")
        require(self.request_attempts >= 0, "request_attempts", "must be non-negative")
        require(self.stale_after_s > 0, "stale_after_s", "must be positive")
        for msg, rate in self.request_rates_hz:
            require(hasattr(mavlink2, f"MAVLINK_MSG_ID_{msg}"), "request_rates_hz", f"unknown message {msg!r}")
            require(rate > 0, "request_rates_hz", f"rate of {msg} must be positive")


@dataclass(frozen=True)
class VehiclePose:
    """The latest pose of one vehicle in W. Stamps are reader-clock seconds of reception."""

    system_id: int
    p_W: np.ndarray
    v_W: np.ndarray
    position_stamp_s: float
    R_W_B: np.ndarray
    q_xyzw: np.ndarray
    omega_B: np.ndarray
    attitude_stamp_s: float
    armed: bool
    mode: str

    @property
    def T_W_B(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R_W_B
        T[:3, 3] = self.p_W
        return T

    def predict(self, t_s: float, *, max_horizon_s: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
        """``(p_W, R_W_B)`` extrapolated to ``t_s`` with the velocity and body rates (at most
        ``max_horizon_s`` ahead), to sample 30-50 Hz telemetry at camera times."""
        dt_p = float(np.clip(t_s - self.position_stamp_s, 0.0, max_horizon_s))
        dt_R = float(np.clip(t_s - self.attitude_stamp_s, 0.0, max_horizon_s))
        return self.p_W + self.v_W * dt_p, self.R_W_B @ so3_exp(self.omega_B * dt_R)


@dataclass
class _Vehicle:
    address: tuple[str, int]
    armed: bool = False
    mode: str = "UNKNOWN"
    p_W: np.ndarray | None = None
    v_W: np.ndarray | None = None
    p_t: float = -math.inf
    R_W_B: np.ndarray | None = None
    omega_B: np.ndarray | None = None
    R_t: float = -math.inf
    pending: list[int] = field(default_factory=list)  # message ids whose rate request is not acknowledged
    next_try: float = -math.inf  # of pending[0], requested one at a time (an ACK does not name the message)
    attempts: int = 0


class GroundStationReader:
    """Listen on the ground-station port and keep the latest pose of every system that talks.

    ``frames`` gives each system id's local frame in W (a mapping, or a function of the system
    id); systems without one are taken as L = W.
    """

    def __init__(self, config: GcsReaderConfig | None = None, *,
                 frames: Mapping[int, LocalFrame] | Callable[[int], LocalFrame] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.config = cfg = config or GcsReaderConfig()
        self._frames = frames or {}
        self._clock = clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setblocking(False)
        self.sock.bind((cfg.listen_host, cfg.listen_port))
        self.codec = MavlinkCodec(cfg.source_system, cfg.source_component)
        self.vehicles: dict[int, _Vehicle] = {}
        self.requests_sent = 0
        self.ignored_messages = 0
        self._next_heartbeat = -math.inf

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    @property
    def wire_counters(self) -> WireCounters:
        return self.codec.counters

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def systems(self) -> list[int]:
        """System ids heard so far, sorted."""
        return sorted(self.vehicles)

    def frame(self, system_id: int) -> LocalFrame:
        frames = self._frames
        if callable(frames):
            return frames(system_id)
        return frames.get(system_id, _IDENTITY)

    def pose(self, system_id: int) -> VehiclePose | None:
        """The latest pose of ``system_id``, or None before both position and attitude arrived."""
        v = self.vehicles.get(system_id)
        if v is None or v.p_W is None or v.R_W_B is None:
            return None
        return VehiclePose(system_id, v.p_W, v.v_W, v.p_t, v.R_W_B, quat_xyzw_from_matrix(v.R_W_B), v.omega_B, v.R_t,
                           v.armed, v.mode)

    def pose_source(self, system_id: int) -> GcsPoseSource:
        """A :class:`sim_world.server.PoseSource` for one vehicle (poll the reader in a server hook)."""
        return GcsPoseSource(self, system_id)

    def is_stale(self, system_id: int, now_s: float | None = None) -> bool:
        v = self.vehicles.get(system_id)
        now = self._clock() if now_s is None else now_s
        return v is None or now - min(v.p_t, v.R_t) > self.config.stale_after_s

    def poll(self, max_datagrams: int = 1024) -> int:
        """Read every pending datagram, send due requests and heartbeats. Returns datagrams read."""
        n = 0
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            n += 1
            now = self._clock()
            for msg in self.codec.decode_datagram(data):
                try:
                    self._handle(msg, addr, now)
                except Exception:  # never let one message stop the world server
                    self.ignored_messages += 1
        self._send_due(self._clock())
        return n

    def _handle(self, msg, addr: tuple[str, int], now: float) -> None:
        sysid = msg.get_srcSystem()
        kind = msg.get_type()
        v = self.vehicles.get(sysid)
        if v is None:
            if kind != "HEARTBEAT" or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                self.ignored_messages += 1
                return  # only autopilots announce a vehicle
            v = self.vehicles[sysid] = _Vehicle(addr)
            v.pending = [getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name, _ in self.config.request_rates_hz]
        v.address = addr
        if msg.get_srcComponent() != 1:
            return
        if kind == "HEARTBEAT":
            v.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            v.mode = mavutil.interpret_px4_mode(msg.base_mode, msg.custom_mode)
        elif kind == "LOCAL_POSITION_NED":
            pv = np.array([msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz])
            if not np.all(np.isfinite(pv)):
                self.ignored_messages += 1
                return
            frame = self.frame(sysid)
            v.p_W = position_from_ned(frame, pv[:3])
            v.v_W = vector_from_ned(frame, pv[3:])
            v.p_t = now
        elif kind == "ATTITUDE_QUATERNION":
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
            if np.all(np.isfinite(q)) and np.all(np.isfinite(rates)) and np.linalg.norm(q) > 0.5:
                v.R_W_B = attitude_from_ned(self.frame(sysid), q)
                v.omega_B = np.array([msg.rollspeed, -msg.pitchspeed, -msg.yawspeed])
                v.R_t = now
        elif kind == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            if v.pending and v.attempts > 0 and getattr(msg, "target_system", 0) in (0, self.config.source_system):
                if msg.result != mavlink2.MAV_RESULT_TEMPORARILY_REJECTED:
                    v.pending.pop(0)  # done (or refused for good): on to the next request
                    v.next_try, v.attempts = now, 0

    def _send_due(self, now: float) -> None:
        cfg = self.config
        rates = {getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"): rate for name, rate in cfg.request_rates_hz}
        heartbeat = now >= self._next_heartbeat
        if heartbeat:
            self._next_heartbeat = now + 1.0
        for sysid, v in self.vehicles.items():
            out = []
            if heartbeat:
                out.append(self.codec.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                           mavlink2.MAV_STATE_ACTIVE, 3))
            if v.pending and now >= v.next_try:
                if v.attempts >= cfg.request_attempts:
                    v.pending.pop(0)
                    v.next_try, v.attempts = now, 0
                else:
                    msg_id = v.pending[0]
                    out.append(self.codec.mav.command_long_encode(sysid, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                                  min(v.attempts, 255), msg_id, 1e6 / rates[msg_id],
                                                                  0, 0, 0, 0, 0))
                    v.next_try = now + cfg.request_retry_s
                    v.attempts += 1
                    self.requests_sent += 1
            if out:
                try:
                    self.sock.sendto(b"".join(self.codec.pack(m) for m in out), v.address)
                except OSError:
                    pass


class GcsPoseSource:
    """One vehicle's true state from a :class:`GroundStationReader`, extrapolated to the reader's
    clock at the time of the call (the world server's own clock may differ). None while the
    vehicle is unknown or its pose is stale."""

    def __init__(self, reader: GroundStationReader, system_id: int):
        self.reader = reader
        self.system_id = system_id

    def true_state(self, now_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        pose = self.reader.pose(self.system_id)
        if pose is None or self.reader.is_stale(self.system_id):
            return None
        p_W, R_W_B = pose.predict(self.reader._clock())
        T = np.eye(4)
        T[:3, :3] = R_W_B
        T[:3, 3] = p_W
        return T, pose.v_W.copy()


_IDENTITY = LocalFrame()
