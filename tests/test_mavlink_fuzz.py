"""Fuzzing both ends of the offboard link (issue 9): the simulated vehicle and the agent's client.

A real flight (the agent's :class:`OffboardClient` holding a simulated PX4 vehicle in OFFBOARD)
is hit with thousands of datagrams from :class:`agent.mavlink_fuzz.MavlinkFuzzer`: random bytes,
truncated and bit-flipped frames, valid frames for other systems, absurd values, refused type
masks and floods. Neither end may crash, stall its stream or obey any of it; everything is
ignored and counted.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from test_mavlink_support import LOCAL, make_runner

from agent.mavlink_frames import TrackingSetpoint
from agent.mavlink_fuzz import FuzzKind, FuzzSide, MavlinkFuzzer, kinds_for
from agent.mavlink_wire import MavlinkCodec
from agent.offboard_client import ClientPhase, OffboardClient, OffboardClientConfig
from sim_world.px4_modes import FlightMode

pytestmark = pytest.mark.network

HOLD = np.array([0.0, 0.0, 1.05])


def test_generator_is_deterministic_and_makes_what_it_says():
    a = [d.data for d in MavlinkFuzzer(FuzzSide.VEHICLE, np.random.default_rng(3)).stream(300)]
    b = [d.data for d in MavlinkFuzzer(FuzzSide.VEHICLE, np.random.default_rng(3)).stream(300)]
    assert a == b
    assert FuzzKind.BAD_MASK not in kinds_for(FuzzSide.CLIENT)
    with pytest.raises(ValueError):
        MavlinkFuzzer(FuzzSide.CLIENT, np.random.default_rng(0), kinds=(FuzzKind.BAD_MASK,))
    fz = MavlinkFuzzer(FuzzSide.VEHICLE, np.random.default_rng(4), vehicle_system=3)
    codec = MavlinkCodec(9, 9)
    for _ in range(200):  # frames for another system really are for another system or component
        for m in codec.decode_datagram(fz.datagram(FuzzKind.WRONG_SYSTEM).data):
            assert (m.target_system, getattr(m, "target_component", 1)) != (3, 1)
    for kind in (FuzzKind.TRUNCATED, FuzzKind.BIT_FLIP):  # the framing layer refuses them all
        before = codec.counters.messages
        for _ in range(300):
            codec.decode_datagram(fz.datagram(kind).data)
        assert codec.counters.messages == before, kind
    for _ in range(100):  # absurd values come for the right vehicle; floods fill a datagram
        msgs = codec.decode_datagram(fz.datagram(FuzzKind.ABSURD).data)
        assert len(msgs) == 1 and msgs[0].target_system == 3
        flood = fz.datagram(FuzzKind.FLOOD).data
        assert 1000 < len(flood) <= 1400 and len(codec.decode_datagram(flood)) > 10
    client_side = MavlinkFuzzer(FuzzSide.CLIENT, np.random.default_rng(5), vehicle_system=3)
    for _ in range(100):
        msgs = codec.decode_datagram(client_side.datagram(FuzzKind.ABSURD).data)
        assert len(msgs) == 1 and msgs[0].get_srcSystem() == 3


class _Flight:
    """The client holding a simulated vehicle at HOLD in OFFBOARD, with a ground-station link."""

    def __init__(self):
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.bind((LOCAL, 0))
        cfg = OffboardClientConfig(url=f"udpin:{LOCAL}:0", local_origin_W=(0.0, 0.0, 0.05), takeoff_altitude_m=1.0)
        self.client = OffboardClient(cfg).start()
        self.runner = make_runner([self.client.local_port], gcs_port=self.gcs.getsockname()[1], starts=[(0.0, 0.0)])
        self.runner.start()
        self.endpoint = self.runner.endpoints[0]
        self.client.fly()
        assert self.client.wait_for_phase(ClientPhase.TRACKING, timeout_s=20.0), self.client.phase
        sp = TrackingSetpoint(HOLD, yaw_rad=0.0)
        self.client.set_provider(lambda _t: sp)
        time.sleep(1.0)
        self.setpoints_before = self.endpoint.counters.setpoints

    def close(self):
        self.client.close()
        self.runner.stop()
        self.gcs.close()

    def check_still_flying(self):
        """The vehicle is still ours, in OFFBOARD, where we hold it, and never failed safe."""
        veh = self.endpoint.vehicle
        assert veh.armed and veh.user_mode is FlightMode.OFFBOARD and veh.failsafe is None
        assert np.linalg.norm(self.runner.states()[0].p_W - HOLD) < 0.3
        assert self.runner._thread.is_alive() and self.client._thread.is_alive()
        assert self.client.phase is ClientPhase.TRACKING and self.client.telemetry().link_ok
        assert self.endpoint.counters.setpoints > self.setpoints_before  # the stream went on
        assert self.endpoint.counters.handler_errors == 0 and self.client.counters.internal_errors == 0
        texts = [t for _, _, t in self.client.statustexts]
        assert not any("Failsafe" in t or "Disarmed" in t for t in texts), texts


def _send(sock: socket.socket, datagrams, dest) -> None:
    for k, d in enumerate(datagrams):
        try:
            sock.sendto(d.data, dest)
        except OSError:
            pass
        if k % 50 == 49:
            time.sleep(0.005)  # a few thousand per second: a flood, not a kernel-buffer overflow test


@pytest.mark.slow
def test_the_vehicle_ignores_and_counts_everything_a_fuzzer_sends():
    flight = _Flight()
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        ep = flight.endpoint
        client_addr = (LOCAL, flight.client.local_port)
        assert ep.links[0].remote == client_addr
        fuzz = MavlinkFuzzer(FuzzSide.VEHICLE, np.random.default_rng(11), vehicle_system=ep.system_id)
        _send(attacker, fuzz.stream(3000), (LOCAL, ep.offboard_port))
        _send(attacker, fuzz.stream(1500), (LOCAL, ep.gcs_port))
        time.sleep(1.5)  # longer than the offboard-loss timeout: a stalled stream would show
        flight.check_still_flying()
        c = ep.counters
        assert c.wrong_target > 500 and c.bad_type_mask > 100 and c.unsupported_frame > 30
        assert c.absurd_commands > 50 and c.bad_params > 20
        wire = ep.wire_counters()
        for link in ("offboard", "gcs"):
            assert wire[link].malformed_datagrams > 200 and wire[link].bad_frames > 50, (link, wire[link])
            assert wire[link].truncated_frames > 50, (link, wire[link])
        # Nothing the fuzzer sent redirected the telemetry away from the client.
        assert ep.links[0].remote == client_addr
    finally:
        attacker.close()
        flight.close()


@pytest.mark.slow
def test_the_client_ignores_and_counts_everything_a_fuzzer_sends():
    flight = _Flight()
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        client, ep = flight.client, flight.endpoint
        dest = (LOCAL, client.local_port)
        vehicle_addr = client._transport.peer
        fuzz = MavlinkFuzzer(FuzzSide.CLIENT, np.random.default_rng(12), vehicle_system=ep.system_id)
        # From a stranger's address: every kind.
        _send(stranger, fuzz.stream(3000), dest)
        # From the vehicle's own address (its socket): broken frames, other systems, absurd values.
        _send(ep.links[0].sock, fuzz.stream(2000), dest)
        time.sleep(1.5)
        flight.check_still_flying()
        c, wire = client.counters, client.wire_counters()
        assert c.foreign_address > 100 and c.wrong_system > 300 and c.bad_values > 100, c
        assert wire.malformed_datagrams > 1000 and wire.bad_frames > 100 and wire.truncated_frames > 200, wire
        tel = client.telemetry()
        assert np.all(np.isfinite(tel.p_W)) and np.linalg.norm(tel.p_W - flight.runner.states()[0].p_W) < 0.1
        assert tel.home_W is not None and np.all(np.abs(tel.home_W) < 10.0)
        assert client._transport.peer == vehicle_addr  # it still listens to its vehicle only
    finally:
        stranger.close()
        flight.close()
