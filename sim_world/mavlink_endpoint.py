"""A simulated vehicle's MAVLink side, speaking to clients as a PX4 SITL instance does.

One :class:`SimVehicleEndpoint` per vehicle i, with PX4 SITL's links:

* offboard API link: binds UDP 14580+i, streams to 14540+i (PX4's "onboard" stream set);
* ground-station link: binds UDP 18570+i, streams to 14550 (PX4's "normal" stream set).

Both send from system id i+1, component 1, start sending to their configured remote port and
then reply to the address they last heard from; both start in MAVLink 1 and switch to
MAVLink 2 once they receive a MAVLink 2 frame (PX4's MAV_PROTO_VER = 0). Commands, setpoints,
parameter and message-interval requests are served on either link; commands and setpoints
addressed to another system or component are ignored and counted, as are malformed datagrams,
refused type masks and unsupported frames, and infinite or absurd values. Nothing received
can raise out of :meth:`poll`. A link follows a new address only when a datagram from there
carries a request it accepts (a command for it with sane parameters, a valid setpoint, a
parameter request or mode change for it), or a heartbeat while its current peer has been
silent for ``_PEER_SILENCE_S`` (a client that connects with ``udpout`` only announces itself
until it hears the vehicle): garbage, frames for other systems, refused requests and
heartbeats of strangers beside a live client do not redirect its telemetry away from that
client, and what is answered to such a sender (e.g. a DENIED ACK) goes to that sender only.

The endpoint does not own the vehicle's dynamics: the host (the world server, or
:class:`sim_world.px4_runner.SimPx4Runner` for tests and benchmarks) calls, once per control step,
``command = endpoint.step(now_s, state, on_ground)`` and steps its dynamics with
``command.setpoint`` and ``command.armed``. ``now_s`` is any monotonic clock in seconds; the
endpoint's sockets are non-blocking and it never sleeps, so one thread can host many.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_frames import (
    LocalFrame,
)
from agent.mavlink_wire import WireCounters
from protocol.config import require
from sim_world.dynamics import QuadrotorState
from sim_world.endpoint_config import (
    NORMAL_RATES_HZ,
    ONBOARD_RATES_HZ,
    STREAMABLE,
    EndpointConfig,
    EndpointCounters,
    LinkAddresses,
)
from sim_world.endpoint_link import COMPONENT_ID, UdpLink
from sim_world.position_target import MAX_POSITION_M, SetpointRejection, parse_position_target
from sim_world.px4_modes import float_param_to_u8, unpack_custom_mode
from sim_world.px4_telemetry import Px4Parameters, TelemetryFrame
from sim_world.px4_vehicle import (
    FORCE_ARM_DISARM_CODE,
    CommandResult,
    Px4Vehicle,
    VehicleCommand,
)

log = logging.getLogger("covis.sim.mavlink")

_PEER_SILENCE_S = 3.0  # a peer not heard for this long may be replaced by a heartbeat from elsewhere

_STREAM_IDS = {getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"): name for name in STREAMABLE}
_AUTOPILOT_VERSION_ID = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION


class SimVehicleEndpoint:
    """The PX4-like MAVLink endpoint of simulated vehicle ``index`` (system id ``index + 1``).

    ``frame``: where the vehicle's local NED origin sits in W (its start position, as PX4 SITL's
    EKF origin). ``start_s``: the boot instant on the clock the host passes as ``now_s``.
    ``addresses`` overrides the SITL port numbering (tests bind ephemeral ports).
    """

    def __init__(self, index: int, config: EndpointConfig | None = None, *, frame: LocalFrame | None = None,
                 start_s: float = 0.0, addresses: LinkAddresses | None = None):
        self.config = config or EndpointConfig()
        self.index = int(index)
        self.system_id = self.index + 1
        require(1 <= self.system_id <= 255, "index", "system id index + 1 must be in 1..255")
        self.frame = frame or LocalFrame()
        self.vehicle = Px4Vehicle(self.config.vehicle, start_s=start_s)
        self.params = Px4Parameters(self.system_id, self.vehicle)
        self.counters = EndpointCounters()
        addr = addresses or LinkAddresses.for_instance(self.index, self.config)
        self.links: list[UdpLink] = [UdpLink("offboard", self.system_id, addr.offboard_local, addr.offboard_remote,
                                         self.config.offboard_rates_hz)]
        if addr.gcs_local is not None:
            self.links.append(UdpLink("gcs", self.system_id, addr.gcs_local, addr.gcs_remote, self.config.gcs_rates_hz))
        self._state: QuadrotorState | None = None
        self._text_id = 0
        self._on_ground = True
        self._now = float(start_s)
        self._handlers: dict[str, Callable] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "HEARTBEAT": lambda link, msg, now: None,
        }

    # --- host API -------------------------------------------------------------------------

    @property
    def offboard_port(self) -> int:
        """The UDP port the offboard API link is bound to."""
        return self.links[0].port

    @property
    def gcs_port(self) -> int | None:
        return self.links[1].port if len(self.links) > 1 else None

    def fileno_list(self) -> list[int]:
        """Socket descriptors, for a host that waits in ``select``."""
        return [link.sock.fileno() for link in self.links]

    def wire_counters(self) -> dict[str, WireCounters]:
        return {link.name: link.codec.counters for link in self.links}

    def step(self, now_s: float, state: QuadrotorState, on_ground: bool) -> VehicleCommand:
        """Receive and handle everything pending, update the vehicle, send what is due, and
        return the command for the dynamics' next step."""
        self.poll(now_s)
        return self.update(now_s, state, on_ground)

    def poll(self, now_s: float, max_datagrams: int = 256) -> int:
        """Handle pending datagrams on all links (non-blocking). Returns how many were read."""
        self._now = now_s
        n = 0
        for link in self.links:
            for data, addr in link.receive(max_datagrams):
                n += 1
                self.handle_datagram(link, data, addr, now_s)
            link.flush(self.counters)
        return n

    def handle_datagram(self, link: UdpLink, data: bytes, addr: tuple[str, int], now_s: float) -> bool:
        """Handle one datagram that arrived on ``link`` from ``addr`` (poll's work for each one; also
        for fuzzers that feed datagrams without sockets). True if a request in it was accepted."""
        if not self.vehicle.booted(now_s):
            self.counters.before_boot += 1
            return False
        stranger = addr != link.remote
        if stranger:
            link.flush(self.counters)  # what is queued belongs to the current peer
        accepted = heartbeat = False
        for msg in link.codec.decode_datagram(data):
            if msg._msgbuf[0] == 0xFD:
                link.v2 = True
            if not stranger:
                link.heard_s = now_s
            heartbeat |= msg.get_type() == "HEARTBEAT"
            handler = self._handlers.get(msg.get_type())
            if handler is None:
                self.counters.ignored_messages += 1
                continue
            try:
                accepted |= bool(handler(link, msg, now_s))
            except Exception:  # a message a handler chokes on is dropped, never fatal to the host
                self.counters.handler_errors += 1
                log.exception("vehicle %d: handling %s failed", self.system_id, msg.get_type())
        # PX4 answers whoever it last heard from on this link: a sender of an accepted request,
        # or of a heartbeat while the current peer is silent (a client that only announces
        # itself, as a ``udpout`` one does before it has heard the vehicle, must be found).
        silent = link.heard_s is None or now_s - link.heard_s > _PEER_SILENCE_S
        if stranger and (accepted or (heartbeat and silent)):
            link.remote = addr
            link.heard_s = now_s
        elif stranger:
            link.flush(self.counters, to=addr)  # answers to a refused sender go to it alone
        return accepted

    def update(self, now_s: float, state: QuadrotorState, on_ground: bool) -> VehicleCommand:
        """Update the vehicle with its true state, stream due telemetry, return the dynamics command."""
        self._now = now_s
        self._state = state
        self._on_ground = bool(on_ground)
        veh = self.vehicle
        veh.update(now_s, state.p_W, state.v_W, state.yaw_rad, on_ground)
        texts = veh.drain_outbox()
        if veh.booted(now_s):
            telemetry = self._telemetry(now_s)
            for link in self.links:
                for text in texts:
                    self._queue_statustext(link, int(text.severity), text.text)
                for msg_id in link.due(now_s):
                    msg = telemetry.message(_STREAM_IDS[msg_id])
                    if msg is not None:
                        link.queue(msg)
                link.flush(self.counters)
        return veh.command(now_s)

    def close(self) -> None:
        for link in self.links:
            link.close()

    def _queue_statustext(self, link: UdpLink, severity: int, text: str) -> None:
        """STATUSTEXT carries 50 characters; longer texts go in chunks sharing an id, as PX4 sends
        them (the last chunk is shorter than 50, so receivers know the text is complete)."""
        data = text.encode()[:50 * 255]
        if len(data) <= 50:
            link.queue(link.codec.mav.statustext_encode(severity, data, 0, 0))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            link.queue(link.codec.mav.statustext_encode(severity, chunk, self._text_id, seq))

    # --- handlers ---------------------------------------------------------------------------

    def _targets_us(self, target_system: int, target_component: int) -> bool:
        ok = target_system in (0, self.system_id) and target_component in (0, COMPONENT_ID)
        if not ok:
            self.counters.wrong_target += 1
        return ok

    def _telemetry(self, now_s: float) -> TelemetryFrame:
        s = self._state
        if s is None:
            s = QuadrotorState.at_rest(self.frame.p_W_origin)
        return TelemetryFrame(self.links[0].codec.mav, now_s=now_s, vehicle=self.vehicle, frame=self.frame,
                              origin=self.config.geodetic_origin, p_W=s.p_W, v_W=s.v_W, R_W_B=s.R_W_B,
                              omega_B=s.omega_B, system_id=self.system_id)

    def _ack(self, link: UdpLink, msg, command: int, result: CommandResult) -> None:
        link.queue(link.codec.mav.command_ack_encode(command, int(result), 0, 0, msg.get_srcSystem(),
                                                     msg.get_srcComponent()))

    # Handlers return True when they accepted a request meant for this vehicle (see the module doc).

    def _on_command_long(self, link: UdpLink, msg, now_s: float) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component):
            return False
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return self._command(link, msg, msg.command, params, now_s)

    def _on_command_int(self, link: UdpLink, msg, now_s: float) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component):
            return False
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        return self._command(link, msg, msg.command, params, now_s)

    def _command(self, link: UdpLink, msg, command: int, p: tuple[float, ...], now_s: float) -> bool:
        self.counters.commands += 1
        veh = self.vehicle
        follow_up = None
        if any(math.isinf(x) for x in p):  # NaN means "default" in MAVLink; infinity means nothing
            self.counters.absurd_commands += 1
            self._ack(link, msg, command, CommandResult.DENIED)
            return False
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            action = round(p[0]) if math.isfinite(p[0]) else -1
            forced = math.isfinite(p[1]) and round(p[1]) == FORCE_ARM_DISARM_CODE
            if action == 1:
                result = veh.arm(now_s)  # PX4 runs the checks for external arm requests even if forced
            elif action == 0:
                result = veh.disarm(now_s, forced=forced)
            else:
                result = CommandResult.UNSUPPORTED
        elif command == mavlink2.MAV_CMD_DO_SET_MODE:
            result = veh.set_mode(now_s, float_param_to_u8(p[0]), float_param_to_u8(p[1]), float_param_to_u8(p[2]))
        elif command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            z = self.config.geodetic_origin.z_W_from_amsl(p[6]) if math.isfinite(p[6]) else None
            if z is not None and abs(z) > MAX_POSITION_M:
                self.counters.absurd_commands += 1
                self._ack(link, msg, command, CommandResult.DENIED)
                return False
            else:
                result = veh.takeoff(now_s, z)
        elif command == mavlink2.MAV_CMD_NAV_LAND:
            result = veh.land(now_s)
        elif command == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = veh.return_to_launch(now_s)
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(link, p[0], p[1], now_s)
        elif command == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
            result, follow_up = self._get_interval(link, p[0])
        elif command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            result, follow_up = self._requested_message(link, p[0], now_s)
        elif command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, follow_up = self._requested_message(link, _AUTOPILOT_VERSION_ID, now_s)
        else:
            self.counters.unsupported_commands += 1
            self._ack(link, msg, command, CommandResult.UNSUPPORTED)
            return False
        self._ack(link, msg, command, result)
        if follow_up is not None:
            link.queue(follow_up)
        return result is not CommandResult.UNSUPPORTED  # e.g. arm/disarm with a param1 of neither 0 nor 1

    def _set_interval(self, link: UdpLink, msg_id: float, interval_us: float, now_s: float) -> CommandResult:
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)) or int(msg_id) not in _STREAM_IDS:
            return CommandResult.DENIED
        mid = int(msg_id)
        if interval_us < 0:
            rate = 0.0
        elif interval_us == 0:
            rate = link.default_rate(mid)
        else:
            rate = 1e6 / interval_us
        link.set_rate(mid, rate, now_s)
        return CommandResult.ACCEPTED

    def _get_interval(self, link: UdpLink, msg_id: float):
        if not math.isfinite(msg_id) or int(msg_id) not in _STREAM_IDS:
            return CommandResult.DENIED, None
        interval = link.intervals.get(int(msg_id))
        interval_us = -1 if interval is None else round(interval * 1e6)
        return CommandResult.ACCEPTED, link.codec.mav.message_interval_encode(int(msg_id), interval_us)

    def _requested_message(self, link: UdpLink, msg_id: float, now_s: float):
        if not math.isfinite(msg_id):
            return CommandResult.DENIED, None
        mid = int(msg_id)
        if mid == _AUTOPILOT_VERSION_ID:
            return CommandResult.ACCEPTED, self._telemetry(now_s).message("AUTOPILOT_VERSION")
        if mid in _STREAM_IDS:
            msg = self._telemetry(now_s).message(_STREAM_IDS[mid])
            if msg is None:  # e.g. HOME_POSITION before home is set
                return CommandResult.TEMPORARILY_REJECTED, None
            return CommandResult.ACCEPTED, msg
        return CommandResult.DENIED, None

    def _on_position_target(self, link: UdpLink, msg, now_s: float) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component):
            return False
        R = self._state.R_W_B if self._state is not None else np.eye(3)
        try:
            sp = parse_position_target(msg, self.frame, R)
        except SetpointRejection as rej:
            if rej.reason == "frame":
                self.counters.unsupported_frame += 1
            else:
                self.counters.bad_type_mask += 1
            return False
        self.counters.setpoints += 1
        self.vehicle.offboard_setpoint(now_s, sp)
        return True

    def _on_set_mode(self, link: UdpLink, msg, now_s: float) -> bool:
        if msg.target_system != self.system_id:
            self.counters.wrong_target += 1
            return False
        main, sub = unpack_custom_mode(msg.custom_mode)
        result = self.vehicle.set_mode(now_s, int(msg.base_mode) & 0xFF, main, sub)
        self._ack(link, msg, mavlink2.MAV_CMD_DO_SET_MODE, result)
        return True

    def _param_value(self, link: UdpLink, i: int) -> None:
        name, value, ptype = self.params.wire_value(i)
        link.queue(link.codec.mav.param_value_encode(name.encode(), value, ptype, len(self.params), i))

    def _on_param_request_list(self, link: UdpLink, msg, now_s: float) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component):
            return False
        for i in range(len(self.params)):
            self._param_value(link, i)
        return True

    def _on_param_request_read(self, link: UdpLink, msg, now_s: float) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component):
            return False
        i = msg.param_index if msg.param_index >= 0 else self.params.index_of(_param_name(msg.param_id))
        if i is None or not 0 <= i < len(self.params):
            self.counters.ignored_messages += 1
            return False
        self._param_value(link, i)
        return True

    def _on_param_set(self, link: UdpLink, msg, now_s: float) -> bool:
        if not self._targets_us(msg.target_system, msg.target_component):
            return False
        name = _param_name(msg.param_id)
        i = self.params.index_of(name)
        if i is None:
            self.counters.ignored_messages += 1
            return False
        accepted = self.params.set_from_wire(name, msg.param_value, msg.param_type)
        if not accepted:
            self.counters.bad_params += 1
        self._param_value(link, i)  # the value now in force, accepted or not
        return accepted

    def _on_timesync(self, link: UdpLink, msg, now_s: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our boot-relative time in ns
            now_ns = int((now_s - self.vehicle.start_s) * 1e9)
            link.queue(link.codec.mav.timesync_encode(now_ns, msg.ts1))


def _param_name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return str(param_id).rstrip("\x00")


__all__ = [
    "NORMAL_RATES_HZ",
    "ONBOARD_RATES_HZ",
    "STREAMABLE",
    "EndpointConfig",
    "EndpointCounters",
    "LinkAddresses",
    "SimVehicleEndpoint",
]
