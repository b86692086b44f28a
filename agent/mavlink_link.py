"""The client side of one MAVLink link: a transport opened by URL and a command sender.

:class:`MavlinkTransport` opens any pymavlink connection string (``udpin:``, ``udpout:``,
``tcp:``, serial devices) and uses it only to move bytes; framing is
:class:`agent.mavlink_wire.MavlinkCodec`'s. :class:`CommandSender` runs MAVLink's command
protocol. Neither is thread-safe: the thread that owns the link drives both.
"""

from __future__ import annotations

import collections
import math
import socket
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2


@dataclass
class _Command:
    """One queued COMMAND_LONG and its retry state."""

    command: int
    params: tuple[float, ...]
    on_done: Callable[[int | None], None]  # MAV_RESULT, or None after the last timeout
    attempts: int = 0
    sent_at: float = -math.inf
    not_before: float = -math.inf


class CommandSender:
    """COMMAND_LONG with MAVLink's command protocol, one command in flight at a time.

    A command is resent (confirmation incremented) after ``timeout_s`` without an ACK, at most
    ``retries`` times; TEMPORARILY_REJECTED is retried after ``rejected_retry_s`` (same budget);
    IN_PROGRESS extends the wait. ``on_done(result)`` receives the final MAV_RESULT, or None
    after the last timeout. ``send(command, confirmation, params)`` puts one COMMAND_LONG on the
    wire. Call :meth:`step` regularly (not while the link is down: nothing then times out).
    """

    def __init__(self, send: Callable[[int, int, tuple[float, ...]], None], *, source_system: int,
                 timeout_s: float, retries: int, rejected_retry_s: float):
        self._send = send
        self._source_system = source_system
        self.timeout_s = timeout_s
        self.retries = retries
        self.rejected_retry_s = rejected_retry_s
        self._queue: collections.deque[_Command] = collections.deque()
        self._inflight: _Command | None = None

    @property
    def busy(self) -> bool:
        """A command is in flight or waiting."""
        return self._inflight is not None or bool(self._queue)

    def queue(self, command: int, params: tuple[float, ...], on_done: Callable[[int | None], None]) -> None:
        self._queue.append(_Command(command, tuple(params) + (0.0,) * (7 - len(params)), on_done))

    def clear(self) -> None:
        """Forget waiting commands (the one in flight still gets its ACK handled)."""
        self._queue.clear()

    def on_ack(self, msg, now: float) -> None:
        cmd = self._inflight
        if cmd is None or msg.command != cmd.command:
            return
        # MAVLink 1 ACKs carry no target; MAVLink 2 ones must be for us (or broadcast).
        if getattr(msg, "target_system", 0) not in (0, self._source_system):
            return
        result = int(msg.result)
        if result == mavlink2.MAV_RESULT_IN_PROGRESS:
            cmd.sent_at = now  # the autopilot is working on it: keep waiting
            return
        self._inflight = None
        if result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED and cmd.attempts <= self.retries:
            cmd.not_before = now + self.rejected_retry_s
            cmd.sent_at = -math.inf
            self._queue.appendleft(cmd)
            return
        cmd.on_done(result)

    def step(self, now: float) -> None:
        cmd = self._inflight
        if cmd is not None:
            if now - cmd.sent_at >= self.timeout_s:
                if cmd.attempts > self.retries:
                    self._inflight = None
                    cmd.on_done(None)
                else:
                    self._transmit(cmd, now)
            return
        if self._queue and self._queue[0].not_before <= now:
            self._inflight = self._queue.popleft()
            self._transmit(self._inflight, now)

    def _transmit(self, cmd: _Command, now: float) -> None:
        self._send(cmd.command, min(cmd.attempts, 255), cmd.params)
        cmd.attempts += 1
        cmd.sent_at = now


class MavlinkTransport:
    """A pymavlink connection used for its transport only (framing is :class:`MavlinkCodec`'s).

    On UDP the client answers only its vehicle: with ``udpin`` the peer is the address the
    target's heartbeat came from (pymavlink would send to every address it ever heard from).
    """

    def __init__(self, url: str, *, baud: int = 921600, source_system: int = 255, source_component: int = 191):
        self.conn = mavutil.mavlink_connection(url, baud=baud, source_system=source_system,
                                               source_component=source_component, autoreconnect=True)
        self.udp = isinstance(self.conn, mavutil.mavudp)
        self.listening = self.udp and self.conn.udp_server
        self.peer: tuple[str, int] | None = None
        if self.udp and not self.listening:
            host, port = self.conn.destination_addr
            self.peer = (socket.gethostbyname(host), port)

    @property
    def local_port(self) -> int | None:
        """The bound UDP port (useful with ``udpin:host:0``)."""
        return self.conn.port.getsockname()[1] if self.udp else None

    def fileno(self) -> int | None:
        port = getattr(self.conn, "port", None)
        try:
            return port.fileno() if hasattr(port, "fileno") else self.conn.fd
        except (OSError, ValueError):
            return None

    def read(self) -> list[tuple[bytes, tuple[str, int] | None]]:
        chunks = []
        for _ in range(256):
            if self.udp:
                try:
                    data, addr = self.conn.port.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:  # ICMP from an earlier send: nothing to read
                    continue
                chunks.append((data, addr))
            else:
                data = self.conn.recv(4096)
                if not data:
                    break
                chunks.append((data if isinstance(data, bytes) else bytes(data, "latin-1"), None))
        return chunks

    def write(self, data: bytes) -> None:
        if self.udp:
            if self.peer is not None:
                self.conn.port.sendto(data, self.peer)
        else:
            self.conn.write(data)

    def close(self) -> None:
        self.conn.close()
