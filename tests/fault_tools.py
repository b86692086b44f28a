"""Fault injectors for the end-to-end fault tests (imported by test_faults_e2e.py; holds no tests).

* :class:`UdpRelay`: a user-space UDP relay between a simulated vehicle and its agent that can
  black-hole both directions for a while (a MAVLink radio link dropping out);
* :class:`Replayer`: a Zenoh session that captures a neighbour's FeatureMap and TrajectoryPlan
  messages and publishes them again on that neighbour's keys, as duplicates, in reversed order
  and long after they were sent;
* :class:`Rogue`: a Zenoh session that publishes, under valid ids of its own, maps that are
  wildly wrong: a real neighbour's map moved by metres and turned, and one with random
  descriptors.
"""

from __future__ import annotations

import collections
import dataclasses
import select
import socket
import threading
import time

import numpy as np

from agent.geometry import make_transform, rot_z
from protocol.messages import FeatureMap, MessageKind
from protocol.transport import Transport
from protocol.zenoh_config import RateLimits, TransportConfig

LOCAL = "127.0.0.1"


class UdpRelay:
    """Relays datagrams between ``listen_port`` (where the vehicle sends) and the agent's
    ``agent_port``; :meth:`blackhole` drops everything in both directions for a while."""

    def __init__(self, listen_port: int, agent_port: int):
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind((LOCAL, listen_port))
        self.agent_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.agent_side.bind((LOCAL, 0))
        self.agent = (LOCAL, agent_port)
        self.vehicle: tuple[str, int] | None = None
        self._drop_until = 0.0
        self.relayed = self.dropped = 0
        self.blackholes: list[tuple[int, int]] = []  # (start, end) wall-clock ns of each outage
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)

    def start(self) -> UdpRelay:
        self._thread.start()
        return self

    def blackhole(self, seconds: float) -> None:
        now = time.monotonic()
        self._drop_until = now + seconds
        self.blackholes.append((time.time_ns(), time.time_ns() + int(seconds * 1e9)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vehicle_side.close()
        self.agent_side.close()

    def _run(self) -> None:
        socks = [self.vehicle_side, self.agent_side]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for src in ready:
                try:
                    data, addr = src.recvfrom(65535)
                except OSError:
                    continue
                if src is self.vehicle_side:
                    self.vehicle = addr
                    dst, target = self.agent_side, self.agent
                else:
                    dst, target = self.vehicle_side, self.vehicle
                if target is None or time.monotonic() < self._drop_until:
                    self.dropped += 1
                    continue
                try:
                    dst.sendto(data, target)
                    self.relayed += 1
                except OSError:
                    pass


def _session(swarm: str, endpoint: str) -> Transport:
    """A peer session on the swarm's endpoint without rate limits (an attacker has none)."""
    limits = RateLimits(**{f"{k.value}_hz": 0.0 for k in MessageKind})
    return Transport(swarm, TransportConfig(connect=(endpoint,), rate_limits=limits))


class Replayer:
    """Captures ``victim``'s maps and plans; while :meth:`active`, right after each new one and
    every 0.1 s it publishes on the victim's keys the newest again (a duplicate), the six before it
    newest-first (out of order) and one captured more than five seconds earlier (stale: a plan then
    has ended seconds ago).

    Right after a capture, not only on a clock of its own: the replays then arrive last, until
    the victim's next genuine message, which is the worst case for a receiver whose inbox kept
    the last arrival per sender and kind (it read almost only replays; in one CI run the
    restarted a0 never took a genuine map of a1 again). An agent's inbox now keeps the newest by
    stamp and counts the older arrivals (protocol.inbox). The clock stays for plans: the victim
    republishes a kept plan unchanged, which is no new capture (it cannot be told from our own
    replays coming back), so new plans alone can be too rare to replay.
    """

    def __init__(self, swarm: str, endpoint: str, victim: str):
        self.victim = victim
        self.transport = _session(swarm, endpoint)
        self._lock = threading.Lock()
        self._captured = {k: collections.deque(maxlen=100) for k in (MessageKind.FEATURES, MessageKind.TRAJECTORY)}
        self._seen: collections.deque = collections.deque(maxlen=400)  # our own replays come back: skip them
        for kind in self._captured:
            self.transport.subscribe(kind, self._capture, agent=victim)
        self.sent = collections.Counter()
        self._kick = threading.Event()
        self._active = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replayer", daemon=True)
        self._thread.start()

    def _capture(self, msg) -> None:
        key = (msg.KIND, getattr(msg, "stamp_ns", None) or msg.t_start_ns, msg.seq)
        with self._lock:
            if key in self._seen:
                return
            self._seen.append(key)
            self._captured[msg.KIND].append((time.monotonic(), msg))
        self._kick.set()

    def active(self, on: bool) -> None:
        (self._active.set if on else self._active.clear)()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._kick.wait(0.1)
            self._kick.clear()
            if not self._active.is_set():
                continue
            now = time.monotonic()
            with self._lock:
                batches = {k: list(v) for k, v in self._captured.items()}
            for kind, items in batches.items():
                if len(items) < 8:
                    continue
                msgs = [m for _, m in items]
                old = [m for t, m in items if now - t > 5.0]
                self._send(kind, "duplicate", [msgs[-1]])
                self._send(kind, "reordered", msgs[-7:-1][::-1])
                if old:
                    self._send(kind, "stale", [old[-1]])

    def _send(self, kind, what: str, msgs) -> None:
        for m in msgs:
            self.transport.publish(m)
            self.sent[f"{kind.value}_{what}"] += 1

    def close(self) -> None:
        self._stop.set()
        self._kick.set()
        self._thread.join(timeout=2.0)
        self.transport.close()


class Rogue:
    """Publishes wildly wrong maps at 10 Hz under its own valid ids, built from ``source``'s
    latest map: ``rogue-shift`` moved 6 m and turned 45 degrees, ``rogue-noise`` with random
    descriptors. Stamps are current, so only their content gives them away."""

    SHIFT = make_transform(rot_z(np.pi / 4), [6.0, -3.0, 0.5])
    IDS = ("rogue-shift", "rogue-noise")

    def __init__(self, swarm: str, endpoint: str, source: str, seed: int = 7):
        self.transport = _session(swarm, endpoint)
        self._rng = np.random.default_rng(seed)
        self._latest: FeatureMap | None = None
        self._lock = threading.Lock()
        self.transport.subscribe(MessageKind.FEATURES, self._capture, agent=source)
        self.sent = 0
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rogue", daemon=True)
        self._thread.start()

    def _capture(self, msg: FeatureMap) -> None:
        with self._lock:
            self._latest = msg

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            with self._lock:
                src = self._latest
            if src is None:
                continue
            stamp = time.time_ns()
            shifted = dataclasses.replace(src, agent=self.IDS[0], seq=self._seq, stamp_ns=stamp,
                                          T_W_B=self.SHIFT @ src.T_W_B)
            noise = dataclasses.replace(src, agent=self.IDS[1], seq=self._seq, stamp_ns=stamp,
                                        descriptors=self._rng.integers(0, 256, src.descriptors.shape, dtype=np.uint8))
            for m in (shifted, noise):
                self.transport.publish(m)
                self.sent += 1
            self._seq += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.transport.close()
