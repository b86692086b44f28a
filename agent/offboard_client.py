"""The agent's PX4 offboard client: connect, stream setpoints at 50 Hz, take off, track, land.

It works unchanged against real PX4 (SITL or hardware) and against the simulated vehicles of
``sim_world``: it uses only what PX4 documents and does (see ``docs/mavlink.md``).

Threading. One I/O thread per client owns the link: it reads telemetry, sends a heartbeat at
1 Hz and a SET_POSITION_TARGET_LOCAL_NED at ``setpoint_rate_hz`` on an absolute schedule, and
runs the handshake and flight phases as a non-blocking state machine, so nothing the owner does
can stall the stream. The owner (e.g. the agent's asyncio loop) talks to it through
thread-safe, non-blocking calls: :meth:`OffboardClient.fly`, :meth:`~OffboardClient.land`,
:meth:`~OffboardClient.set_setpoint` (a slot) or a ``provider`` callback that the I/O thread
samples at each tick (best: the trajectory is evaluated at the exact send time), and reads
:meth:`~OffboardClient.telemetry` snapshots (world frame W, ENU/FLU). Waiting helpers exist
for threads and for asyncio.

Phases (:class:`ClientPhase`): DISCONNECTED -> IDLE (heartbeat of the target system seen) ->
PRESTREAM (hold setpoints for ``prestream_s``, as PX4 needs the stream before OFFBOARD) ->
SET_OFFBOARD (DO_SET_MODE, ACK checked, retried) -> ARMING (waits for PX4's pre-arm bit, ACK
checked, retried on TEMPORARILY_REJECTED) -> TAKEOFF (offboard climb to ``takeoff_altitude_m``)
-> TRACKING (the provider's or slot's setpoints) -> LANDING (MAV_CMD_NAV_LAND, until PX4
disarms) -> LANDED. If the vehicle leaves OFFBOARD on its own it is OVERRIDDEN: the client
keeps streaming but does not fight a pilot or a fail-safe, except right after a link loss it
noticed itself (:class:`ReclaimPolicy`). A link without heartbeat for ``link_timeout_s``, or
silent for ``stream_timeout_s`` after telemetry had been streaming, is reported lost (restored
by the next heartbeat, which tells the vehicle's mode) and the client keeps streaming and
listening; FAILED means a command was refused for good (the reason is in the events).

Bad input. Datagrams that do not parse, frames from other systems, telemetry with non-finite
or absurd values (beyond ``MAX_POSITION_M`` / ``MAX_SPEED_MPS`` / ``MAX_RATE_RADPS`` of
:mod:`agent.offboard_telemetry`, or a
quaternion far from unit length) are ignored and counted
(:class:`ClientCounters`, :class:`~agent.mavlink_wire.WireCounters`). On UDP the client listens
only to its vehicle's address once it knows it (the source of the target's heartbeat, or the
``udpout`` destination): datagrams from anywhere else are dropped and counted as
``foreign_address``, so a stranger on the network cannot feed it telemetry (this guards against
strangers, it is no authentication: MAVLink 2 signing is). A listening client moves to a new
address when a frame of the target system arrives from there while the known one has been
silent for ``PEER_SILENCE_S`` (the vehicle, or its simulator, restarted on another port); a move
counts as a link loss and restoration, so the reclaim policy applies to what the vehicle did
in between.

NED exists only in :mod:`agent.mavlink_frames`; here everything is W (ENU) through a
:class:`~agent.mavlink_frames.LocalFrame` that places PX4's local origin in W.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import select
import threading
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_frames import (
    MAV_FRAME_LOCAL_NED,
    LocalFrame,
    TrackingSetpoint,
    setpoint_to_ned,
)
from agent.mavlink_link import CommandSender, MavlinkTransport
from agent.mavlink_wire import MavlinkCodec, WireCounters
from agent.offboard_phases import FlightPhases
from agent.offboard_telemetry import STREAM_FRAMES, TelemetryIntake
from agent.offboard_types import (
    ClientCounters,
    ClientEvent,
    ClientPhase,
    EventKind,
    OffboardClientConfig,
    ReclaimPolicy,
    SetpointProvider,
    VehicleTelemetry,
)

log = logging.getLogger("covis.offboard")



class OffboardClient(TelemetryIntake, FlightPhases):
    """Fly one PX4 vehicle in offboard mode from world-frame setpoints (see the module doc)."""

    def __init__(self, config: OffboardClientConfig | None = None, *, provider: SetpointProvider | None = None,
                 frame: LocalFrame | None = None, on_event: Callable[[ClientEvent], None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.config = cfg = config or OffboardClientConfig()
        self.frame = frame or LocalFrame(cfg.local_origin_W, cfg.local_yaw_rad)
        self._provider = provider
        self._on_event = on_event
        self._clock = clock
        self._codec = MavlinkCodec(cfg.source_system, cfg.source_component)
        self.counters = ClientCounters()
        self.events: collections.deque[ClientEvent] = collections.deque(maxlen=200)
        self.statustexts: collections.deque[tuple[float, int, str]] = collections.deque(maxlen=50)
        self._text_chunks: dict[int, list[str]] = {}
        # Setpoint send instants (s), for timing statistics: the last 8192 (164 s at 50 Hz), so a
        # long flight's memory stays flat.
        self.send_times = collections.deque(maxlen=8192)
        self._lock = threading.RLock()  # re-entrant: providers and event callbacks may call back in
        self._changed = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._transport: MavlinkTransport | None = None
        self._t0 = clock()
        # requests from the owner (under the lock)
        self._fly_requested = False
        self._fly_requested_at: float | None = None
        self._land_requested = False
        self._slot: tuple[TrackingSetpoint, float] | None = None
        # vehicle state (under the lock)
        self._phase = ClientPhase.DISCONNECTED
        self._phase_t = self._t0
        self._hb_t: float | None = None
        self._rx_t: float | None = None  # last frame of any kind from the target autopilot
        # arrival times of its latest telemetry frames (not heartbeats) since the link was last lost
        self._telemetry_t: collections.deque[float] = collections.deque(maxlen=STREAM_FRAMES)
        window, rates = cfg.stream_timeout_s, cfg.telemetry_rates_hz
        self._asked_fast = window > 0 and (not rates or any(r * window >= STREAM_FRAMES for _, r in rates))
        self._peer_heard_t = -math.inf  # last datagram with a valid frame from the vehicle's address
        self._link_ok = False
        self._link_lost_since_offboard = False
        self._armed = False
        self._custom_mode = 0
        self._mode = "UNKNOWN"
        self._landed_state = 0
        self._prearm: bool | None = None
        self._p: np.ndarray | None = None
        self._v: np.ndarray | None = None
        self._p_t: float | None = None
        self._R: np.ndarray | None = None
        self._q: np.ndarray | None = None
        self._w: np.ndarray | None = None
        self._R_t: float | None = None
        self._home: np.ndarray | None = None
        # flight-phase memory (I/O thread only)
        self._commands = CommandSender(self._send_command_long, source_system=cfg.source_system,
                                       timeout_s=cfg.command_timeout_s, retries=cfg.command_retries,
                                       rejected_retry_s=cfg.rejected_retry_s)
        self._hold: TrackingSetpoint | None = None
        self._takeoff: tuple[float, np.ndarray, float, float | None] | None = None  # t0, start p, target z, yaw
        self._arm_deadline = math.inf
        self._grace_from = -math.inf
        self._arm_retry_at = -math.inf
        self._resume_phase = ClientPhase.TAKEOFF
        self._land_sent = False
        self._stale = False

    # --- owner API (thread-safe, non-blocking) ---------------------------------------------

    def start(self) -> OffboardClient:
        """Open the link and start the I/O thread."""
        if self._thread is not None:
            return self
        cfg = self.config
        self._transport = MavlinkTransport(cfg.url, baud=cfg.serial_baud, source_system=cfg.source_system,
                                           source_component=cfg.source_component)
        self._thread = threading.Thread(target=self._run, name=f"offboard-{self.config.target_system}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop streaming and close the link. A vehicle still in OFFBOARD will fail safe."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._transport is not None:
            self._transport.close()

    def __enter__(self) -> OffboardClient:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def fly(self) -> None:
        """Start the handshake (stream, OFFBOARD, arm) and take off as soon as connected."""
        with self._lock:
            self._fly_requested = True
            self._land_requested = False

    def land(self) -> None:
        """Land where the vehicle is (MAV_CMD_NAV_LAND) and finish when PX4 has disarmed."""
        with self._lock:
            self._land_requested = True

    def set_setpoint(self, setpoint: TrackingSetpoint | None) -> None:
        """Put the setpoint to stream while TRACKING (replaces the previous one; None clears)."""
        with self._lock:
            self._slot = None if setpoint is None else (setpoint, self._clock())

    def set_provider(self, provider: SetpointProvider | None) -> None:
        with self._lock:
            self._provider = provider

    @property
    def phase(self) -> ClientPhase:
        with self._lock:
            return self._phase

    def now(self) -> float:
        """The client clock (s), the time base of providers and telemetry stamps."""
        return self._clock()

    def telemetry(self) -> VehicleTelemetry:
        with self._lock:
            now = self._clock()
            return VehicleTelemetry(
                stamp_s=now, link_ok=self._link_ok, heartbeat_age_s=None if self._hb_t is None else now - self._hb_t,
                armed=self._armed, mode=self._mode, custom_mode=self._custom_mode, landed_state=self._landed_state,
                prearm_ok=self._prearm, p_W=self._p, v_W=self._v, position_stamp_s=self._p_t, R_W_B=self._R,
                q_xyzw=self._q, omega_B=self._w, attitude_stamp_s=self._R_t, home_W=self._home)

    def wire_counters(self) -> WireCounters:
        return self._codec.counters

    @property
    def local_port(self) -> int | None:
        """The UDP port the client is bound to (after :meth:`start`; None for other links)."""
        return None if self._transport is None else self._transport.local_port

    def wait_for(self, predicate: Callable[[OffboardClient], bool], timeout_s: float) -> bool:
        """Block the calling thread until ``predicate(client)`` holds (re-checked on every state
        change and at least every 50 ms); False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            with self._changed:
                self._changed.wait(min(remaining, 0.05))
        return True

    def wait_for_phase(self, *phases: ClientPhase, timeout_s: float) -> bool:
        return self.wait_for(lambda c: c.phase in phases, timeout_s)

    async def async_wait_for_phase(self, *phases: ClientPhase, timeout_s: float, poll_s: float = 0.02) -> bool:
        """The asyncio form of :meth:`wait_for_phase` (never blocks the event loop)."""
        deadline = time.monotonic() + timeout_s
        while self.phase not in phases:
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(poll_s)
        return True

    # --- I/O thread -----------------------------------------------------------------------

    def _run(self) -> None:
        cfg = self.config
        period = 1.0 / cfg.setpoint_rate_hz
        hb_period = 1.0 / cfg.heartbeat_rate_hz
        next_tick = self._clock()
        next_hb = next_tick
        while not self._stop.is_set():
            now = self._clock()
            if now >= next_hb:
                self._send(self._codec.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                            mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                            mavlink2.MAV_STATE_ACTIVE, 3))
                self.counters.heartbeats_sent += 1
                next_hb += hb_period
                if next_hb < now:
                    next_hb = now + hb_period
            if now >= next_tick:
                if now - next_tick > period:
                    self.counters.late_ticks += 1
                    next_tick = now
                try:
                    # What arrived while this thread did not run (a busy computer) counts
                    # before the link check, so a stall is not taken for a silent link.
                    self._receive(0.0)
                    self._tick(now)
                except Exception:  # a bug must not stop the stream: log it, count it, keep ticking
                    self.counters.internal_errors += 1
                    log.exception("offboard client tick failed")
                next_tick += period
            wait = min(next_tick, next_hb) - self._clock()
            self._receive(max(wait, 0.0))

    def _receive(self, timeout_s: float) -> None:
        transport = self._transport
        fd = transport.fileno()
        if fd is not None:
            try:
                ready, _, _ = select.select([fd], [], [], timeout_s)
            except (OSError, ValueError):
                ready = []
                time.sleep(timeout_s)
            if not ready:
                return
        else:
            time.sleep(min(timeout_s, 0.002))
        try:
            chunks = transport.read()
        except OSError:
            self.counters.link_errors += 1
            return
        for data, addr in chunks:
            self.handle_datagram(data, addr)

    def _send(self, msg) -> None:
        try:
            self._transport.write(self._codec.pack(msg))
        except OSError:
            self.counters.link_errors += 1

    # --- the tick (I/O thread) ------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        with self._changed:
            self._check_link(now)
            self._step_commands(now)
            self._step_phase(now)
            sp = self._setpoint(now)
            self._changed.notify_all()
        if sp is not None:
            self._send_setpoint(sp, now)

    def _queue_command(self, command: int, params: tuple[float, ...], on_done: Callable[[int | None], None]) -> None:
        self._commands.queue(command, params, on_done)

    def _step_commands(self, now: float) -> None:
        if self._link_ok:  # frozen while the link is down: no resends, no timeouts
            self._commands.step(now)

    def _send_command_long(self, command: int, confirmation: int, params: tuple[float, ...]) -> None:
        cfg = self.config
        self._send(self._codec.mav.command_long_encode(cfg.target_system, cfg.target_component, command,
                                                       confirmation, *params))
        self.counters.commands_sent += 1

    # --- setpoints ------------------------------------------------------------------------------

    def _yaw(self) -> float | None:
        if self._R is None:
            return None
        return float(math.atan2(self._R[1, 0], self._R[0, 0]))

    def _setpoint(self, now: float) -> TrackingSetpoint | None:
        """What to stream now (lock held). None before PRESTREAM and once LANDED or FAILED."""
        phase = self._phase
        if phase in (ClientPhase.DISCONNECTED, ClientPhase.IDLE, ClientPhase.LANDED):
            return None
        if phase is ClientPhase.FAILED and not self._armed:
            return None  # a failure on the ground ends the stream; in the air it holds position
        if phase is ClientPhase.TAKEOFF and self._takeoff is not None:
            t0, p0, target, yaw = self._takeoff
            z = p0[2] + self.config.takeoff_speed_mps * (now - t0)
            if z < target:
                return TrackingSetpoint([p0[0], p0[1], z], v_W=[0.0, 0.0, self.config.takeoff_speed_mps], yaw_rad=yaw)
            return TrackingSetpoint([p0[0], p0[1], target], yaw_rad=yaw)
        if phase is ClientPhase.TRACKING:
            sp = self._tracking_setpoint(now)
            if sp is not None:
                self._hold = TrackingSetpoint(sp.p_W, yaw_rad=sp.yaw_rad)
                return sp
        return self._hold

    def _tracking_setpoint(self, now: float) -> TrackingSetpoint | None:
        provider = self._provider
        if provider is not None:
            try:
                return provider(now)
            except Exception as err:  # the provider is the owner's code: never let it stop the stream
                self.counters.provider_errors += 1
                log.exception("setpoint provider failed: %s", err)
                return None
        if self._slot is None:
            return None
        sp, stamp = self._slot
        if now - stamp > self.config.setpoint_stale_s:
            if not self._stale:
                self._stale = True
                self.counters.stale_holds += 1
            return TrackingSetpoint(sp.p_W, yaw_rad=sp.yaw_rad)
        self._stale = False
        return sp

    def _send_setpoint(self, sp: TrackingSetpoint, now: float) -> None:
        cfg = self.config
        ned = setpoint_to_ned(self.frame, sp)
        boot_ms = int((now - self._t0) * 1000.0) & 0xFFFFFFFF
        self._send(self._codec.mav.set_position_target_local_ned_encode(
            boot_ms, cfg.target_system, cfg.target_component, MAV_FRAME_LOCAL_NED, *ned))
        self.counters.setpoints_sent += 1
        self.send_times.append(now)

    def _event(self, kind: EventKind, now: float, text: str) -> None:
        event = ClientEvent(kind, now, text)
        self.events.append(event)
        if kind is not EventKind.STATUSTEXT:
            log.info("offboard client %d: %s %s", self.config.target_system, kind.value, text)
        if self._on_event is not None:
            try:
                self._on_event(event)
            except Exception:  # the owner's callback must not break the I/O thread
                log.exception("offboard event callback failed")


__all__ = [
    "ClientCounters",
    "ClientEvent",
    "ClientPhase",
    "EventKind",
    "OffboardClient",
    "OffboardClientConfig",
    "ReclaimPolicy",
    "SetpointProvider",
    "VehicleTelemetry",
]
