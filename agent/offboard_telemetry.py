"""What :class:`agent.offboard_client.OffboardClient` hears: datagrams, the vehicle's address,
telemetry applied to its view of the vehicle, and the link's health.

Each datagram is decoded, checked to come from the vehicle's address (a listening client follows
the vehicle to a new address after ``PEER_SILENCE_S`` of silence; anyone else is a stranger,
counted and ignored), and each frame of the target system is applied under the client's lock:
heartbeats (armed, mode, link up), position, attitude, landed state, PX4's pre-arm bit, home,
command acknowledgements and status texts (long texts reassembled from their chunks). Telemetry
that cannot be a vehicle's state (non-finite, beyond ``MAX_POSITION_M`` / ``MAX_SPEED_MPS`` /
``MAX_RATE_RADPS``, a quaternion far from unit length) is counted and dropped. The link is lost
when the heartbeat stops for ``link_timeout_s``, or, once telemetry streams fast, when nothing
comes for ``stream_timeout_s``. NED and FRD stop here: :mod:`agent.mavlink_frames` maps them to
W (ENU) and FLU.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_frames import attitude_one_from_ned, position_from_ned, vector_from_ned
from agent.mavlink_link import MavlinkTransport
from agent.offboard_types import ClientPhase, EventKind

log = logging.getLogger("covis.offboard")

_ARMED_FLAG = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
_PREARM_BIT = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
MAX_POSITION_M = 1e5  # telemetry beyond 100 km of the local origin is corrupt, not a position
MAX_SPEED_MPS = 1e3
MAX_RATE_RADPS = 100.0  # body rates beyond this (16 turns a second) are corrupt
# The phases in which the vehicle flies (or is about to fly) offboard under this client: a link
# loss in them arms the reclaim policy.
OFFBOARD_PHASES = (ClientPhase.TAKEOFF, ClientPhase.TRACKING, ClientPhase.SET_OFFBOARD, ClientPhase.ARMING,
                   ClientPhase.OVERRIDDEN)
PEER_SILENCE_S = 0.5  # PX4 streams telemetry at >= 30 Hz: half a second of silence means it is gone
STREAM_FRAMES = 8  # telemetry frames within stream_timeout_s that make silence mean a lost link


class TelemetryIntake:
    """Mixin of :class:`agent.offboard_client.OffboardClient` (its state; see there): the
    incoming side."""

    def handle_datagram(self, data: bytes, addr: tuple[str, int] | None) -> None:
        """Decode and apply one datagram (or stream chunk) that arrived from ``addr``: the I/O
        thread's work for each read. Fuzzers may call it from one other thread on a started
        client that receives nothing else (the codec is not thread-safe)."""
        transport = self._transport
        msgs = self._codec.decode_datagram(data) if transport.udp else self._codec.feed_stream(data)
        if not msgs:
            return
        now = self._clock()
        if not self._from_vehicle(transport, addr, msgs, now):
            self._count_foreign(msgs)
            return
        with self._changed:
            for msg in msgs:
                try:
                    if self._handle(msg, now) and transport.listening:
                        transport.peer = addr  # the vehicle's address: answer it only
                        self._peer_heard_t = now
                except Exception:  # a message the handlers choke on is dropped, never fatal
                    self.counters.internal_errors += 1
                    log.exception("offboard client: handling %s failed", msg.get_type())
            self._changed.notify_all()

    def _from_vehicle(self, transport: MavlinkTransport, addr, msgs: list, now: float) -> bool:
        """Whether a datagram's frames come from the vehicle's address (see the module doc)."""
        peer = transport.peer
        if addr is None or peer is None or addr == peer:
            if addr is not None and peer is not None:
                self._peer_heard_t = now
            return True
        if not transport.listening or now - self._peer_heard_t < PEER_SILENCE_S:
            return False
        cfg = self.config
        if not any(m.get_srcSystem() == cfg.target_system and m.get_srcComponent() == cfg.target_component
                   for m in msgs):
            return False
        # The vehicle's link restarted elsewhere (any of its frames will do: waiting for its 1 Hz
        # heartbeat could outlast PX4's offboard-loss timeout). A link that went away and came back.
        with self._changed:
            transport.peer = addr
            self._peer_heard_t = now
            if self._link_ok:  # (a silence may have reported the loss already)
                self.counters.link_losses += 1
                if self._phase in OFFBOARD_PHASES:
                    self._link_lost_since_offboard = True
            self._event(EventKind.LINK_RESTORED, now, f"vehicle now at {addr[0]}:{addr[1]} (was {peer[0]}:{peer[1]})")
        return True

    def _count_foreign(self, msgs: list) -> None:
        """A datagram from a stranger's address: counted, and its frames by what else is wrong with
        them; never applied."""
        c = self.counters
        c.foreign_address += 1
        for msg in msgs:
            if msg.get_srcSystem() != self.config.target_system:
                c.wrong_system += 1
            elif _unusable(msg.get_type(), msg):
                c.bad_values += 1

    # --- telemetry (I/O thread, lock held) ----------------------------------------------------

    def _handle(self, msg, now: float) -> bool:
        """Apply one message; True if it is the target autopilot's heartbeat."""
        cfg = self.config
        if msg.get_srcSystem() != cfg.target_system:
            self.counters.wrong_system += 1
            return False
        kind = msg.get_type()
        if _unusable(kind, msg):
            self.counters.bad_values += 1
            return False
        if msg.get_srcComponent() == cfg.target_component:
            self._rx_t = now
            if kind != "HEARTBEAT":
                self._telemetry_t.append(now)
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != cfg.target_component or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return False  # another component of the vehicle (camera, gimbal, ...)
            first = self._hb_t is None
            self._hb_t = now
            if not self._link_ok:
                self._link_ok = True
                if first:
                    self._event(EventKind.CONNECTED, now, f"heartbeat of system {cfg.target_system}")
                    if msg.autopilot != mavlink2.MAV_AUTOPILOT_PX4:
                        log.warning("system %d is not a PX4 autopilot (MAV_AUTOPILOT %d)", cfg.target_system,
                                    msg.autopilot)
                    self._request_rates()
                else:
                    self._event(EventKind.LINK_RESTORED, now, "heartbeat back")
            self._armed = bool(msg.base_mode & _ARMED_FLAG)
            self._custom_mode = int(msg.custom_mode)
            self._mode = mavutil.interpret_px4_mode(msg.base_mode, msg.custom_mode)
            return True
        elif kind == "LOCAL_POSITION_NED":
            pv = np.array([msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz])
            self._p = position_from_ned(self.frame, pv[:3])
            self._v = vector_from_ned(self.frame, pv[3:])
            self._p_t = now
        elif kind == "ATTITUDE_QUATERNION":
            self._R, self._q = attitude_one_from_ned(self.frame, msg.q1, msg.q2, msg.q3, msg.q4)
            self._w = np.array([msg.rollspeed, -msg.pitchspeed, -msg.yawspeed])  # FRD -> FLU rates
            self._R_t = now
        elif kind == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
        elif kind == "SYS_STATUS":
            if msg.onboard_control_sensors_present & _PREARM_BIT:
                self._prearm = bool(msg.onboard_control_sensors_health & _PREARM_BIT)
        elif kind == "HOME_POSITION":
            self._home = position_from_ned(self.frame, np.array([msg.x, msg.y, msg.z]))
        elif kind == "COMMAND_ACK":
            self._commands.on_ack(msg, now)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
            chunk_id = getattr(msg, "id", 0)
            if chunk_id:  # a long text in 50-character chunks: the last one is shorter
                parts = self._text_chunks.setdefault(chunk_id, [])
                parts.append(text)
                if len(text) == 50 and len(parts) < 255:
                    if len(self._text_chunks) > 16:
                        self._text_chunks.pop(next(iter(self._text_chunks)))
                    return False
                text = "".join(self._text_chunks.pop(chunk_id))
            self.statustexts.append((now, int(msg.severity), text))
            log.info("vehicle %d: %s", cfg.target_system, text)
            self._event(EventKind.STATUSTEXT, now, text)
        return False

    def _request_rates(self) -> None:
        for name, rate in self.config.telemetry_rates_hz:
            msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")
            interval_us = 1e6 / rate if rate > 0 else -1.0  # -1: stop sending it
            self._queue_command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us), lambda r: None)

    # --- the link's health (I/O thread, lock held) ---------------------------------------------

    def _check_link(self, now: float) -> None:
        if not self._link_ok or self._hb_t is None:
            return
        cfg = self.config
        if now - self._hb_t > cfg.link_timeout_s:
            why = f"no heartbeat for {now - self._hb_t:.1f} s"
        elif self._streaming() and now - self._rx_t > cfg.stream_timeout_s:
            why = f"nothing heard for {now - self._rx_t:.1f} s"
        else:
            return
        self._link_ok = False
        self._telemetry_t.clear()  # the restored link's own telemetry arms the silence rule again
        self.counters.link_losses += 1
        if self._phase in OFFBOARD_PHASES:
            self._link_lost_since_offboard = True
        self._event(EventKind.LINK_LOST, now, f"{why}; still streaming")

    def _streaming(self) -> bool:
        """Whether the vehicle streams telemetry fast enough for silence to mean a lost link: the
        client asks for a stream of at least ``STREAM_FRAMES`` frames per ``stream_timeout_s``
        (or asks for no rates: PX4's onboard link streams fast by itself), and the last
        ``STREAM_FRAMES`` frames did arrive within it. A link whose telemetry is set to a few
        messages a second (a thin radio) keeps the heartbeat rule alone; so does one whose
        streams have not come since it was restored, and PX4's default rates before our slower
        requests take effect cannot arm it."""
        t = self._telemetry_t
        return self._asked_fast and len(t) == t.maxlen and t[-1] - t[0] < self.config.stream_timeout_s


def _unusable(kind: str, msg) -> bool:
    """Telemetry whose values cannot be a vehicle's state (NaN, infinite, absurd, no rotation)."""
    if kind == "LOCAL_POSITION_NED":
        p, v = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
        return not (all(math.isfinite(x) and abs(x) <= MAX_POSITION_M for x in p) and
                    all(math.isfinite(x) and abs(x) <= MAX_SPEED_MPS for x in v))
    if kind == "ATTITUDE_QUATERNION":
        q = (msg.q1, msg.q2, msg.q3, msg.q4)
        rates = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        return not (all(math.isfinite(x) for x in q) and all(math.isfinite(w) and abs(w) <= MAX_RATE_RADPS
                                                                for w in rates)
                    and 0.25 < math.fsum(x * x for x in q) < 4.0)
    if kind == "HOME_POSITION":
        return not all(math.isfinite(x) and abs(x) <= MAX_POSITION_M for x in (msg.x, msg.y, msg.z))
    return False
