"""The simulated PX4 endpoint on real sockets: MAVSDK and pymavlink's mavutil fly it, and it
answers commands, parameter and message requests, and bad input, as PX4 SITL does."""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from test_mavlink_support import LOCAL, RawPeer, free_udp_port, make_runner

from sim_world.gcs_reader import GroundStationReader
from sim_world.px4_runner import SimPx4Runner
from sim_world.px4_telemetry import PREARM_CHECK_BIT

pytestmark = pytest.mark.network


@pytest.fixture
def vehicle():
    """One simulated vehicle streaming to a raw peer; yields (runner, peer)."""
    peer = RawPeer()
    runner = make_runner([peer.port])
    peer.dest = (LOCAL, runner.endpoints[0].offboard_port)
    with runner:
        assert peer.wait_for("HEARTBEAT", 3.0) is not None
        assert peer.wait_for("SYS_STATUS", 3.0, lambda m: m.onboard_control_sensors_health & PREARM_CHECK_BIT)
        peer.backlog.clear()
        yield runner, peer
    peer.close()


def _ack(peer: RawPeer, command: int, seconds: float = 2.0):
    return peer.wait_for("COMMAND_ACK", seconds, lambda m: m.command == command)


def _command(peer: RawPeer, command: int, *params, target=(1, 1)):
    p = list(params) + [0.0] * (7 - len(params))
    peer.send(peer.mav.command_long_encode(target[0], target[1], command, 0, *p))


# --- independent clients ----------------------------------------------------------------------


@pytest.mark.slow
def test_mavsdk_connects_reports_healthy_arms_and_flies_offboard():
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_udp_port()
    runner = make_runner([port], starts=[(2.0, -1.0)])

    async def fly():
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://{LOCAL}:{port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None and await system.get_system_id() == 1
            telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

            async def healthy():
                async for h in telemetry.subscribe_health():
                    if h.is_local_position_ok and h.is_global_position_ok and h.is_home_position_ok and h.is_armable:
                        return h
            health = await asyncio.wait_for(healthy(), 10.0)
            assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
            await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
            await action.arm()
            await offboard.start()
            await offboard.set_position_ned(PositionNedYaw(1.0, 0.5, -2.0, 90.0))

            async def settled():
                inside_since = None
                async for pv in telemetry.subscribe_position_velocity_ned():
                    p = pv.position
                    err = math.dist((p.north_m, p.east_m, p.down_m), (1.0, 0.5, -2.0))
                    now = time.monotonic()
                    inside_since = (inside_since or now) if err < 0.15 else None
                    if inside_since is not None and now - inside_since > 0.5:
                        return
            await asyncio.wait_for(settled(), 15.0)
            assert await telemetry.armed()
            assert (await telemetry.flight_mode()).name == "OFFBOARD"

    with runner:
        asyncio.run(fly())
        truth = runner.states()[0]
    # NED (north 1, east 0.5, down -2) from a start at (2, -1) on the ground, in world ENU:
    np.testing.assert_allclose(truth.p_W, [2.5, 0.0, 2.05], atol=0.15)
    assert abs(truth.yaw_rad) < 0.1  # NED yaw 90 deg = facing east = ENU yaw 0


def test_mavutil_client_arms_offboard_and_reaches_a_setpoint(monkeypatch):
    monkeypatch.setenv("MAVLINK20", "1")
    previous = mavutil.current_dialect
    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:{LOCAL}:{port}", dialect="common", source_system=255,
                                      source_component=190)
    runner = make_runner([port])
    try:
        with runner:
            first = conn.wait_heartbeat(timeout=5)
            assert first is not None and first.autopilot == mavlink2.MAV_AUTOPILOT_PX4
            assert first.get_srcSystem() == 1 and first.get_srcComponent() == 1
            assert first._msgbuf[0] == 0xFE  # MAVLink 1 until the client speaks MAVLink 2 (MAV_PROTO_VER 0)
            assert conn.flightmode == "LOITER"
            acks = {}

            def pump(seconds, setpoint=(0.0, 0.0, -1.5)):
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    conn.mav.set_position_target_local_ned_send(0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0x09F8,
                                                                *setpoint, 0, 0, 0, 0, 0, 0, 0.0, 0)
                    deadline = time.monotonic() + 0.05
                    while time.monotonic() < deadline:
                        m = conn.recv_match(blocking=True, timeout=0.01)
                        if m is not None and m.get_type() == "COMMAND_ACK":
                            acks[m.command] = m.result

            pump(1.0)
            while (s := conn.recv_match(type="SYS_STATUS", blocking=True, timeout=2)) is not None:
                if s.onboard_control_sensors_health & PREARM_CHECK_BIT:
                    break
            conn.set_mode("OFFBOARD")  # pymavlink's own PX4 mode table
            pump(0.5)
            conn.arducopter_arm()
            end = time.monotonic() + 10.0
            while time.monotonic() < end:  # until it holds the setpoint (the reference's ~6 s on SITL)
                pump(0.25)
                lp = conn.messages.get("LOCAL_POSITION_NED")
                if lp is not None and abs(lp.z + 1.5) < 0.05 and abs(lp.vz) < 0.05:
                    break
            assert acks == {mavlink2.MAV_CMD_DO_SET_MODE: 0, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: 0}
            assert conn.flightmode == "OFFBOARD" and conn.motors_armed()
            assert lp._msgbuf[0] == 0xFD  # switched to MAVLink 2
            assert lp.z == pytest.approx(-1.5, abs=0.1) and abs(lp.x) < 0.1 and abs(lp.y) < 0.1
            np.testing.assert_allclose(runner.states()[0].p_W, [0.0, 0.0, 1.55], atol=0.15)
    finally:
        conn.close()
        monkeypatch.delenv("MAVLINK20")
        mavutil.set_dialect(previous)


# --- commands, parameters, message intervals ----------------------------------------------------


def test_commands_acknowledged_as_px4_does(vehicle):
    _runner, peer = vehicle
    _command(peer, mavlink2.MAV_CMD_DO_SET_SERVO, 1, 1500)
    assert _ack(peer, mavlink2.MAV_CMD_DO_SET_SERVO).result == mavlink2.MAV_RESULT_UNSUPPORTED
    _command(peer, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 3)  # neither arm nor disarm
    assert _ack(peer, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink2.MAV_RESULT_UNSUPPORTED
    # Packed custom mode in param2 by mistake: truncated to main mode 0, ACCEPTED, nothing changes.
    _command(peer, mavlink2.MAV_CMD_DO_SET_MODE, 1, 393216)
    assert _ack(peer, mavlink2.MAV_CMD_DO_SET_MODE).result == mavlink2.MAV_RESULT_ACCEPTED
    hb = peer.wait_for("HEARTBEAT", 2.0)
    assert mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) == "LOITER"
    # The SET_MODE message switches too (and PX4 acknowledges it as DO_SET_MODE).
    peer.send(peer.mav.set_mode_encode(1, 1, 6 << 16))
    assert _ack(peer, mavlink2.MAV_CMD_DO_SET_MODE).result == mavlink2.MAV_RESULT_ACCEPTED
    hb = peer.wait_for("HEARTBEAT", 2.0)
    assert hb.custom_mode == 393216 and hb.base_mode & 1 and not hb.base_mode & 128
    # Arming in OFFBOARD without a stream: refused, with PX4's text.
    _command(peer, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert _ack(peer, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert peer.wait_for_text(2.0) == "Arming denied: Resolve system health failures first"  # 51 chars: 2 chunks


def test_autopilot_version_on_request(vehicle):
    _runner, peer = vehicle
    for command, params in ((mavlink2.MAV_CMD_REQUEST_MESSAGE, (148,)),
                            (mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,))):
        _command(peer, command, *params)
        assert _ack(peer, command).result == mavlink2.MAV_RESULT_ACCEPTED
        version = peer.wait_for("AUTOPILOT_VERSION", 2.0)
        assert version is not None
        assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert version.flight_sw_version >> 24 == 1
    _command(peer, mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
    assert _ack(peer, mavlink2.MAV_CMD_REQUEST_MESSAGE).result == mavlink2.MAV_RESULT_ACCEPTED
    home = peer.wait_for("HOME_POSITION", 2.0)
    assert home.latitude == pytest.approx(473977420, abs=2) and home.altitude == pytest.approx(488050, abs=2)


def test_parameters_with_bytewise_integers(vehicle):
    runner, peer = vehicle
    peer.send(peer.mav.param_request_list_encode(1, 1))
    values = {}
    end = time.monotonic() + 3.0
    while time.monotonic() < end and (not values or len(values) < next(iter(values.values())).param_count):
        for m in peer.collect(0.2):
            if m.get_type() == "PARAM_VALUE":
                values[m.param_id] = m
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND", "COM_DISARM_PRFLT", "MIS_TAKEOFF_ALT",
            "MPC_XY_VEL_MAX", "NAV_DLL_ACT", "COM_RC_IN_MODE", "MAV_SYS_ID"} <= set(values)
    assert len(values) == values["COM_OF_LOSS_T"].param_count
    assert sorted(m.param_index for m in values.values()) == list(range(len(values)))

    def as_int(m):
        return struct.unpack("<i", struct.pack("<f", m.param_value))[0]

    assert values["MAV_SYS_ID"].param_type == mavlink2.MAV_PARAM_TYPE_INT32 and as_int(values["MAV_SYS_ID"]) == 1
    assert as_int(values["COM_RC_IN_MODE"]) == 1 and as_int(values["NAV_DLL_ACT"]) == 0
    assert values["COM_OF_LOSS_T"].param_type == mavlink2.MAV_PARAM_TYPE_REAL32
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert values["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)
    # PARAM_SET: a float, and an int sent byte-wise, both change the vehicle's behaviour.
    peer.backlog.clear()
    peer.send(peer.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.5, mavlink2.MAV_PARAM_TYPE_REAL32))
    assert peer.wait_for("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 2.5
    five = struct.unpack("<f", struct.pack("<i", 5))[0]
    peer.send(peer.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", five, mavlink2.MAV_PARAM_TYPE_INT32))
    assert as_int(peer.wait_for("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OBL_RC_ACT")) == 5
    vehicle_config = runner.endpoints[0].vehicle.config
    assert vehicle_config.offboard_loss_timeout_s == 2.5 and vehicle_config.offboard_loss_action == 5
    # An invalid value (COM_OBL_RC_ACT 42) is refused: the reply carries the value in force.
    bad = struct.unpack("<f", struct.pack("<i", 42))[0]
    peer.send(peer.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", bad, mavlink2.MAV_PARAM_TYPE_INT32))
    assert as_int(peer.wait_for("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OBL_RC_ACT")) == 5
    # Reads by name and by index.
    peer.send(peer.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    by_name = peer.wait_for("PARAM_VALUE", 2.0, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    peer.send(peer.mav.param_request_read_encode(1, 1, b"", by_name.param_index))
    assert peer.wait_for("PARAM_VALUE", 2.0, lambda m: m.param_index == by_name.param_index).param_value == 2.5


def test_message_interval_is_acknowledged_and_honoured(vehicle):
    _runner, peer = vehicle
    lpn = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    _command(peer, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 200_000)  # 5 Hz
    assert _ack(peer, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink2.MAV_RESULT_ACCEPTED
    _command(peer, mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL, lpn)
    assert peer.wait_for("MESSAGE_INTERVAL", 2.0).interval_us == 200_000
    peer.collect(0.1)
    stamps = [m.time_boot_ms for m in peer.collect(1.5) if m.get_type() == "LOCAL_POSITION_NED"]
    assert 4 <= len(stamps) <= 12  # 30 Hz by default; loose bounds on a shared machine
    assert np.median(np.diff(stamps)) == pytest.approx(200, abs=25)
    _command(peer, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1)  # off
    _ack(peer, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)
    peer.collect(0.2)
    assert not [m for m in peer.collect(1.0) if m.get_type() == "LOCAL_POSITION_NED"]
    _command(peer, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)  # not a stream
    assert _ack(peer, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink2.MAV_RESULT_DENIED
    peer.send(peer.mav.timesync_encode(0, 123456789))
    reply = peer.wait_for("TIMESYNC", 2.0, lambda m: m.tc1 != 0)
    assert reply.ts1 == 123456789 and reply.tc1 > 0


def test_streams_and_health_bits(vehicle):
    _runner, peer = vehicle
    msgs = peer.collect(1.5)
    kinds = {m.get_type() for m in msgs}
    assert {"HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION",
            "ATTITUDE", "GLOBAL_POSITION_INT", "GPS_RAW_INT"} <= kinds
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"][-1]
    assert (hb.type, hb.autopilot, hb.system_status) == (mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                          mavlink2.MAV_STATE_STANDBY)
    status = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
    for bit in (PREARM_CHECK_BIT, mavlink2.MAV_SYS_STATUS_SENSOR_GPS, mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO):
        assert status.onboard_control_sensors_present & bit and status.onboard_control_sensors_health & bit
    landed = [m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"][-1]
    assert landed.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
    att = [m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"][-1]
    # Resting level, facing the world's +x = east: NED yaw +90 deg.
    np.testing.assert_allclose([att.q1, att.q2, att.q3, att.q4], [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)],
                               atol=1e-6)
    n_att = sum(m.get_type() == "ATTITUDE_QUATERNION" for m in msgs)
    n_lpn = sum(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
    assert n_att >= 30 and n_lpn >= 30  # >= 30 Hz over 1.5 s, loosely


# --- bad input ------------------------------------------------------------------------------------


def test_malformed_wrong_target_and_bad_masks_are_ignored_and_counted(vehicle, rng):
    runner, peer = vehicle
    ep = runner.endpoints[0]
    before = ep.wire_counters()["offboard"].malformed_datagrams
    peer.send_raw(b"\xfd\x09garbage")
    peer.send_raw(bytes(rng.integers(0, 256, 100, dtype=np.uint8)))
    good = peer.codec.pack(peer.mav.heartbeat_encode(6, 8, 0, 0, 4))
    peer.send_raw(good[:-1] + bytes([good[-1] ^ 0xFF]))  # bad CRC
    # Commands and setpoints for another system or component.
    _command(peer, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(7, 1))
    _command(peer, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 42))

    def setpoint(mask, frame=mavlink2.MAV_FRAME_LOCAL_NED, target=1, x=0.0):
        peer.send(peer.mav.set_position_target_local_ned_encode(0, target, 1, frame, mask, x, 0, -1, 0, 0, 0,
                                                                1, 0, 0, 0, 0))
    setpoint(0x09F8, target=9)  # wrong system
    setpoint(0x0800 | 512)  # FORCE with acceleration
    setpoint(0x0FFF)  # nothing commanded
    setpoint(0x09F8 | 2)  # x without y
    setpoint(0x09F8, frame=mavlink2.MAV_FRAME_LOCAL_OFFSET_NED)  # frame PX4 does not take
    setpoint(0x09F8, x=math.inf)
    time.sleep(0.3)
    c = ep.counters
    assert ep.wire_counters()["offboard"].malformed_datagrams - before == 3
    assert c.wrong_target == 3 and c.bad_type_mask == 4 and c.unsupported_frame == 1 and c.setpoints == 0
    assert not ep.vehicle.armed and ep.vehicle.stream_alive(time.monotonic()) is False
    # Random and mutated datagrams do not bring it down: it still answers.
    valid = peer.codec.pack(peer.mav.command_long_encode(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 148,
                                                         0, 0, 0, 0, 0, 0))
    for _ in range(2000):
        buf = bytearray(valid if rng.random() < 0.5 else rng.integers(0, 256, 60, dtype=np.uint8).tobytes())
        buf[int(rng.integers(0, len(buf)))] ^= 1 << int(rng.integers(0, 8))
        peer.send_raw(bytes(buf))
    peer.collect(0.5)
    _command(peer, mavlink2.MAV_CMD_REQUEST_MESSAGE, 148)
    assert peer.wait_for("AUTOPILOT_VERSION", 3.0) is not None
    assert runner._thread.is_alive()


def test_default_sitl_port_numbers_when_free():
    """Two vehicles on PX4 SITL's own numbers: 14580/14581 -> agents on 14540/14541, GCS 18570/18571 -> 14550."""
    from agent.offboard_client import ClientPhase, OffboardClient, OffboardClientConfig

    for port in (14540, 14541, 14550, 14580, 14581, 18570, 18571):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("0.0.0.0", port))
            except OSError:
                pytest.skip(f"UDP port {port} is in use on this machine")
    reader = GroundStationReader()  # 0.0.0.0:14550
    clients = [OffboardClient(OffboardClientConfig(target_system=1)).start(),  # udpin:0.0.0.0:14540
               OffboardClient(OffboardClientConfig(url="udpin:0.0.0.0:14541", target_system=2)).start()]
    try:
        with SimPx4Runner([(0.0, 0.0), (2.0, 0.0)]) as runner:
            assert [(ep.offboard_port, ep.gcs_port) for ep in runner.endpoints] == [(14580, 18570), (14581, 18571)]
            for c in clients:  # the first heartbeat arrives ~1 s after boot
                assert c.wait_for_phase(ClientPhase.IDLE, timeout_s=4.0), c.phase
            end = time.monotonic() + 3.0
            while time.monotonic() < end and reader.systems() != [1, 2]:
                reader.poll()
                time.sleep(0.02)
            assert reader.systems() == [1, 2]
            assert all(c.counters.wrong_system == 0 for c in clients)
    finally:
        for c in clients:
            c.close()
        reader.close()


def test_a_client_that_only_announces_itself_is_found_and_a_stranger_then_cannot_take_the_link():
    """A ``udpout`` client sends heartbeats to the vehicle's port before it has heard anything;
    the vehicle streams to a port where nobody listens. As PX4 does, it answers the first sender
    heard on a silent link; once that peer is alive, another's heartbeat does not redirect it."""
    nobody = free_udp_port()
    client, stranger = RawPeer(), RawPeer(system_id=254)
    runner = make_runner([nobody])
    client.dest = stranger.dest = (LOCAL, runner.endpoints[0].offboard_port)
    with runner:
        time.sleep(0.5)
        client.send(client.mav.heartbeat_encode(18, 8, 0, 0, 4))  # ONBOARD_CONTROLLER, AUTOPILOT_INVALID
        assert client.wait_for("HEARTBEAT", 3.0) is not None
        assert client.wait_for("LOCAL_POSITION_NED", 3.0) is not None
        client.send(client.mav.heartbeat_encode(18, 8, 0, 0, 4))
        stranger.send(stranger.mav.heartbeat_encode(6, 8, 0, 0, 4))
        stranger.collect(1.2)
        client.send(client.mav.heartbeat_encode(18, 8, 0, 0, 4))
        assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in stranger.backlog)
        assert runner.endpoints[0].links[0].remote == (LOCAL, client.port)
    client.close()
    stranger.close()
