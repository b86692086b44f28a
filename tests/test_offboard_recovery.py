"""The offboard client across faults: a vehicle whose link restarts on another port, a vehicle
taken over in the air from its fail-safe, and what the vehicle answers a refused stranger."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
from test_mavlink_support import LOCAL, TEST_VEHICLE, RawPeer, make_runner

from agent.mavlink_frames import TrackingSetpoint
from agent.offboard_client import ClientPhase, EventKind, OffboardClient, OffboardClientConfig
from sim_world.px4_modes import FlightMode

pytestmark = [pytest.mark.network, pytest.mark.slow]


def _client(port: int = 0) -> OffboardClient:
    cfg = OffboardClientConfig(url=f"udpin:{LOCAL}:{port}", local_origin_W=(0.0, 0.0, 0.05), takeoff_altitude_m=1.0)
    return OffboardClient(cfg).start()


def test_the_client_follows_a_vehicle_whose_link_restarted_on_another_port():
    client = _client()
    first = make_runner([client.local_port])
    try:
        first.start()
        assert client.wait_for(lambda c: c.telemetry().link_ok, timeout_s=5.0)
        old_peer = client._transport.peer
        first.stop()
        time.sleep(0.8)  # silent for longer than the client waits before following a move
        second = make_runner([client.local_port])
        with second:
            assert client.wait_for(lambda c: c._transport.peer != old_peer, timeout_s=3.0)
            assert client._transport.peer == (LOCAL, second.endpoints[0].offboard_port)
            assert client.counters.link_losses == 1  # a move is a link that went away and came back
            assert any(e.kind is EventKind.LINK_RESTORED and "now at" in e.text for e in client.events)
            # The new vehicle hears the client: it answers, and the old address is forgotten.
            assert client.wait_for(lambda c: c.telemetry().heartbeat_age_s < 1.5, timeout_s=3.0)
    finally:
        client.close()


def test_fly_takes_over_a_vehicle_in_the_air_without_climbing_again():
    vehicle = replace(TEST_VEHICLE, land_speed_mps=0.3, land_detect_time_s=3.0)
    first = _client()
    port = first.local_port
    runner = make_runner([port], vehicle=vehicle, starts=[(0.0, 0.0)])
    second = None
    try:
        runner.start()
        first.fly()
        assert first.wait_for_phase(ClientPhase.TRACKING, timeout_s=20.0)
        sp = TrackingSetpoint([0.0, 0.0, 1.05], yaw_rad=0.0)
        first.set_provider(lambda _t: sp)
        time.sleep(1.0)
        first.close()  # the companion process dies: the stream stops
        veh = runner.endpoints[0].vehicle
        deadline = time.monotonic() + 5.0
        while veh.failsafe is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert veh.failsafe is not None and veh.reported_mode is FlightMode.POSCTL  # descending in its fail-safe
        second = _client(port)  # the restarted process, on the same port
        z_at_takeover = runner.states()[0].p_W[2]
        assert z_at_takeover > 0.4
        second.fly()
        assert second.wait_for_phase(ClientPhase.TRACKING, timeout_s=10.0), second.phase
        phases = [e.text for e in second.events if e.kind is EventKind.PHASE]
        assert any("already in the air" in p for p in phases) and not any(p == "takeoff" for p in phases), phases
        assert veh.user_mode is FlightMode.OFFBOARD and veh.failsafe is None and veh.armed
        time.sleep(1.0)
        assert runner.states()[0].p_W[2] < z_at_takeover + 0.2  # held where it was, not another climb
    finally:
        for c in (first, second):
            if c is not None:
                c.close()
        runner.stop()


def test_a_refused_stranger_gets_its_answer_but_not_the_telemetry():
    client = _client()
    runner = make_runner([client.local_port])
    stranger = RawPeer()
    try:
        with runner:
            assert client.wait_for(lambda c: c.telemetry().link_ok, timeout_s=5.0)
            ep = runner.endpoints[0]
            stranger.dest = (LOCAL, ep.offboard_port)
            m = stranger.mav
            stranger.send(m.command_long_encode(1, 1, 400, 0, np.inf, 0, 0, 0, 0, 0, 0))  # arm with param1 = inf
            ack = stranger.wait_for("COMMAND_ACK", 2.0)
            assert ack is not None and ack.result == 2  # DENIED, to the stranger
            assert ep.counters.absurd_commands == 1 and not ep.vehicle.armed
            assert ep.links[0].remote == (LOCAL, client.local_port)  # the telemetry stays with the client
            stranger.collect(0.5)
            assert not any(msg.get_type() == "LOCAL_POSITION_NED" for msg in stranger.backlog)
            # A request the vehicle accepts makes the stranger its peer, as PX4 answers its last client.
            stranger.send(m.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
            assert stranger.wait_for("PARAM_VALUE", 2.0) is not None
            assert ep.links[0].remote == (LOCAL, stranger.port)
    finally:
        stranger.close()
        client.close()
