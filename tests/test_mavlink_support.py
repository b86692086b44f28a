"""Helpers for the MAVLink socket tests (imported by test_mavlink_*.py; holds no tests itself).

Every test binds its own ports: the simulated vehicles bind ephemeral local ports and are told
where their client listens, so parallel runs never collide.
"""

from __future__ import annotations

import socket
import threading
import time

from agent.mavlink_wire import MavlinkCodec
from sim_world.mavlink_endpoint import EndpointConfig, LinkAddresses
from sim_world.px4_runner import SimPx4Runner
from sim_world.px4_vehicle import Px4VehicleConfig

LOCAL = "127.0.0.1"
# Quick to boot, take off and finish a landing; the rules are the same (their observed timing is
# checked in simulated time by test_px4_vehicle).
TEST_VEHICLE = Px4VehicleConfig(boot_time_s=0.1, prearm_delay_s=0.5, spoolup_time_s=0.3, takeoff_ramp_s=0.5,
                                land_detect_time_s=1.0, disarm_land_delay_s=0.5)


def free_udp_port() -> int:
    """A port free right now (for clients such as MAVSDK that cannot report an ephemeral one)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCAL, 0))
        return s.getsockname()[1]


def make_runner(client_ports, *, gcs_port: int | None = None, starts=None, vehicle: Px4VehicleConfig = TEST_VEHICLE,
                **config) -> SimPx4Runner:
    """Simulated vehicles streaming to ``client_ports[i]`` (and to ``gcs_port``), not yet started."""
    n = len(client_ports)
    starts = starts if starts is not None else [(3.0 * i, 0.0) for i in range(n)]
    cfg = EndpointConfig(vehicle=vehicle, **config)
    addresses = [LinkAddresses((LOCAL, 0), (LOCAL, port), (LOCAL, 0) if gcs_port else None,
                               (LOCAL, gcs_port) if gcs_port else None) for port in client_ports]
    return SimPx4Runner(starts, cfg, addresses=addresses)


class RawPeer:
    """A bare UDP MAVLink peer: send messages, collect what comes back (for wire-level checks)."""

    def __init__(self, system_id: int = 255, component_id: int = 190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOCAL, 0))
        self.sock.settimeout(0.02)
        self.codec = MavlinkCodec(system_id, component_id)
        self.mav = self.codec.mav
        self.dest: tuple[str, int] | None = None
        self.backlog = []  # received, not yet returned by wait_for

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, msg, *, mavlink1: bool = False) -> None:
        self.sock.sendto(self.codec.pack(msg, mavlink1=mavlink1), self.dest)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def collect(self, seconds: float, until=None) -> list:
        """Receive for ``seconds`` (or until ``until(msg)`` holds); returns the messages read."""
        out = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                continue
            if self.dest is None:
                self.dest = addr
            msgs = self.codec.decode_datagram(data)
            out += msgs
            if until is not None and any(until(m) for m in msgs):
                break
        self.backlog += out
        return out

    def wait_for(self, msg_type: str, seconds: float = 3.0, pred=lambda m: True):
        """The first message of that type (and predicate) not returned before, waiting for it."""
        def match(m):
            return m.get_type() == msg_type and pred(m)
        if not any(match(m) for m in self.backlog):
            self.collect(seconds, until=match)
        for i, m in enumerate(self.backlog):
            if match(m):
                del self.backlog[: i + 1]
                return m
        self.backlog.clear()
        return None

    def wait_for_text(self, seconds: float = 3.0) -> str | None:
        """The next STATUSTEXT, its chunks joined."""
        first = self.wait_for("STATUSTEXT", seconds)
        if first is None or first.id == 0:
            return None if first is None else first.text
        parts = [first.text]
        while len(parts[-1]) == 50:
            nxt = self.wait_for("STATUSTEXT", seconds, lambda m: m.id == first.id)
            if nxt is None:
                break
            parts.append(nxt.text)
        return "".join(parts)

    def close(self) -> None:
        self.sock.close()


class UdpProxy:
    """Relays datagrams between a vehicle and its client; ``dropping`` cuts both directions."""

    def __init__(self, client_port: int):
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicle sends here
        self.vehicle_side.bind((LOCAL, 0))
        self.client_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # and this talks to the client
        self.client_side.bind((LOCAL, 0))
        for s in (self.vehicle_side, self.client_side):
            s.settimeout(0.01)
        self.client = (LOCAL, client_port)
        self.vehicle: tuple[str, int] | None = None
        self.dropping = False
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def port(self) -> int:
        return self.vehicle_side.getsockname()[1]

    def start(self) -> UdpProxy:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vehicle_side.close()
        self.client_side.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            for src, dst in ((self.vehicle_side, self.client_side), (self.client_side, self.vehicle_side)):
                try:
                    data, addr = src.recvfrom(65535)
                except (TimeoutError, BlockingIOError):
                    continue
                except OSError:
                    continue
                if src is self.vehicle_side:
                    self.vehicle = addr
                    target = self.client
                else:
                    target = self.vehicle
                if self.dropping or target is None:
                    self.dropped += 1
                    continue
                try:
                    dst.sendto(data, target)
                except OSError:
                    pass
