"""The agent's offboard client against the simulated PX4: handshake, takeoff, a trajectory and
landing; two vehicles side by side with the ground-station reader; a dropped link; bad input."""

from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from test_mavlink_support import LOCAL, TEST_VEHICLE, RawPeer, UdpProxy, make_runner

from agent.mavlink_frames import LocalFrame, TrackingSetpoint
from agent.offboard_client import ClientPhase, EventKind, OffboardClient, OffboardClientConfig, ReclaimPolicy
from sim_world.gcs_reader import GcsReaderConfig, GroundStationReader
from sim_world.px4_vehicle import Px4VehicleConfig

pytestmark = pytest.mark.network


class _Ack:
    def __init__(self, command, result, target_system=255):
        self.command, self.result, self.target_system = command, result, target_system


def test_command_sender_resends_retries_and_reports():
    from agent.mavlink_link import CommandSender

    sent, done = [], []
    cs = CommandSender(lambda c, conf, p: sent.append((c, conf)), source_system=255, timeout_s=0.5, retries=2,
                       rejected_retry_s=1.0)
    cs.queue(400, (1.0,), done.append)
    cs.queue(176, (1, 6, 0), done.append)
    cs.step(0.0)
    assert sent == [(400, 0)] and cs.busy
    cs.step(0.4)  # not yet timed out
    cs.step(0.5)  # no ACK: resent with confirmation 1
    assert sent[-1] == (400, 1)
    cs.on_ack(_Ack(400, 0, target_system=7), 0.6)  # for another system: ignored
    cs.on_ack(_Ack(176, 0), 0.6)  # for another command: ignored
    cs.on_ack(_Ack(400, 5), 0.6)  # IN_PROGRESS: keep waiting
    cs.step(1.0)
    assert len(sent) == 2
    cs.on_ack(_Ack(400, 1), 1.05)  # TEMPORARILY_REJECTED: retried after rejected_retry_s
    cs.step(1.5)
    assert len(sent) == 2
    cs.step(2.1)
    assert sent[-1] == (400, 2)
    cs.on_ack(_Ack(400, 0), 2.2)
    assert done == [0]
    cs.step(2.2)  # the next command goes out
    assert sent[-1] == (176, 0)
    for t in (2.7, 3.2, 3.7):  # no ACK at all: two resends, then given up
        cs.step(t)
    assert done == [0, None] and not cs.busy and [c for c, _ in sent].count(176) == 3


def _client(start_W, **overrides) -> OffboardClient:
    """A client on an ephemeral port for a vehicle that rests at ``start_W`` (x, y) in W."""
    origin = (float(start_W[0]), float(start_W[1]), 0.05)  # PX4's origin: where it booted (landing gear height)
    cfg = OffboardClientConfig(url=f"udpin:{LOCAL}:0", local_origin_W=origin, **overrides)
    return OffboardClient(cfg).start()


def _phases(client: OffboardClient) -> list[str]:
    return [e.text.split(":")[0] for e in client.events if e.kind is EventKind.PHASE]


@pytest.mark.slow
def test_client_takes_off_tracks_a_trajectory_and_lands():
    start = (2.0, -1.0)
    client = _client(start, takeoff_altitude_m=1.0)
    runner = make_runner([client.local_port], starts=[start], vehicle=replace(TEST_VEHICLE, prearm_delay_s=1.5))
    center = np.array([start[0], start[1], 1.05])

    def circle(t0):
        def provider(t):
            assert client.telemetry().armed  # providers may read the client (its lock is re-entrant)
            s, w, r = t - t0, 0.8, 0.6
            c, n = math.cos(w * s), math.sin(w * s)
            return TrackingSetpoint(center + np.array([r * (c - 1), r * n, 0.3 * min(s, 2.0) / 2.0]),
                                    v_W=[-r * w * n, r * w * c, 0.15 if s < 2 else 0.0],
                                    a_W=[-r * w * w * c, -r * w * w * n, 0.0], yaw_rad=w * s)
        return provider

    try:
        with runner:
            client.fly()  # before pre-arm passes: the client waits for PX4's pre-arm bit
            assert client.wait_for_phase(ClientPhase.TRACKING, timeout_s=20.0), client.phase
            truth = runner.states()[0]
            np.testing.assert_allclose(truth.p_W, center, atol=0.2)
            provider = circle(client.now())
            client.set_provider(provider)
            errors, tel_errors = [], []
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                time.sleep(0.1)
                tel, truth = client.telemetry(), runner.states()[0]
                errors.append(np.linalg.norm(truth.p_W - provider(client.now()).p_W))
                tel_errors.append(np.linalg.norm(tel.p_W - truth.p_W))
            assert np.mean(errors[10:]) < 0.25 and max(errors[10:]) < 0.5  # circle of 0.6 m at 0.5 m/s
            assert np.median(tel_errors) < 0.05  # telemetry reads back the true pose (in W)
            R_err = tel.R_W_B.T @ truth.R_W_B
            assert np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)) < 0.1
            assert tel.mode == "OFFBOARD" and tel.armed
            client.land()
            assert client.wait_for_phase(ClientPhase.LANDED, timeout_s=20.0), client.phase
            truth = runner.states()[0]
            assert runner.fleet.on_ground[0]
            assert truth.p_W[2] == pytest.approx(0.05, abs=0.02) and not runner.endpoints[0].vehicle.armed
            texts = [t for _, _, t in client.statustexts]
            assert "Landing detected" in texts and "Disarmed by landing" in texts
            assert not any(t.startswith("Arming denied") for t in texts)  # it waited for pre-arm
    finally:
        client.close()
    assert _phases(client) == ["idle", "prestream", "set_offboard", "arming", "takeoff", "tracking", "landing",
                               "landed"]
    c = client.counters
    assert c.provider_errors == 0 and c.command_failures == 0 and c.wrong_system == 0 and c.late_ticks <= 2
    assert client.wire_counters().malformed_datagrams == 0


def test_two_vehicles_side_by_side_and_the_ground_station_reader():
    starts = [(0.0, 0.0), (3.0, 1.0)]
    clients = [_client(s, takeoff_altitude_m=alt, target_system=i + 1)
               for i, (s, alt) in enumerate(zip(starts, (0.8, 1.3), strict=True))]
    frames = {i + 1: LocalFrame((s[0], s[1], 0.05)) for i, s in enumerate(starts)}
    reader = GroundStationReader(GcsReaderConfig(listen_host=LOCAL, listen_port=0), frames=frames)
    runner = make_runner([c.local_port for c in clients], gcs_port=reader.port, starts=starts)
    try:
        with runner:
            for c in clients:
                c.fly()
            for c in clients:
                assert c.wait_for_phase(ClientPhase.TRACKING, timeout_s=20.0), c.phase
            time.sleep(0.5)
            truths = runner.states()
            for i, c in enumerate(clients):
                tel = c.telemetry()
                np.testing.assert_allclose(tel.p_W, truths[i].p_W, atol=0.1)
                assert c.counters.wrong_system == 0  # each link carries only its own vehicle
            assert truths[0].p_W[2] == pytest.approx(0.85, abs=0.15)
            assert truths[1].p_W[2] == pytest.approx(1.35, abs=0.15)
            # The ground-station stream carries both, told apart by system id, at the rates it asked for.
            updates = {1: set(), 2: set()}
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                reader.poll()
                for sid in (1, 2):
                    pose = reader.pose(sid)
                    if pose is not None:
                        updates[sid].add(pose.position_stamp_s)
                time.sleep(0.005)
            assert reader.systems() == [1, 2]
            assert all(len(u) > 10 for u in updates.values())  # PX4's GCS default is 1 Hz
            truths = runner.states()
            for sid in (1, 2):
                pose = reader.pose(sid)
                p, R = pose.predict(time.monotonic())
                np.testing.assert_allclose(p, truths[sid - 1].p_W, atol=0.1)
                np.testing.assert_allclose(R, truths[sid - 1].R_W_B, atol=0.05)
                assert pose.armed and pose.mode == "OFFBOARD" and not reader.is_stale(sid)
                T_W_B, v_W = reader.pose_source(sid).true_state(0.0)  # the world server's PoseSource form
                np.testing.assert_allclose(T_W_B[:3, 3], truths[sid - 1].p_W, atol=0.1)
                assert np.linalg.norm(v_W) < 0.3
    finally:
        for c in clients:
            c.close()
        reader.close()


@pytest.mark.slow
def test_client_survives_a_dropped_link_and_reclaims_offboard():
    """Both ways cut: PX4's telemetry (30 Hz position, 50 Hz attitude) stops at once, so the
    client reports the loss after ``stream_timeout_s`` (0.5 s), before the vehicle has missed our
    setpoints for COM_OF_LOSS_T (1 s) and its fail-safe starts down (the heartbeat rule would
    take 3 s). It keeps streaming, and takes the vehicle back when the link returns."""
    start = (0.0, 0.0)
    client = _client(start, takeoff_altitude_m=2.0)
    assert client.config.stream_timeout_s == 0.5 and client.config.link_timeout_s == 3.0
    proxy = UdpProxy(client.local_port).start()
    runner = make_runner([proxy.port], starts=[start])
    try:
        with runner:
            client.fly()
            assert client.wait_for_phase(ClientPhase.TRACKING, timeout_s=20.0), client.phase
            time.sleep(1.0)
            assert client.counters.link_losses == 0  # no false alarm while the link is up
            sent_before = client.counters.setpoints_sent
            proxy.dropping = True
            cut = time.monotonic()
            assert client.wait_for(lambda c: not c.telemetry().link_ok, timeout_s=3.0)
            lost_at = time.monotonic()
            assert 0.45 < lost_at - cut < runner.endpoints[0].vehicle.config.offboard_loss_timeout_s, lost_at - cut
            lost = [e.text for e in client.events if e.kind is EventKind.LINK_LOST]
            assert len(lost) == 1 and lost[0].startswith("nothing heard for"), lost
            time.sleep(1.0)
            assert client.phase is ClientPhase.TRACKING  # it keeps its phase and keeps streaming
            assert client.counters.setpoints_sent - sent_before > 50
            veh = runner.endpoints[0].vehicle
            assert veh.failsafe is not None and veh.reported_mode.name == "POSCTL"  # the stream did not arrive
            z_low = runner.states()[0].p_W[2]
            assert z_low < 1.9  # descending
            proxy.dropping = False
            assert client.wait_for(lambda c: c.telemetry().link_ok, timeout_s=3.0)
            assert time.monotonic() - lost_at < 4.0
            assert client.wait_for(lambda c: c.phase is ClientPhase.TRACKING and c.telemetry().mode == "OFFBOARD",
                                   timeout_s=8.0), (client.phase, client.telemetry().mode)
            kinds = [e.kind for e in client.events]
            assert EventKind.LINK_LOST in kinds and EventKind.LINK_RESTORED in kinds and EventKind.RECLAIM in kinds
            assert client.wait_for(lambda c: abs(runner.states()[0].p_W[2] - 2.05) < 0.1, timeout_s=5.0)
            assert veh.failsafe is None and veh.armed
    finally:
        client.close()
        proxy.stop()
    assert proxy.dropped > 0 and client.counters.link_losses == 1


def test_a_link_with_slow_telemetry_is_judged_by_its_heartbeat_alone():
    """Telemetry cut to a few messages a second (a thin radio link): gaps of half a second are
    normal there, so silence says nothing and only the heartbeat rule can report a loss."""
    slow = (("SYS_STATUS", 1.0), ("EXTENDED_SYS_STATE", 1.0), ("LOCAL_POSITION_NED", 1.0),
            ("ATTITUDE_QUATERNION", 0.0), ("ATTITUDE", 0.0), ("GLOBAL_POSITION_INT", 0.0), ("GPS_RAW_INT", 0.0))
    client = _client((0.0, 0.0), telemetry_rates_hz=slow, link_timeout_s=1.5)
    proxy = UdpProxy(client.local_port).start()
    runner = make_runner([proxy.port])
    try:
        with runner:
            assert client.wait_for(lambda c: c.telemetry().link_ok, timeout_s=5.0)
            time.sleep(4.0)
            assert client.counters.link_losses == 0
            proxy.dropping = True
            cut = time.monotonic()
            assert client.wait_for(lambda c: not c.telemetry().link_ok, timeout_s=4.0)
            assert time.monotonic() - cut > 0.5  # not the silence rule: up to 1.5 s after the last heartbeat
            assert next(e.text for e in client.events if e.kind is EventKind.LINK_LOST).startswith("no heartbeat")
    finally:
        client.close()
        proxy.stop()


def test_client_does_not_fight_a_mode_change_it_did_not_cause():
    client = _client((0.0, 0.0), takeoff_altitude_m=1.0, reclaim=ReclaimPolicy.AFTER_LINK_LOSS, mode_grace_s=1.0)
    runner = make_runner([client.local_port])
    try:
        with runner:
            client.fly()
            assert client.wait_for_phase(ClientPhase.TRACKING, timeout_s=20.0), client.phase
            pilot = RawPeer()  # e.g. a ground station switching to Hold
            pilot.dest = (LOCAL, runner.endpoints[0].offboard_port)
            pilot.send(pilot.mav.command_long_encode(1, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0))
            assert client.wait_for_phase(ClientPhase.OVERRIDDEN, timeout_s=5.0), client.phase
            time.sleep(1.0)
            assert runner.endpoints[0].vehicle.reported_mode.name == "AUTO_LOITER"
            sent = client.counters.setpoints_sent
            time.sleep(0.2)
            assert client.counters.setpoints_sent > sent and client.phase is ClientPhase.OVERRIDDEN  # still streaming
            pilot.send(pilot.mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))  # handed back
            assert client.wait_for_phase(ClientPhase.TRACKING, timeout_s=5.0), client.phase
            pilot.close()
    finally:
        client.close()


def test_client_ignores_and_counts_bad_input(rng):
    client = _client((0.0, 0.0))
    runner = make_runner([client.local_port])
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with runner:
            assert client.wait_for(lambda c: c.telemetry().p_W is not None, timeout_s=5.0)
            target = (LOCAL, client.local_port)
            stranger = RawPeer(system_id=9, component_id=1)
            stranger.dest = target
            stranger.send(stranger.mav.heartbeat_encode(2, 12, 129, 6 << 16, 4))  # another vehicle
            stranger.send(stranger.mav.local_position_ned_encode(0, 50.0, 50.0, -50.0, 0, 0, 0))
            intruder.sendto(b"\xfd\x10not mavlink at all", target)
            intruder.sendto(bytes(40), target)
            time.sleep(0.3)
            assert client.counters.wrong_system == 2
            assert client.wire_counters().malformed_datagrams == 2
            tel = client.telemetry()
            assert np.linalg.norm(tel.p_W - runner.states()[0].p_W) < 0.05  # not the stranger's position
            frames = [stranger.codec.pack(stranger.mav.heartbeat_encode(2, 12, 0, 0, 3)),
                      stranger.codec.pack(stranger.mav.command_ack_encode(400, 0, 0, 0, 255, 191))]
            for _ in range(2000):
                buf = bytearray(frames[int(rng.integers(0, 2))] if rng.random() < 0.6 else
                                rng.integers(0, 256, int(rng.integers(1, 80)), dtype=np.uint8).tobytes())
                buf[int(rng.integers(0, len(buf)))] ^= 1 << int(rng.integers(0, 8))
                intruder.sendto(bytes(buf), target)
            time.sleep(0.5)
            assert client._thread.is_alive() and client.phase is ClientPhase.IDLE
            assert client.telemetry().link_ok and client.telemetry().heartbeat_age_s < 1.5
            assert client.wire_counters().malformed_datagrams > 500
            # Well-formed messages "from the vehicle" with absurd values: dropped or harmless.
            spoof = RawPeer(system_id=1, component_id=1)
            spoof.dest = target
            m = spoof.mav
            nan, inf = math.nan, math.inf
            for msg in (m.local_position_ned_encode(0, nan, 0, 0, 0, 0, 0),
                        m.local_position_ned_encode(0, inf, 0, 0, 0, 0, 0),
                        m.attitude_quaternion_encode(0, 0, 0, 0, 0, 0, 0, 0, [0] * 4),
                        m.attitude_quaternion_encode(0, nan, 0, 0, 0, 0, 0, 0, [0] * 4),
                        m.home_position_encode(0, 0, 0, nan, 0, 0, [1, 0, 0, 0], 0, 0, 0),
                        m.extended_sys_state_encode(255, 255), m.command_ack_encode(400, 255, 255, 0, 255, 191),
                        m.statustext_encode(6, b"x" * 50, 7, 0), m.statustext_encode(6, bytes(range(1, 50)), 0, 0)):
                spoof.send(msg)
            time.sleep(0.3)
            assert client.counters.bad_values == 5 and client.counters.internal_errors == 0
            assert np.all(np.isfinite(client.telemetry().p_W))
            spoof.close()
            # The client answers only its vehicle, not every address that wrote to it.
            intruder.settimeout(0.3)
            with pytest.raises(TimeoutError):
                intruder.recvfrom(65535)
            stranger.close()
    finally:
        intruder.close()
        client.close()


def test_client_reports_failure_when_the_vehicle_never_becomes_armable():
    client = _client((0.0, 0.0), arm_timeout_s=1.5)
    runner = make_runner([client.local_port], vehicle=Px4VehicleConfig(boot_time_s=0.0, prearm_delay_s=1000.0))
    try:
        with runner:
            client.fly()
            assert client.wait_for_phase(ClientPhase.FAILED, timeout_s=10.0), client.phase
            failure = [e for e in client.events if e.kind is EventKind.COMMAND_FAILED]
            assert failure and "local position" in failure[-1].text  # PX4 streams none before it is valid
            assert runner.endpoints[0].vehicle.armed is False
    finally:
        client.close()


def test_config_validation():
    from protocol.errors import ConfigError

    with pytest.raises(ConfigError, match="setpoint_rate_hz"):
        OffboardClientConfig(setpoint_rate_hz=2.0)
    with pytest.raises(ConfigError, match="telemetry_rates_hz"):
        OffboardClientConfig(telemetry_rates_hz=(("NOT_A_MESSAGE", 10.0),))
    from protocol.config import config_from_dict

    cfg = config_from_dict(OffboardClientConfig, {"url": "udpin:0.0.0.0:14541", "target_system": 2,
                                                  "reclaim": "never", "local_origin_W": [1, 2, 0]})
    assert cfg.reclaim is ReclaimPolicy.NEVER and cfg.local_origin_W == (1.0, 2.0, 0.0)


def test_asyncio_wait_does_not_block_the_loop():
    import asyncio

    client = OffboardClient(OffboardClientConfig(url=f"udpin:{LOCAL}:0")).start()
    ticks = []

    async def main():
        async def ticker():
            while True:
                ticks.append(time.monotonic())
                await asyncio.sleep(0.01)
        task = asyncio.create_task(ticker())
        ok = await client.async_wait_for_phase(ClientPhase.IDLE, timeout_s=0.3)
        task.cancel()
        return ok
    try:
        assert asyncio.run(main()) is False  # nobody to connect to
        assert len(ticks) > 10
    finally:
        client.close()
    assert not threading.current_thread().daemon


def test_client_over_a_tcp_link():
    """A byte-stream transport (as through mavlink-router): frames split across reads still parse."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind((LOCAL, 0))
    server.listen(1)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the bridge's end towards the vehicle
    udp.bind((LOCAL, 0))
    udp.settimeout(0.01)
    runner = make_runner([udp.getsockname()[1]])
    stop = threading.Event()

    def bridge():
        conn, _ = server.accept()
        conn.settimeout(0.01)
        vehicle = None
        while not stop.is_set():
            try:
                data, vehicle = udp.recvfrom(65535)
                for i in range(0, len(data), 7):  # deliberately chop frames
                    conn.sendall(data[i:i + 7])
            except (TimeoutError, OSError):
                pass
            try:
                data = conn.recv(65535)
                if data and vehicle is not None:
                    udp.sendto(data, vehicle)
            except (TimeoutError, OSError):
                pass
        conn.close()

    thread = threading.Thread(target=bridge, daemon=True)
    thread.start()
    client = OffboardClient(OffboardClientConfig(url=f"tcp:{LOCAL}:{server.getsockname()[1]}")).start()
    try:
        with runner:
            assert client.wait_for(lambda c: c.telemetry().p_W is not None, timeout_s=5.0)
            np.testing.assert_allclose(client.telemetry().p_W, runner.states()[0].p_W, atol=0.05)
            # Its rate requests went the other way and were acknowledged.
            assert client.wait_for(lambda c: runner.endpoints[0].counters.commands >= 2, timeout_s=3.0)
            assert client.wire_counters().malformed_datagrams == 0 and client.wire_counters().messages > 50
    finally:
        client.close()
        stop.set()
        thread.join(timeout=2.0)
        server.close()
        udp.close()
