"""``covis bench mavlink``: the offboard client's setpoint stream and the vehicle's message rate.

Setpoint stream: the agent's :class:`~agent.offboard_client.OffboardClient` flies a simulated PX4
(:class:`~sim_world.px4_runner.SimPx4Runner`, in a child process) and holds a hover while its
I/O thread streams SET_POSITION_TARGET_LOCAL_NED at ``--rate-hz``. The achieved rate and the
send-interval jitter (p50/p99/max) are measured per condition:

* ``idle``: nothing else runs in the process;
* ``planning``: the main thread runs a pure-Python CPU load holding the GIL (40 ms of work every
  100 ms, like a planning step at 10 Hz);
* ``planning, switch 1 ms``: the same with ``sys.setswitchinterval(0.001)`` (the default is
  5 ms), the remedy the agent process can apply.

Each condition is compared with a baseline measured alongside it under the same load: a bare
pymavlink loop sending the same message on the same absolute schedule (its own thread, plain
``time.sleep``). The vehicle side reports how many setpoints per second arrived.

Vehicle processing: how many SET_POSITION_TARGET_LOCAL_NED datagrams per second one
:class:`~sim_world.mavlink_endpoint.SimVehicleEndpoint` receives, decodes, validates and applies,
against pymavlink's bare decode of the same bytes.
"""

from __future__ import annotations

import multiprocessing
import socket
import sys
import threading
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_wire import MavlinkCodec
from agent.offboard_client import ClientPhase, OffboardClient, OffboardClientConfig
from launch_scripts.bench_report import BenchReport, Table, summarize_ms
from protocol.errors import ConfigError
from sim_world.dynamics import QuadrotorState
from sim_world.mavlink_endpoint import EndpointConfig, LinkAddresses, SimVehicleEndpoint
from sim_world.px4_runner import SimPx4Runner
from sim_world.px4_vehicle import Px4VehicleConfig

_FAST_VEHICLE = Px4VehicleConfig(boot_time_s=0.1, prearm_delay_s=0.3, spoolup_time_s=0.3, takeoff_ramp_s=0.5)
_LOCAL = "127.0.0.1"
# name -> (label, Python load in the client's process, sys.setswitchinterval or None)
_CONDITIONS = {"idle": ("idle", False, None), "planning": ("planning", True, None),
               "planning_switch_1ms": ("planning, switch 1 ms", True, 0.001)}


def add_arguments(parser) -> None:
    parser.add_argument("--duration-s", type=float, default=30.0, help="measurement time per condition (s)")
    parser.add_argument("--rate-hz", type=float, default=50.0, help="setpoint rate (Hz)")
    parser.add_argument("--messages", type=int, default=20000, help="datagrams for the vehicle processing rate")
    parser.add_argument("--conditions", default="idle,planning,planning_switch_1ms",
                        help="comma-separated subset of: idle, planning, planning_switch_1ms")
    parser.add_argument("--quick", action="store_true", help="1 s per condition and 2000 datagrams (CI)")


def run(args) -> BenchReport:
    duration = 1.0 if args.quick else float(args.duration_s)
    baseline_s = duration if args.quick else max(2.0, duration / 3.0)
    n_msgs = 2000 if args.quick else int(args.messages)
    report = BenchReport("mavlink")
    ideal_ms = 1e3 / args.rate_hz
    wanted = [c.strip() for c in str(args.conditions).split(",") if c.strip()]
    unknown = sorted(set(wanted) - set(_CONDITIONS))
    if unknown or not wanted:
        raise ConfigError("--conditions", f"unknown {unknown} (known: {', '.join(_CONDITIONS)})")
    conditions = tuple(_CONDITIONS[c] for c in _CONDITIONS if c in wanted)
    # Baselines first (no client running), then one flight measured under each condition.
    bare = {name: _with_load(load, switch, lambda: _bare_intervals(baseline_s, args.rate_hz))
            for name, load, switch in conditions}
    flight = _stream_conditions(conditions, duration, args.rate_hz)
    stream = Table(f"setpoint stream at {args.rate_hz:g} Hz: {duration:g} s per condition "
                   f"(bare baseline {baseline_s:g} s)",
                   ["condition", "rate_hz", "p50_ms", "p99_ms", "max_ms", "bare p99_ms", "p99 / bare",
                    "mean / ideal", "vehicle rx_hz"])
    for name, _, _ in conditions:
        res, b = flight[name], bare[name]
        s = res["client"]
        ratio = s["p99_ms"] / b["p99_ms"] if b["p99_ms"] > 0 else float("nan")
        stream.add(name, res["rate_hz"], s["p50_ms"], s["p99_ms"], s["max_ms"], b["p99_ms"], ratio,
                   s["mean_ms"] / ideal_ms, res["vehicle_rx_hz"])
        key = next(k for k, v in _CONDITIONS.items() if v[0] == name)
        report.figures[key] = {"rate_hz": res["rate_hz"], "interval": s, "bare_interval": b,
                               "p99_vs_bare_ratio": ratio, "mean_vs_ideal_ratio": s["mean_ms"] / ideal_ms,
                               "vehicle_rx_hz": res["vehicle_rx_hz"], "late_ticks": res["late_ticks"]}
    report.tables.append(stream)
    proc = _vehicle_processing(n_msgs)
    table = Table("vehicle-side processing of SET_POSITION_TARGET_LOCAL_NED datagrams",
                  ["path", "messages", "rate_msg_per_s", "us_per_msg", "vs bare decode"])
    table.add("endpoint: receive + decode + validate + apply", n_msgs, proc["endpoint_rate"],
              1e6 / proc["endpoint_rate"], proc["endpoint_rate"] / proc["bare_rate"])
    table.add("bare pymavlink decode (baseline)", n_msgs, proc["bare_rate"], 1e6 / proc["bare_rate"], 1.0)
    report.tables.append(table)
    report.figures["vehicle_processing"] = {"rate_msg_per_s": proc["endpoint_rate"],
                                            "bare_decode_rate_msg_per_s": proc["bare_rate"],
                                            "vs_bare_ratio": proc["endpoint_rate"] / proc["bare_rate"],
                                            "accepted_setpoints": proc["accepted"]}
    report.notes.append(
        "the simulated vehicle runs in a child process, so the client's process holds only the client and the "
        "load; intervals are between consecutive sends (time.monotonic); 'bare' is a pymavlink send loop on "
        "the same schedule under the same load; the machine is shared, so figures are noisy")
    return report


def _with_load(load: bool, switch_s: float | None, fn):
    stop = threading.Event()
    thread = threading.Thread(target=_busy_python, args=(stop,), daemon=True) if load else None
    previous = sys.getswitchinterval()
    if switch_s is not None:
        sys.setswitchinterval(switch_s)
    try:
        if thread is not None:
            thread.start()
        return fn()
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=2.0)
        sys.setswitchinterval(previous)


def _busy_python(stop: threading.Event, work_s: float = 0.04, period_s: float = 0.1) -> None:
    """A planning-like load: pure-Python arithmetic (holds the GIL) for work_s every period_s."""
    next_t = time.monotonic()
    while not stop.is_set():
        end = time.monotonic() + work_s
        x = 0.0
        while time.monotonic() < end:
            for i in range(200):
                x += i * 0.5
        next_t += period_s
        time.sleep(max(0.0, next_t - time.monotonic()))


def _bare_intervals(duration_s: float, rate_hz: float) -> dict:
    """Baseline: pymavlink encode + sendto on an absolute schedule with time.sleep, in a thread."""
    stamps: list[float] = []
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind((_LOCAL, 0))

    def loop():
        mav = mavlink2.MAVLink(None, srcSystem=254, srcComponent=191)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        end = next_t + duration_s
        while next_t < end:
            msg = mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0x09F8, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)
            sock.sendto(msg.pack(mav), sink.getsockname())
            stamps.append(time.monotonic())
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        sock.close()

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    thread.join()
    sink.close()
    return summarize_ms(np.diff(stamps))


def _sim_process(client_port: int, queue, stop) -> None:
    """Child process: one simulated PX4 streaming to the client; reports (time, setpoints received)."""
    runner = SimPx4Runner([(0.0, 0.0)], EndpointConfig(vehicle=_FAST_VEHICLE),
                          addresses=[LinkAddresses((_LOCAL, 0), (_LOCAL, client_port))])
    with runner:
        while not stop.is_set():
            queue.put((time.monotonic(), runner.endpoints[0].counters.setpoints))
            stop.wait(0.25)


def _stream_conditions(conditions, duration_s: float, rate_hz: float) -> dict:
    ctx = multiprocessing.get_context("spawn")
    client = OffboardClient(OffboardClientConfig(url=f"udpin:{_LOCAL}:0", setpoint_rate_hz=rate_hz,
                                                 takeoff_altitude_m=1.0, local_origin_W=(0.0, 0.0, 0.05))).start()
    queue, stop = ctx.Queue(), ctx.Event()
    sim = ctx.Process(target=_sim_process, args=(client.local_port, queue, stop), daemon=True)
    sim.start()
    samples: list[tuple[float, int]] = []
    out = {}
    try:
        client.fly()
        if not client.wait_for_phase(ClientPhase.TRACKING, timeout_s=30.0):
            raise RuntimeError(f"the client did not reach TRACKING (phase {client.phase.value})")
        for name, load, switch in conditions:
            def measure():
                time.sleep(0.3)
                late0 = client.counters.late_ticks
                t0 = time.monotonic()
                time.sleep(duration_s)
                return t0, time.monotonic(), client.counters.late_ticks - late0
            t0, t1, late = _with_load(load, switch, measure)
            sends = np.array([t for t in list(client.send_times) if t0 <= t <= t1])
            out[name] = {"rate_hz": (len(sends) - 1) / (sends[-1] - sends[0]) if len(sends) > 1 else 0.0,
                         "client": summarize_ms(np.diff(sends)), "late_ticks": late, "window": (t0, t1)}
        client.land()
        time.sleep(0.3)
    finally:
        stop.set()
        client.close()
        while True:
            try:
                samples.append(queue.get(timeout=0.5))
            except Exception:  # queue.Empty once the child has stopped reporting
                break
        sim.join(timeout=5.0)
        if sim.is_alive():
            sim.terminate()
    t = np.array([s[0] for s in samples]) if samples else np.zeros(1)
    n = np.array([s[1] for s in samples], dtype=float) if samples else np.zeros(1)
    for res in out.values():
        t0, t1 = res.pop("window")
        res["vehicle_rx_hz"] = float((np.interp(t1, t, n) - np.interp(t0, t, n)) / (t1 - t0)) if len(t) > 1 else 0.0
    return out


def _vehicle_processing(n_msgs: int) -> dict:
    ep = SimVehicleEndpoint(0, EndpointConfig(vehicle=Px4VehicleConfig(boot_time_s=0.0, prearm_delay_s=0.0)),
                            start_s=0.0, addresses=LinkAddresses((_LOCAL, 0), None))
    state = QuadrotorState.at_rest([0.0, 0.0, 0.05])
    ep.update(0.0, state, True)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    ep.links[0].sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    codec = MavlinkCodec(255, 191)
    datagrams = [codec.pack(codec.mav.set_position_target_local_ned_encode(
        i, 1, 1, 1, 0x09C0, 0.001 * i, 0, -1, 0.1, 0, 0, 0, 0, 0, 0.0, 0)) for i in range(n_msgs)]
    accepted = 0
    elapsed = 0.0
    batch = 500  # send in batches that fit the socket buffer, time only the endpoint's work
    for k in range(0, n_msgs, batch):
        for d in datagrams[k:k + batch]:
            sender.sendto(d, (_LOCAL, ep.offboard_port))
        before = ep.counters.setpoints
        t = time.perf_counter()
        while ep.counters.setpoints - before < len(datagrams[k:k + batch]):
            if ep.poll(1.0, max_datagrams=1024) == 0 and time.perf_counter() - t > 1.0:
                break  # lost datagrams (buffer overflow): count what arrived
        elapsed += time.perf_counter() - t
        accepted += ep.counters.setpoints - before
    sender.close()
    ep.close()
    rx = MavlinkCodec(254, 1)
    t = time.perf_counter()
    for d in datagrams:
        rx.mav.decode(bytearray(d))
    bare = time.perf_counter() - t
    return {"endpoint_rate": accepted / elapsed, "bare_rate": n_msgs / bare, "accepted": accepted}
