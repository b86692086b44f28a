"""Two OS processes with their own Zenoh sessions on loopback (explicit TCP endpoints, no scouting)."""

from __future__ import annotations

import dataclasses
import signal
import threading
import time

import pytest
from netutil import Child, loopback_endpoint, wait_until

from protocol.fuzzing import random_message
from protocol.messages import MessageKind
from protocol.transport import PublishOutcome, Transport
from protocol.zenoh_config import RateLimits, TransportConfig

pytestmark = [pytest.mark.network, pytest.mark.slow]
SWARM = "xp"
UNLIMITED = RateLimits(**{f"{k.value}_hz": 0.0 for k in MessageKind})

# A child that echoes every message of agent "a" back as agent "b" (ground truth: seq + 1).
ECHO = r"""
import dataclasses, sys
from protocol.messages import MessageKind
from protocol.transport import Transport
from protocol.zenoh_config import RateLimits, TransportConfig
unlimited = RateLimits(**{f"{k.value}_hz": 0.0 for k in MessageKind})
t = Transport("xp", TransportConfig(listen=("tcp/127.0.0.1:0",), connect=(sys.argv[1],), rate_limits=unlimited))
def echo(msg):
    if msg.KIND is MessageKind.TRUTH:
        if msg.seq % 2 == 0:
            t.publish(dataclasses.replace(msg, seq=msg.seq + 1))
    else:
        t.publish(dataclasses.replace(msg, agent="b"))
for kind in MessageKind:
    t.subscribe(kind, echo, agent=None if kind is MessageKind.TRUTH else "a")
t.declare_alive("b")
print("READY", flush=True)
sys.stdin.read()
t.close()
print("BYE", flush=True)
"""

# A child that is present under the id argv[2] until it is killed.
ALIVE = r"""
import sys, time
from protocol.transport import Transport
from protocol.zenoh_config import TransportConfig
cfg = TransportConfig(listen=("tcp/127.0.0.1:0",), connect=(sys.argv[1],), lease_ms=int(sys.argv[3]))
t = Transport("xp", cfg)
t.declare_alive(sys.argv[2])
print("READY", flush=True)
sys.stdin.read()
"""

# A child that prints the seq of every FeatureMap it receives (no shared memory: real TCP).
SINK = r"""
import sys
from protocol.messages import MessageKind
from protocol.transport import Transport
from protocol.zenoh_config import TransportConfig
t = Transport("xp", TransportConfig(listen=("tcp/127.0.0.1:0",), connect=(sys.argv[1],), shared_memory=False))
t.subscribe(MessageKind.FEATURES, lambda m: print("GOT", m.seq, flush=True))
t.declare_alive("sink")
print("READY", flush=True)
sys.stdin.read()
"""


# A child that uses every feature of the transport, then simply ends without closing it.
FORGETFUL = r"""
import sys
from protocol.messages import MessageKind
from protocol.transport import Transport
from protocol.zenoh_config import TransportConfig
t = Transport("xp", TransportConfig(listen=("tcp/127.0.0.1:0",), connect=(sys.argv[1],)))
# Callbacks that stay registered, but print nothing: a presence callback (its own token's join)
# printing from a Zenoh thread could interleave with READY on the same line and hide it.
t.subscribe(MessageKind.STATUS, lambda msg: None)
t.watch_presence(lambda agent: None, lambda agent: None)
t.declare_alive("forgetful")
print("READY", flush=True)
"""


class Presence:
    def __init__(self, transport: Transport):
        self.events: list[tuple[str, str, float]] = []
        self.lock = threading.Lock()
        transport.watch_presence(lambda a: self._add("join", a), lambda a: self._add("leave", a))

    def _add(self, what, agent):
        with self.lock:
            self.events.append((what, agent, time.monotonic()))

    def when(self, what, agent):
        with self.lock:
            return next((t for w, a, t in self.events if (w, a) == (what, agent)), None)


def _expected_echo(msg):
    if msg.KIND is MessageKind.TRUTH:
        return dataclasses.replace(msg, seq=msg.seq + 1)
    return dataclasses.replace(msg, agent="b")


def test_two_processes_exchange_every_message_type_both_ways(rng):
    endpoint = loopback_endpoint()
    cfg = TransportConfig(listen=(endpoint,), rate_limits=UNLIMITED)
    with Transport(SWARM, cfg) as t, Child(ECHO, endpoint) as child:
        echoes: dict[MessageKind, list] = {k: [] for k in MessageKind}
        for kind in MessageKind:
            t.subscribe(kind, echoes[kind].append, agent=None if kind is MessageKind.TRUTH else "b")
        presence = Presence(t)
        child.expect("READY")
        wait_until(lambda: presence.when("join", "b"), 20.0, what="echo peer present")
        sent = {
            MessageKind.VIO: random_message(MessageKind.VIO, rng, agent="a", m=300, with_ids=True),
            MessageKind.FEATURES: random_message(MessageKind.FEATURES, rng, agent="a", m=1000, with_ids=False),
            MessageKind.DEPTH: random_message(MessageKind.DEPTH, rng, agent="a", image_hw=(120, 160)),
            MessageKind.TRAJECTORY: random_message(MessageKind.TRAJECTORY, rng, agent="a"),
            MessageKind.STATUS: random_message(MessageKind.STATUS, rng, agent="a"),
        }
        truth = random_message(MessageKind.TRUTH, rng)
        sent[MessageKind.TRUTH] = dataclasses.replace(truth, seq=truth.seq - truth.seq % 2)
        expected = {kind: _expected_echo(msg) for kind, msg in sent.items()}

        def all_echoed():
            missing = [k for k in MessageKind if expected[k] not in echoes[k]]
            for kind in missing:  # declarations propagate asynchronously: resend until echoed
                assert t.publish(sent[kind]) is PublishOutcome.SENT
            return not missing

        wait_until(all_echoed, 30.0, interval_s=0.3, what="echo of every message type")
        for kind in MessageKind:
            assert all(m == expected[kind] for m in echoes[kind] if kind is not MessageKind.TRUTH)
        assert not t.stats()["dropped"]
        child.proc.stdin.close()
        child.expect("BYE")
        assert child.wait() == 0


def test_a_killed_process_is_reported_gone_and_others_stay(record_property):
    endpoint = loopback_endpoint()
    with Transport(SWARM, TransportConfig(listen=(endpoint,))) as t, \
            Child(ALIVE, endpoint, "doomed", "3000") as doomed, Child(ALIVE, endpoint, "steady", "3000") as steady:
        presence = Presence(t)
        doomed.expect("READY")
        steady.expect("READY")
        wait_until(lambda: presence.when("join", "doomed") and presence.when("join", "steady"), 20.0)
        killed_at = time.monotonic()
        doomed.signal(signal.SIGKILL)
        left_at = wait_until(lambda: presence.when("leave", "doomed"), 15.0, what="leave after SIGKILL")
        record_property("leave_after_sigkill_s", round(left_at - killed_at, 4))
        print(f"\nleave reported {left_at - killed_at:.3f} s after SIGKILL")
        time.sleep(0.5)
        assert presence.when("leave", "steady") is None


def test_a_frozen_process_is_reported_gone_after_its_lease(record_property):
    """SIGSTOP keeps the TCP link open but silent: only the lease can reveal it."""
    endpoint = loopback_endpoint()
    with Transport(SWARM, TransportConfig(listen=(endpoint,))) as t, Child(ALIVE, endpoint, "frozen", "1000") as frozen:
        presence = Presence(t)
        frozen.expect("READY")
        wait_until(lambda: presence.when("join", "frozen"), 20.0)
        stopped_at = time.monotonic()
        frozen.signal(signal.SIGSTOP)
        left_at = wait_until(lambda: presence.when("leave", "frozen"), 15.0, what="leave after the lease")
        record_property("leave_after_sigstop_s", round(left_at - stopped_at, 4))
        print(f"\nleave reported {left_at - stopped_at:.3f} s after SIGSTOP (lease 1.0 s)")
        frozen.signal(signal.SIGCONT)


def test_a_stalled_receiver_neither_blocks_the_publisher_nor_loses_the_link(rng):
    endpoint = loopback_endpoint()
    cfg = TransportConfig(listen=(endpoint,), shared_memory=False, rate_limits=UNLIMITED)
    with Transport(SWARM, cfg) as t, Child(SINK, endpoint) as sink:
        presence = Presence(t)
        sink.expect("READY")
        wait_until(lambda: presence.when("join", "sink"), 20.0)
        big = random_message(MessageKind.FEATURES, rng, agent="a", m=10_000, with_ids=False)  # 1.4 MB
        wait_until(lambda: t.publish(dataclasses.replace(big, seq=0)) and _got(sink, 0), 20.0, interval_s=0.2)
        sink.signal(signal.SIGSTOP)  # the receiver stops reading; its socket buffers fill up
        outcomes: list[PublishOutcome] = []
        publisher = threading.Thread(target=lambda: outcomes.extend(
            t.publish(dataclasses.replace(big, seq=i)) for i in range(1, 41)), daemon=True)
        publisher.start()
        publisher.join(30.0)  # with congestion control BLOCK this would hang until the link died
        assert not publisher.is_alive() and outcomes == [PublishOutcome.SENT] * 40
        sink.signal(signal.SIGCONT)
        # The link survived: fresh maps get through, and the sink never left.
        wait_until(lambda: t.publish(dataclasses.replace(big, seq=1000)) and _got(sink, 1000), 20.0,
                   interval_s=0.2, what="delivery after the stall")
        assert presence.when("leave", "sink") is None
        received = [int(line.split()[1]) for line in sink.history if line.startswith("GOT")]
        assert received == sorted(received) and len(set(received) & set(range(1, 41))) < 40


def _got(child: Child, seq: int) -> bool:
    child.drain()
    return f"GOT {seq}" in child.history


def test_a_process_that_never_closes_its_transport_still_exits():
    endpoint = loopback_endpoint()
    with Transport(SWARM, TransportConfig(listen=(endpoint,))) as t, Child(FORGETFUL, endpoint) as child:
        presence = Presence(t)
        child.expect("READY")
        code = child.wait(20.0)
        assert code == 0, child.stderr[-2000:]
        wait_until(lambda: presence.when("leave", "forgetful") or not presence.when("join", "forgetful"), 10.0)
