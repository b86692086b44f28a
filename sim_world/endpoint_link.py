"""One UDP link of a simulated PX4 endpoint (:mod:`sim_world.mavlink_endpoint`): its socket,
codec, peer address, MAVLink version and stream schedule, and the packing of queued frames into
datagrams under the MTU, as PX4 packs them."""

from __future__ import annotations

import socket

from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_wire import MavlinkCodec
from sim_world.endpoint_config import EndpointCounters

COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1
_MAX_DATAGRAM = 1400  # bytes per outgoing datagram (frames are packed like PX4 does, under the MTU)


class UdpLink:
    """One UDP link: socket, codec, peer address, protocol version and stream schedule."""

    def __init__(self, name: str, system_id: int, local: tuple[str, int], remote: tuple[str, int] | None,
                 rates: tuple[tuple[str, float], ...]):
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind(local)
        self.codec = MavlinkCodec(system_id, COMPONENT_ID)
        self.remote = remote
        self.heard_s: float | None = None  # when a valid frame last came from ``remote``
        self.v2 = False  # MAV_PROTO_VER 0: MAVLink 1 until the peer speaks MAVLink 2
        self._default_rates = {getattr(mavlink2, f"MAVLINK_MSG_ID_{n}"): r for n, r in rates}
        self.intervals: dict[int, float] = {}
        self.next_due: dict[int, float] = {}
        for msg_id, rate in self._default_rates.items():
            self.set_rate(msg_id, rate, 0.0)
        self._out: list[bytes] = []
        self._out_len = 0

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def set_rate(self, msg_id: int, rate_hz: float, now_s: float) -> None:
        if rate_hz > 0:
            self.intervals[msg_id] = 1.0 / rate_hz
            self.next_due.setdefault(msg_id, now_s)
        else:
            self.intervals.pop(msg_id, None)
            self.next_due.pop(msg_id, None)

    def default_rate(self, msg_id: int) -> float:
        return self._default_rates.get(msg_id, 0.0)

    def due(self, now_s: float) -> list[int]:
        out = []
        for msg_id, interval in self.intervals.items():
            t = self.next_due[msg_id]
            if now_s >= t:
                out.append(msg_id)
                # Keep the phase but never queue a burst after a stall.
                self.next_due[msg_id] = max(t + interval, now_s - interval)
        return out

    def queue(self, msg) -> None:
        data = self.codec.pack(msg, mavlink1=not self.v2)
        self._out.append(data)
        self._out_len += len(data)

    def flush(self, counters: EndpointCounters, to: tuple[str, int] | None = None) -> None:
        """Send what is queued, packed into datagrams, to the peer (or to ``to``)."""
        remote = to or self.remote
        if not self._out or remote is None:
            self._out.clear()
            self._out_len = 0
            return
        chunk: list[bytes] = []
        size = 0
        for data in self._out:
            if size + len(data) > _MAX_DATAGRAM and chunk:
                self._send(b"".join(chunk), counters, remote)
                chunk, size = [], 0
            chunk.append(data)
            size += len(data)
        if chunk:
            self._send(b"".join(chunk), counters, remote)
        self._out.clear()
        self._out_len = 0

    def _send(self, datagram: bytes, counters: EndpointCounters, remote: tuple[str, int]) -> None:
        try:
            self.sock.sendto(datagram, remote)
        except OSError:  # ICMP port unreachable from an earlier send, full buffers, ...
            counters.send_errors += 1

    def receive(self, max_datagrams: int) -> list[tuple[bytes, tuple[str, int]]]:
        out = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send: nothing to read
                continue
            out.append((data, addr))
        return out

    def close(self) -> None:
        self.sock.close()
