"""The agent process's supervision of its vehicle: when to take off, fly, suspend, land and take
off again. A mixin of :class:`agent.runtime.AgentRuntime` (its state; see there), run on the main
thread before every loop, at least at 20 Hz.

The rules, from the vehicle's owner's point of view (whoever PX4 obeys: OFFBOARD means us), are
in :mod:`agent.runtime`'s module docstring: take off when VIO and depth arrive (unless the vehicle
is armed under another mode: wait until it has landed and disarmed, or for
``_GROUND_ARMED_WAIT_S`` armed on the ground), suspend the core while the vehicle does not follow
our setpoints, land at the goal or at the end, and take off again after an unrequested landing
only when the reclaim policy allows it. Exit codes: 0 landed as asked, 3 a command was refused
for good, 4 the vehicle was landed by someone else.
"""

from __future__ import annotations

import logging
import time

from pymavlink.dialects.v20 import common as mavlink2

from agent.offboard_client import OffboardClient
from agent.offboard_types import ClientPhase, ReclaimPolicy, VehicleTelemetry
from protocol.messages import AgentMode

log = logging.getLogger("covis.agent")

_GROUND_ARMED_WAIT_S = 5.0  # > PX4's default COM_DISARM_LAND (2 s), with margin for its hysteresis


class VehicleSupervision:
    """The vehicle's phases as the agent drives them (mixin of AgentRuntime)."""

    def _vehicle_phases(self, client: OffboardClient) -> int | None:
        """Take off when ready, start planning when airborne, recover, land at the end. An exit
        code ends the run (see the module docstring for the recovery rules)."""
        core, phase, tel = self.core, client.phase, client.telemetry()
        if core.mode is AgentMode.INIT and core.ready_to_fly and phase is ClientPhase.IDLE:
            if self._held_by_another(tel):
                if self._waiting_since is None:
                    self._waiting_since = time.monotonic()
                    where = "on the ground" if tel.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND else "airborne"
                    log.warning("%s: vehicle armed %s in %s: taking off once it has landed and disarmed",
                                self.o.agent, where, tel.mode)
                    self.record.write("phase", mode="waiting", reason=f"vehicle armed {where} in {tel.mode}",
                                      t_ns=time.time_ns())
            else:
                self._launch(client, "start")
        elif core.mode is AgentMode.TAKEOFF and phase is ClientPhase.TRACKING:
            core.airborne(time.time_ns())
            self.record.write("phase", mode="flying", t_ns=time.time_ns())
        self._watch_control(client, tel)
        if core.wants_to_land:
            self._request_land(client, "goal")
        if phase is ClientPhase.LANDED and core.mode is not AgentMode.LANDED:
            core.landed()
            if self._land_requested:
                self.record.write("phase", mode="landed", t_ns=time.time_ns())
                return 0
            # On the ground without having asked: a fail-safe, a pilot, a crash or a restarted simulator.
            events = [e.text for e in client.events][-5:]
            why = self._relaunch_reason(client)
            if why is not None:
                self.relaunches += 1
                log.warning("%s: vehicle came down before the mission ended (%s): taking off again", self.o.agent, why)
                self.record.write("phase", mode="relaunch", reason=why, t_ns=time.time_ns(), events=events)
                core.relaunch()
                self._launch(client, "relaunch")
                return None
            self.record.write("phase", mode="failed", reason="vehicle landed on its own", t_ns=time.time_ns(),
                              events=events)
            return 4
        if phase is ClientPhase.FAILED:
            self.record.write("phase", mode="failed", t_ns=time.time_ns(), events=[e.text for e in client.events][-5:])
            return 3
        return None

    def _held_by_another(self, tel: VehicleTelemetry) -> bool:
        """The vehicle is armed under a mode that is not ours (a fail-safe or a pilot), and the
        policy says not to take it over.

        In the air, or not yet reported, we wait for it to come down. Armed on the ground after a
        fail-safe landing, we wait for its auto-disarm (PX4's COM_DISARM_LAND, 2 s by default):
        arming it again at once would start our take-off on a landing timer that is already
        running, and the autopilot would disarm it mid-spool-up. A vehicle that stays armed on
        the ground for ``_GROUND_ARMED_WAIT_S`` (auto-disarm off) is taken over anyway."""
        if self.o.mavlink.reclaim is ReclaimPolicy.ALWAYS or not tel.armed or tel.mode == "OFFBOARD":
            self._armed_on_ground_since = None
            return False
        if tel.landed_state != mavlink2.MAV_LANDED_STATE_ON_GROUND:
            self._armed_on_ground_since = None
            return True
        now = time.monotonic()
        if self._armed_on_ground_since is None:
            self._armed_on_ground_since = now
        return now - self._armed_on_ground_since < _GROUND_ARMED_WAIT_S

    def _launch(self, client: OffboardClient, why: str) -> None:
        client.fly()
        self.core.takeoff_started(time.time_ns(), self.o.mavlink.takeoff_altitude_m, self.o.mavlink.takeoff_speed_mps)
        self._waiting_since = None
        self._link_losses_at_launch = client.counters.link_losses
        self.record.write("phase", mode="takeoff", reason=why, t_ns=time.time_ns())

    def _relaunch_reason(self, client: OffboardClient) -> str | None:
        """Why the vehicle may be taken up again after an unrequested landing, or None."""
        if self.relaunches >= self.o.config.behaviour.max_relaunches or self.stop.is_set():
            return None
        policy = self.o.mavlink.reclaim
        if policy is ReclaimPolicy.ALWAYS:
            return "reclaim policy always"
        if policy is ReclaimPolicy.AFTER_LINK_LOSS and client.counters.link_losses > self._link_losses_at_launch:
            return "landed after a lost MAVLink link"
        return None

    def _watch_control(self, client: OffboardClient, tel: VehicleTelemetry) -> None:
        """Suspend the core while a flying vehicle does not follow our setpoints; resume after."""
        core = self.core
        if core.mode is not AgentMode.FLYING:
            return
        phase = client.phase
        if not tel.link_ok:
            reason = "link_lost"
        elif phase is ClientPhase.TRACKING:
            reason = None
        else:
            reason = "overridden" if phase is ClientPhase.OVERRIDDEN else phase.value
        if reason is not None and core.suspended != reason:
            core.suspend(reason)
            self.record.write("control", state="suspended", reason=reason, vehicle_mode=tel.mode,
                              vehicle_phase=phase.value, t_ns=time.time_ns())
        elif reason is None and core.suspended is not None:
            core.resume()
            self.record.write("control", state="resumed", vehicle_mode=tel.mode, t_ns=time.time_ns())

    def _request_land(self, client: OffboardClient, reason: str) -> bool:
        """Ask the vehicle to land once; False if it never flew (nothing to land)."""
        if self.core.mode in (AgentMode.INIT,) and client.phase in (ClientPhase.DISCONNECTED, ClientPhase.IDLE):
            return False
        if not self._land_requested:
            self._land_requested = True
            self._landing_since = time.monotonic()
            if self.core.mode is not AgentMode.LANDED:
                self.core.mode = AgentMode.LANDING
            client.land()
            self.record.write("phase", mode="landing", reason=reason, t_ns=time.time_ns())
        return True

    def _landing_timed_out(self, now_mono: float) -> bool:
        return self._landing_since is not None and now_mono - self._landing_since > self.o.land_timeout_s
