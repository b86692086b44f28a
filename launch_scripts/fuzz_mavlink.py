"""The ``mavlink`` target of ``covis bench fuzz``: both ends of the offboard link, datagram by datagram.

Each end is fed datagrams from :class:`agent.mavlink_fuzz.MavlinkFuzzer` through the same code
its socket loop runs for every datagram (``SimVehicleEndpoint.handle_datagram``,
``OffboardClient.handle_datagram``), without the kernel in between, so the figure is the
endpoint's own processing rate and every datagram is judged on its own:

* vehicle (a simulated PX4 endpoint, booted, disarmed, on both its links): fuzz datagrams from
  a stranger's address must change nothing: not the armed state, mode, fail-safe, parameters,
  accepted setpoints, nor where the telemetry goes;
* client (the agent's offboard client, connected to a vehicle): fuzz datagrams from a stranger's
  address and from the vehicle's own address must change none of its telemetry.

A share of genuine datagrams (``GENUINE_SHARE``: a sane setpoint from the client, a sane position
from the vehicle) is mixed in and must be accepted, so an end that refused everything would not
pass. An exception, a handler error, an obeyed fuzz datagram or a refused genuine one is a crash.
Baseline: the same datagrams through :class:`agent.mavlink_wire.MavlinkCodec` framing alone.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

import numpy as np

from agent.mavlink_frames import IGNORE_ACCELERATION, IGNORE_VELOCITY, IGNORE_YAW_RATE, MAV_FRAME_LOCAL_NED
from agent.mavlink_fuzz import FuzzSide, MavlinkFuzzer
from agent.mavlink_wire import MavlinkCodec

LOCAL = "127.0.0.1"
GENUINE_SHARE = 0.05


@dataclass
class SideResult:
    inputs: int = 0
    elapsed_s: float = 0.0
    baseline_s: float = 0.0


def _sink() -> socket.socket:
    """A bound socket nobody reads: where replies and telemetry go (the kernel drops the excess)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOCAL, 0))
    return s


def fuzz_vehicle(n: int, rng: np.random.Generator, result) -> SideResult:
    """Feed ``n`` datagrams to a simulated vehicle; record outcomes and crashes in ``result``."""
    from sim_world.dynamics import QuadrotorState
    from sim_world.mavlink_endpoint import EndpointConfig, LinkAddresses, SimVehicleEndpoint
    from sim_world.px4_vehicle import Px4VehicleConfig

    client, stranger = _sink(), _sink()
    client_addr, stranger_addr = client.getsockname(), stranger.getsockname()
    cfg = EndpointConfig(vehicle=Px4VehicleConfig(boot_time_s=0.0, prearm_delay_s=0.0))
    ep = SimVehicleEndpoint(0, cfg, addresses=LinkAddresses((LOCAL, 0), client_addr, (LOCAL, 0), client_addr))
    side = SideResult()
    try:
        state = QuadrotorState.at_rest([0.0, 0.0, 0.05])
        ep.update(0.0, state, True)
        fuzz = MavlinkFuzzer(FuzzSide.VEHICLE, rng, vehicle_system=ep.system_id)
        genuine = MavlinkCodec(255, 190)
        framing = MavlinkCodec(9, 9)
        veh = ep.vehicle
        mask = IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW_RATE
        for i in range(n):
            now = 1.0 + i * 1e-4
            link = ep.links[i % len(ep.links)]
            if rng.random() < GENUINE_SHARE:
                kind = "genuine setpoint"
                x, y, z = (float(v) for v in rng.uniform(-5, 5, 3))
                data = genuine.pack(genuine.mav.set_position_target_local_ned_encode(
                    0, ep.system_id, 1, MAV_FRAME_LOCAL_NED, mask, x, y, z, 0, 0, 0, 0, 0, 0, 0.0, 0.0))
                addr = client_addr
            else:
                d = fuzz.datagram()
                kind, data, addr = f"vehicle:{d.kind.value}", d.data, stranger_addr
            before = (veh.armed, veh.user_mode, veh.failsafe, veh.config, ep.counters.setpoints,
                      ep.counters.handler_errors, link.remote)
            t0 = time.perf_counter()
            try:
                ep.handle_datagram(link, data, addr, now)
            except Exception as err:
                side.elapsed_s += time.perf_counter() - t0
                result.outcomes["crash"] += 1
                result.crash(f"vehicle raised {type(err).__name__}: {err} (input {i}, {kind}: {data[:32].hex()})")
                continue
            side.elapsed_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            framing.decode_datagram(data)
            side.baseline_s += time.perf_counter() - t0
            after = (veh.armed, veh.user_mode, veh.failsafe, veh.config, ep.counters.setpoints,
                     ep.counters.handler_errors, link.remote)
            if kind == "genuine setpoint":
                ok = after[4] == before[4] + 1 and after[:4] == before[:4] and after[5:] == before[5:]
                result.outcomes["valid" if ok else "crash"] += 1
                if not ok:
                    result.crash(f"vehicle refused a genuine setpoint (input {i})")
            elif after != before:
                result.outcomes["crash"] += 1
                result.crash(f"vehicle obeyed or choked on a {kind} datagram (input {i}: {data[:32].hex()})")
            else:
                result.outcomes[kind] += 1
            if i % 64 == 63:
                link.flush(ep.counters)
        side.inputs = n
        result.extra["vehicle_counters"] = ep.counters.as_dict()
        result.extra["vehicle_wire"] = {k: v.as_dict() for k, v in ep.wire_counters().items()}
    finally:
        ep.close()
        client.close()
        stranger.close()
    return side


def fuzz_client(n: int, rng: np.random.Generator, result) -> SideResult:
    """Feed ``n`` datagrams to a connected offboard client; record outcomes and crashes in ``result``."""
    from agent.offboard_client import OffboardClient, OffboardClientConfig

    vehicle, stranger = _sink(), _sink()
    vehicle_addr, stranger_addr = vehicle.getsockname(), stranger.getsockname()
    client = OffboardClient(OffboardClientConfig(url=f"udpin:{LOCAL}:0", telemetry_rates_hz=())).start()
    side = SideResult()
    try:
        own = MavlinkCodec(1, 1)
        heartbeat = own.pack(own.mav.heartbeat_encode(2, 12, 0, 0, 3))
        vehicle.sendto(heartbeat, (LOCAL, client.local_port))
        if not client.wait_for(lambda c: c.telemetry().link_ok, timeout_s=5.0):
            result.crash("the client never saw the vehicle's heartbeat")
            return side
        fuzz = MavlinkFuzzer(FuzzSide.CLIENT, rng, vehicle_system=1)
        framing = MavlinkCodec(9, 9)

        def telemetry_state():
            t = client.telemetry()
            return (t.link_ok, t.armed, t.mode, t.landed_state, t.prearm_ok, _arr(t.p_W), _arr(t.v_W),
                    _arr(t.R_W_B), _arr(t.home_W), client.counters.internal_errors, client._transport.peer)

        last_heartbeat = time.monotonic()
        for i in range(n):
            if time.monotonic() - last_heartbeat > 0.5:  # the vehicle's own heartbeat keeps the link up
                client.handle_datagram(heartbeat, vehicle_addr)
                last_heartbeat = time.monotonic()
            if rng.random() < GENUINE_SHARE:
                kind, addr = "genuine position", vehicle_addr
                p = [float(v) for v in rng.uniform(-20, 20, 3)]
                data = own.pack(own.mav.local_position_ned_encode(0, *p, 0.0, 0.0, 0.0))
            else:
                d = fuzz.datagram()
                kind, data = f"client:{d.kind.value}", d.data
                addr = vehicle_addr if rng.random() < 0.5 else stranger_addr
            before = telemetry_state()
            t0 = time.perf_counter()
            try:
                client.handle_datagram(data, addr)
            except Exception as err:
                side.elapsed_s += time.perf_counter() - t0
                result.outcomes["crash"] += 1
                result.crash(f"client raised {type(err).__name__}: {err} (input {i}, {kind}: {data[:32].hex()})")
                continue
            side.elapsed_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            framing.decode_datagram(data)
            side.baseline_s += time.perf_counter() - t0
            after = telemetry_state()
            if kind == "genuine position":
                ok = after[5] is not None and np.allclose(after[5], [p[1], p[0], -p[2]], atol=1e-4)
                result.outcomes["valid" if ok else "crash"] += 1
                if not ok:
                    result.crash(f"client refused a genuine position (input {i})")
            elif not _same_state(before, after):
                result.outcomes["crash"] += 1
                result.crash(f"client obeyed or choked on a {kind} datagram (input {i}: {data[:32].hex()})")
            else:
                result.outcomes[kind] += 1
        side.inputs = n
        result.extra["client_counters"] = client.counters.as_dict()
        result.extra["client_wire"] = client.wire_counters().as_dict()
    finally:
        client.close()
        vehicle.close()
        stranger.close()
    return side


def _arr(x):
    return None if x is None else np.array(x, dtype=float)


def _same_state(a: tuple, b: tuple) -> bool:
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def fuzz_mavlink(n_per_side: int, seed: int, result) -> None:
    """Both ends, ``n_per_side`` datagrams each, into ``result`` (a ``bench_fuzz.FuzzResult``)."""
    rng = np.random.default_rng(seed)
    sides = {"vehicle": fuzz_vehicle(n_per_side, rng, result), "client": fuzz_client(n_per_side, rng, result)}
    result.inputs = sum(s.inputs for s in sides.values())
    result.elapsed_s = sum(s.elapsed_s for s in sides.values())
    result.baseline_s = sum(s.baseline_s for s in sides.values())
    result.extra["per_side"] = {k: {"inputs": s.inputs, "rate_per_s": s.inputs / s.elapsed_s if s.elapsed_s else None}
                                for k, s in sides.items()}
