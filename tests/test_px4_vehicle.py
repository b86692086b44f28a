"""The simulated PX4 commander, flown in simulated time on sim_world's quadrotor dynamics.

Each rule below is one observed on PX4 SITL (../shared/reference/px4-offboard.md) or read in
PX4's Commander source; the flights run the real dynamics, lockstep, faster than real time.
"""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from sim_world.dynamics import Quadrotor, QuadrotorParams, Setpoint
from sim_world.px4_modes import (
    FlightMode,
    SetModeOutcome,
    float_param_to_u8,
    heartbeat_base_mode,
    mode_from_custom,
    mode_from_set_mode_request,
    pack_custom_mode,
    unpack_custom_mode,
)
from sim_world.px4_vehicle import CommandResult, LandedState, Px4Vehicle, Px4VehicleConfig

FAST = Px4VehicleConfig(boot_time_s=0.0, prearm_delay_s=0.1)
CUSTOM = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
OFFBOARD = (CUSTOM, 6, 0)
HOLD = (CUSTOM, 4, 3)


class Flight:
    """One vehicle: commander + dynamics stepped at 50 Hz, with an optional setpoint stream."""

    DT = 0.02

    def __init__(self, config: Px4VehicleConfig = FAST, start_xy=(0.0, 0.0)):
        self.quad = Quadrotor.resting(QuadrotorParams(), start_xy)
        self.veh = Px4Vehicle(config, start_s=0.0)
        self.t = 0.0
        self.stream = None  # t -> Setpoint, sent every step while set
        self.texts: list[tuple[float, str]] = []
        self.modes: list[tuple[float, FlightMode]] = []
        self.step()

    @property
    def p(self):
        return self.quad.state.p_W

    def step(self):
        s = self.quad.state
        if self.stream is not None:
            self.veh.offboard_setpoint(self.t, self.stream(self.t))
        self.veh.update(self.t, s.p_W, s.v_W, s.yaw_rad, self.quad.on_ground)
        self.texts += [(self.t, m.text) for m in self.veh.drain_outbox()]
        if not self.modes or self.modes[-1][1] is not self.veh.reported_mode:
            self.modes.append((self.t, self.veh.reported_mode))
        cmd = self.veh.command(self.t)
        self.quad.step(self.DT, cmd.setpoint, cmd.armed)
        self.t += self.DT

    def run(self, duration_s: float, until=None) -> float | None:
        """Step for ``duration_s``; with ``until``, stop early when it holds and return the time."""
        end = self.t + duration_s
        while self.t < end:
            self.step()
            if until is not None and until(self):
                return self.t
        return None

    @property
    def last_text(self) -> str:
        """The newest STATUSTEXT, including those of requests made since the last step."""
        self.texts += [(self.t, m.text) for m in self.veh.drain_outbox()]
        return self.texts[-1][1]

    def text_time(self, text: str) -> float | None:
        return next((t for t, x in self.texts if x == text), None)

    def hover_in_offboard(self, z_m: float = 2.0) -> None:
        self.stream = lambda t: Setpoint(p_W=[0.0, 0.0, z_m], yaw_rad=0.0)
        self.run(1.0)
        assert self.veh.set_mode(self.t, *OFFBOARD) is CommandResult.ACCEPTED
        assert self.veh.arm(self.t) is CommandResult.ACCEPTED
        assert self.run(15.0, until=lambda f: abs(f.p[2] - z_m) < 0.05 and abs(f.quad.state.v_W[2]) < 0.05)


# --- mode encoding ----------------------------------------------------------------------------


def test_custom_mode_encoding_matches_pymavlinks_px4_table():
    assert FlightMode.OFFBOARD.custom_mode == 393216
    names = {"OFFBOARD": FlightMode.OFFBOARD, "POSCTL": FlightMode.POSCTL, "ALTCTL": FlightMode.ALTCTL,
             "MANUAL": FlightMode.MANUAL, "STABILIZED": FlightMode.STABILIZED, "ACRO": FlightMode.ACRO,
             "LOITER": FlightMode.AUTO_LOITER, "MISSION": FlightMode.AUTO_MISSION, "RTL": FlightMode.AUTO_RTL,
             "LAND": FlightMode.AUTO_LAND, "TAKEOFF": FlightMode.AUTO_TAKEOFF,
             "FOLLOWME": FlightMode.AUTO_FOLLOW_TARGET}
    for name, mode in names.items():
        base, main, sub = mavutil.px4_map[name]
        assert (mode.main, mode.sub) == (main, sub), name
        assert heartbeat_base_mode(mode, armed=False) == base, name
        assert heartbeat_base_mode(mode, armed=True) == base | 128, name
        assert mavutil.interpret_px4_mode(base, mode.custom_mode) == name
        assert mode_from_custom(mode.custom_mode) is mode
    assert unpack_custom_mode(pack_custom_mode(4, 6)) == (4, 6)
    assert mode_from_custom(pack_custom_mode(9, 0)) is None


def test_set_mode_request_mapping_follows_px4_commander():
    assert mode_from_set_mode_request(*OFFBOARD) == (SetModeOutcome.MODE, FlightMode.OFFBOARD)
    assert mode_from_set_mode_request(CUSTOM, 4, 0) == (SetModeOutcome.MODE, FlightMode.AUTO_MISSION)
    assert mode_from_set_mode_request(CUSTOM, 4, 7)[0] is SetModeOutcome.UNSUPPORTED_AUTO  # RTGS
    assert mode_from_set_mode_request(CUSTOM, 0, 0)[0] is SetModeOutcome.NO_CHANGE
    assert mode_from_set_mode_request(CUSTOM, 8, 0)[0] is SetModeOutcome.NO_CHANGE  # RATTITUDE
    assert mode_from_set_mode_request(4, 0, 0) == (SetModeOutcome.MODE, FlightMode.AUTO_MISSION)  # AUTO flag
    assert mode_from_set_mode_request(64 | 8, 0, 0) == (SetModeOutcome.MODE, FlightMode.POSCTL)
    # The packed value sent in param2 by mistake truncates to main mode 0: nothing happens.
    assert float_param_to_u8(float(FlightMode.OFFBOARD.custom_mode)) == 0
    assert float_param_to_u8(math.nan) == 0


# --- boot and arming --------------------------------------------------------------------------


def test_arming_refused_until_prearm_checks_pass():
    f = Flight(Px4VehicleConfig())  # the observed 4 s pre-arm delay
    assert f.veh.reported_mode is FlightMode.AUTO_LOITER
    f.run(1.0)
    assert f.veh.booted(f.t) and not f.veh.prearm_ok(f.t)
    assert f.veh.arm(f.t) is CommandResult.TEMPORARILY_REJECTED
    assert f.last_text == "Arming denied: Resolve system health failures first"
    assert f.veh.home_W is None
    f.run(3.1)
    assert f.veh.prearm_ok(f.t) and f.veh.home_W is not None
    assert f.veh.arm(f.t) is CommandResult.ACCEPTED and f.veh.armed


def test_offboard_accepted_disarmed_but_arming_needs_the_stream():
    f = Flight()
    f.run(0.5)
    assert f.veh.set_mode(f.t, *OFFBOARD) is CommandResult.ACCEPTED
    assert f.veh.reported_mode is FlightMode.OFFBOARD
    assert f.veh.arm(f.t) is CommandResult.TEMPORARILY_REJECTED
    assert f.last_text == "Arming denied: Resolve system health failures first"
    f.stream = lambda t: Setpoint(p_W=[0.0, 0.0, 0.05])
    f.run(0.3)
    assert f.veh.arm(f.t) is CommandResult.ACCEPTED
    # An old stream is no stream: COM_OF_LOSS_T (1 s) after the last setpoint it counts as lost.
    f.stream = None
    last = f.t - f.DT
    assert f.veh.stream_alive(last + 0.99) and not f.veh.stream_alive(last + 1.001)


def test_offboard_takeoff_from_the_ground_like_sitl():
    """Armed in OFFBOARD with a setpoint 2 m up: spool-up, takeoff ramp, climb, hold."""
    f = Flight()
    f.stream = lambda t: Setpoint(p_W=[0.0, 0.0, 2.05], yaw_rad=math.pi / 2)
    f.run(1.0)
    f.veh.set_mode(f.t, *OFFBOARD)
    t_arm = f.t
    assert f.veh.arm(f.t) is CommandResult.ACCEPTED
    f.run(1.0)
    assert f.quad.on_ground and f.veh.landed  # motors spool up first (COM_SPOOLUP_TIME)
    t_reach = f.run(10.0, until=lambda f: abs(f.p[2] - 2.05) < 0.2)
    takeoff = f.text_time("Takeoff detected") - t_arm
    assert 1.0 < takeoff < 3.0  # observed ~1.5 s
    assert 2.0 < t_reach - t_arm < 8.0  # observed 6.5-7.5 s on SITL (the dynamics decide)
    f.run(5.0)
    assert abs(f.p[2] - 2.05) < 0.25 and f.veh.landed_state() is LandedState.IN_AIR


def test_switch_to_offboard_in_flight_needs_a_stream():
    f = Flight()
    f.run(0.5)
    assert f.veh.arm(f.t) is CommandResult.ACCEPTED
    assert f.veh.takeoff(f.t) is CommandResult.ACCEPTED
    assert f.veh.landed_state() is LandedState.ON_GROUND
    assert f.run(5.0, until=lambda f: not f.veh.landed)
    assert f.veh.landed_state() is LandedState.TAKEOFF
    assert f.run(15.0, until=lambda f: f.veh.reported_mode is FlightMode.AUTO_LOITER)
    f.run(5.0)
    assert f.p[2] == pytest.approx(0.05 + 2.5, abs=0.1)  # MIS_TAKEOFF_ALT above home
    assert f.veh.set_mode(f.t, *OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    assert f.last_text == "Switching to Offboard is currently not available"
    assert f.veh.reported_mode is FlightMode.AUTO_LOITER
    f.stream = lambda t: Setpoint(p_W=[1.0, 0.0, 2.0])
    f.run(0.2)
    assert f.veh.set_mode(f.t, *OFFBOARD) is CommandResult.ACCEPTED
    f.run(6.0)
    assert f.p[0] == pytest.approx(1.0, abs=0.1) and f.p[2] == pytest.approx(2.0, abs=0.1)


def test_failsafe_when_the_stream_stops():
    f = Flight()
    f.hover_in_offboard(2.0)
    f.stream = None
    t_stop = f.t - f.DT  # the last setpoint
    f.run(1.2)
    t_fs = f.text_time("Failsafe activated")
    assert t_fs is not None and 1.0 <= t_fs - t_stop <= 1.0 + 2 * f.DT  # COM_OF_LOSS_T
    assert f.veh.reported_mode is FlightMode.POSCTL  # COM_OBL_RC_ACT 0
    assert f.veh.landed_state() is LandedState.LANDING
    t_landed = f.run(20.0, until=lambda f: f.text_time("Landing detected") is not None)
    assert t_landed is not None and 4.0 < t_landed - t_fs < 12.0  # observed about 8 s from 2 m
    f.run(2.5)
    assert f.text_time("Disarmed by landing") - t_landed == pytest.approx(2.0, abs=2 * f.DT)
    assert not f.veh.armed and f.quad.on_ground
    # Observed: after the fail-safe landing the heartbeat shows the user's OFFBOARD again.
    assert f.veh.reported_mode is FlightMode.OFFBOARD
    assert abs(f.p[0]) < 0.1 and abs(f.p[1]) < 0.1  # it landed where it was


def test_failsafe_ends_when_the_user_selects_offboard_again():
    f = Flight()
    f.hover_in_offboard(2.0)
    f.stream = None
    f.run(2.0)
    assert f.veh.reported_mode is FlightMode.POSCTL and f.p[2] < 1.8
    f.stream = lambda t: Setpoint(p_W=[0.0, 0.0, 2.0])
    f.run(0.1)
    assert f.veh.reported_mode is FlightMode.POSCTL  # no automatic return to OFFBOARD
    assert f.veh.set_mode(f.t, *OFFBOARD) is CommandResult.ACCEPTED
    f.run(6.0)
    assert f.veh.failsafe is None and f.p[2] == pytest.approx(2.0, abs=0.1)


@pytest.mark.parametrize(("action", "mode"), [(5, FlightMode.AUTO_LOITER), (4, FlightMode.AUTO_LAND),
                                              (3, FlightMode.AUTO_RTL), (7, None)])
def test_offboard_loss_actions(action, mode):
    f = Flight(Px4VehicleConfig(boot_time_s=0.0, prearm_delay_s=0.1, offboard_loss_action=action))
    f.stream = lambda t: Setpoint(p_W=[4.0, 3.0, 2.0])
    f.run(1.0)
    f.veh.set_mode(f.t, *OFFBOARD)
    f.veh.arm(f.t)
    f.run(10.0)
    f.stream = None
    f.run(1.5)
    if mode is None:  # COM_OBL_RC_ACT 7: disarm
        assert not f.veh.armed and f.last_text == "Disarmed by failsafe"
        return
    assert f.veh.reported_mode is mode
    f.run(25.0)
    if action == 5:  # hold position
        assert f.veh.armed and f.p == pytest.approx([4.0, 3.0, 2.0], abs=0.1)
    elif action == 4:  # land in place
        assert not f.veh.armed and f.p[:2] == pytest.approx([4.0, 3.0], abs=0.15)
    else:  # return to home (the start point), then land
        assert not f.veh.armed and f.p[:2] == pytest.approx([0.0, 0.0], abs=0.3)


# --- landing and auto-disarm ---------------------------------------------------------------------


def test_land_command_then_disarm_by_landing():
    f = Flight()
    f.hover_in_offboard(2.55)
    assert f.veh.land(f.t) is CommandResult.ACCEPTED
    t_land = f.t
    assert f.last_text == "Landing at current position"
    f.run(1.0)
    assert f.veh.landed_state() is LandedState.LANDING
    t_detected = f.run(20.0, until=lambda f: f.veh.landed)
    assert t_detected is not None and 6.0 < t_detected - t_land < 12.0  # observed 8-10 s
    assert f.veh.armed and f.veh.landed_state() is LandedState.ON_GROUND
    t_disarm = f.run(3.0, until=lambda f: not f.veh.armed)
    assert t_disarm - t_detected == pytest.approx(2.0, abs=2 * f.DT)  # COM_DISARM_LAND
    assert f.last_text == "Disarmed by landing"


def test_preflight_auto_disarm_after_ten_seconds():
    f = Flight()
    f.run(0.5)
    t_arm = f.t
    assert f.veh.arm(f.t) is CommandResult.ACCEPTED  # in AUTO.LOITER, never taking off
    t = f.run(12.0, until=lambda f: not f.veh.armed)
    assert t - t_arm == pytest.approx(10.0, abs=2 * f.DT)  # COM_DISARM_PRFLT
    assert f.last_text == "Disarmed by auto preflight disarming"
    assert f.quad.on_ground


def test_disarm_in_the_air_needs_force():
    f = Flight()
    f.hover_in_offboard(1.5)
    assert f.veh.disarm(f.t) is CommandResult.TEMPORARILY_REJECTED
    assert f.last_text == "Disarming denied: not landed"
    assert f.veh.disarm(f.t, forced=True) is CommandResult.ACCEPTED and not f.veh.armed
    f.run(2.0)
    assert f.quad.on_ground and f.veh.landed  # it fell


# --- modes that cannot run --------------------------------------------------------------------------


def test_modes_that_cannot_run_armed():
    f = Flight()
    f.hover_in_offboard(1.5)
    for main, sub, label in ((3, 0, "Position"), (1, 0, "Manual"), (4, 4, "Mission")):
        assert f.veh.set_mode(f.t, CUSTOM, main, sub) is CommandResult.TEMPORARILY_REJECTED
        assert f.last_text == f"Switching to {label} is currently not available"
        assert f.veh.reported_mode is FlightMode.OFFBOARD
    assert f.veh.set_mode(f.t, CUSTOM, 0, 0) is CommandResult.ACCEPTED  # no such mode: nothing changes
    assert f.veh.reported_mode is FlightMode.OFFBOARD
    assert f.veh.set_mode(f.t, CUSTOM, 4, 7) is CommandResult.TEMPORARILY_REJECTED
    assert f.last_text == "Unsupported auto mode"
    assert f.veh.set_mode(f.t, *HOLD) is CommandResult.ACCEPTED
    assert f.veh.reported_mode is FlightMode.AUTO_LOITER
    p = f.p.copy()
    f.run(3.0)
    assert f.p == pytest.approx(p, abs=0.1)


def test_stick_modes_selectable_disarmed_but_not_armable():
    f = Flight()
    f.run(0.5)
    assert f.veh.set_mode(f.t, CUSTOM, 3, 0) is CommandResult.ACCEPTED
    assert f.veh.reported_mode is FlightMode.POSCTL
    assert f.veh.arm(f.t) is CommandResult.TEMPORARILY_REJECTED
