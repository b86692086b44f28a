"""The transport between two Zenoh sessions of this process, linked over loopback TCP."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np
import pytest
from netutil import loopback_endpoint, wait_until

from protocol.codec import DecodeLimits, encode
from protocol.fuzzing import random_message
from protocol.messages import AgentStatus, MessageKind
from protocol.transport import PublishOutcome, Transport
from protocol.zenoh_config import RateLimits, TransportConfig

pytestmark = pytest.mark.network
SWARM = "t1"
UNLIMITED = RateLimits(**{f"{k.value}_hz": 0.0 for k in MessageKind})


def _open_pair(sender_cfg=None, receiver_cfg=None, **kw):
    endpoint = loopback_endpoint()
    receiver = Transport(SWARM, dataclasses.replace(receiver_cfg or TransportConfig(), listen=(endpoint,)))
    sender = Transport(SWARM, dataclasses.replace(sender_cfg or TransportConfig(rate_limits=UNLIMITED),
                                                  listen=("tcp/127.0.0.1:0",), connect=(endpoint,)), **kw)
    wait_until(lambda: list(receiver.session.info.peers_zid()), 10.0, what="sessions connected")
    return sender, receiver


@pytest.fixture
def pair():
    sender, receiver = _open_pair()
    yield sender, receiver
    sender.close()
    receiver.close()


class Collector:
    def __init__(self):
        self.items = []
        self.lock = threading.Lock()

    def __call__(self, msg):
        with self.lock:
            self.items.append(msg)

    def seqs(self):
        with self.lock:
            return [m.seq for m in self.items]


def status(seq: int, agent: str = "a0") -> AgentStatus:
    return AgentStatus(agent=agent, seq=seq, stamp_ns=seq, mode="flying", goal_W=[1, 2, 3], p_W=[0, 0, 1],
                       health=1, counters={})


def _until_received(sender, collector, make, timeout_s=10.0):
    """Publish fresh messages until one arrives (subscriptions propagate asynchronously)."""
    seq = 10**9

    def attempt():
        nonlocal seq
        seq += 1
        sender.publish(make(seq))
        return wait_until_quiet(lambda: seq in collector.seqs(), 0.1)

    wait_until(attempt, timeout_s, 0.0, what="first delivery")
    return seq


def wait_until_quiet(predicate, timeout_s):
    try:
        return wait_until(predicate, timeout_s)
    except TimeoutError:
        return False


def test_every_kind_arrives_intact_and_keys_follow_the_message(pair, rng):
    sender, receiver = pair
    got = {kind: Collector() for kind in MessageKind}
    for kind in MessageKind:
        receiver.subscribe(kind, got[kind])
    _until_received(sender, got[MessageKind.STATUS], status)
    sent = {kind: random_message(kind, rng, agent="a0") for kind in MessageKind}
    for msg in sent.values():
        assert sender.publish(msg) is PublishOutcome.SENT
    for kind, msg in sent.items():
        wait_until(lambda k=kind, m=msg: m in got[k].items, 10.0, what=f"{kind.value} delivered")
    assert sender.key_of(sent[MessageKind.FEATURES]) == "covis/t1/agent/a0/features"
    assert sender.key_of(sent[MessageKind.TRUTH]) == "covis/t1/sim/truth"
    assert sender.stats()["published"]["features"] == 1


def test_agent_filter_receives_only_that_agent(pair):
    sender, receiver = pair
    only_a1, everyone = Collector(), Collector()
    receiver.subscribe(MessageKind.STATUS, only_a1, agent="a1")
    receiver.subscribe(MessageKind.STATUS, everyone)
    _until_received(sender, only_a1, lambda s: status(s, "a1"))
    sender.publish(status(1, "a0"))
    sender.publish(status(2, "a1"))
    wait_until(lambda: 2 in only_a1.seqs() and {1, 2} <= set(everyone.seqs()), 10.0)
    assert all(m.agent == "a1" for m in only_a1.items)


def test_bad_samples_are_dropped_counted_and_logged_once(rng, caplog):
    # a queue deep enough for the whole burst: this test counts every sample
    sender, receiver = _open_pair(receiver_cfg=TransportConfig(subscriber_queue=64))
    try:
        _check_bad_samples(sender, receiver, rng, caplog)
    finally:
        sender.close()
        receiver.close()


def _check_bad_samples(sender, receiver, rng, caplog):
    got = Collector()
    receiver.subscribe(MessageKind.FEATURES, got)
    fmap = random_message(MessageKind.FEATURES, rng, m=3, agent="a0")
    _until_received(sender, got, lambda s: dataclasses.replace(fmap, seq=s))
    raw = sender.session
    bad = [
        ("covis/t1/agent/a0/features", b"\x00garbage", "DecodeError:payload"),
        ("covis/t1/agent/a0/features", encode(dataclasses.replace(fmap, agent="a9")), "agent_mismatch"),
        ("covis/t1/agent/a0/features", encode(status(5)), "kind_mismatch"),
        ("covis/t1/agent/Bad/features", encode(fmap), "KeyExprError:key"),
        ("covis/t1/agent/a0/features", encode(fmap)[:-3], "DecodeError:payload"),
    ]
    with caplog.at_level(logging.WARNING, logger="covis.transport"):
        for round_ in range(2):
            for key, payload, _ in bad:
                raw.put(key, payload)
            raw.delete("covis/t1/agent/a0/features")
            sender.publish(dataclasses.replace(fmap, seq=round_))  # good ones keep arriving
        wait_until(lambda: {0, 1} <= set(got.seqs()), 10.0, what="good maps after bad ones")
        wait_until(lambda: sum(receiver.stats()["dropped"].get("features", {}).values()) == 12, 10.0)
    dropped = receiver.stats()["dropped"]["features"]
    assert dropped == {"DecodeError:payload": 4, "agent_mismatch": 2, "kind_mismatch": 2, "KeyExprError:key": 2,
                       "delete": 2}
    warnings = [r for r in caplog.records if r.name == "covis.transport"]
    assert len(warnings) == len(dropped)  # once per reason, however often it happens
    assert all(m.agent == "a0" for m in got.items)
    counters = receiver.counters()
    assert counters["drop.features.agent_mismatch"] == 2 and counters["rx.features"] == len(got.items)
    AgentStatus(agent="b0", seq=0, stamp_ns=0, mode="flying", goal_W=[0, 0, 0], p_W=[0, 0, 0], health=0,
                counters=counters)  # the flat counters fit an AgentStatus


def test_oversized_samples_are_refused_before_decoding(rng):
    sender, receiver = _open_pair(receiver_cfg=TransportConfig(decode_limits=DecodeLimits(max_bytes=4096)))
    try:
        got = Collector()
        receiver.subscribe(MessageKind.STATUS, got)
        _until_received(sender, got, status)
        sender.session.put("covis/t1/agent/a0/status", b"\x00" * 5000)
        wait_until(lambda: receiver.stats()["dropped"].get("status"), 10.0)
        assert receiver.stats()["dropped"]["status"] == {"LimitError:payload": 1}
    finally:
        sender.close()
        receiver.close()


def test_a_raising_callback_is_counted_and_does_not_stop_delivery(pair, caplog):
    sender, receiver = pair
    got = Collector()

    def fragile(msg):
        got(msg)
        if msg.seq in (1, 3):
            raise RuntimeError("subscriber bug")

    receiver.subscribe(MessageKind.STATUS, fragile)
    _until_received(sender, got, status)
    with caplog.at_level(logging.ERROR, logger="covis.transport"):
        for seq in (1, 3, 4):
            sender.publish(status(seq))
        wait_until(lambda: 4 in got.seqs(), 10.0)
    assert receiver.stats()["callback_errors"] == {"status": 2}
    errors = [r for r in caplog.records if r.name == "covis.transport"]
    assert len(errors) == 1 and errors[0].exc_info is not None


def test_rate_limit_drops_and_counts_publishes_faster_than_the_limit():
    clock = {"now": 0}
    sender, receiver = _open_pair(sender_cfg=TransportConfig(rate_limits=RateLimits(status_hz=10.0, burst=2)),
                                  clock=lambda: clock["now"])
    try:
        got = Collector()
        receiver.subscribe(MessageKind.STATUS, got)
        _until_received(sender, got, lambda s: status(s, "probe"))  # a different key: its own bucket
        outcomes = [sender.publish(status(i)) for i in range(5)]  # at t = 0
        clock["now"] = 100_000_000  # one period later: one token back
        outcomes += [sender.publish(status(5)), sender.publish(status(6))]
        clock["now"] = 250_000_000
        outcomes.append(sender.publish(status(7)))
        sent = [i for i, o in enumerate(outcomes) if o is PublishOutcome.SENT]
        assert sent == [0, 1, 5, 7]
        assert all(o is PublishOutcome.RATE_LIMITED for i, o in enumerate(outcomes) if i not in sent)
        assert sender.stats()["rate_limited"] == {"status": 4}
        wait_until(lambda: 7 in got.seqs(), 10.0)
        assert sorted(s for s in got.seqs() if s < 10**9) == sent
    finally:
        sender.close()
        receiver.close()


def test_a_stalled_subscriber_neither_blocks_the_publisher_nor_loses_the_latest(pair):
    sender, receiver = pair
    got, release = Collector(), threading.Event()

    def stalled(msg):
        got(msg)
        release.wait(30.0)

    receiver.subscribe(MessageKind.STATUS, stalled)
    _until_received(sender, got, status)  # the worker is now stuck in the callback
    n = 300
    outcomes = [sender.publish(status(i)) for i in range(n)]
    assert all(o is PublishOutcome.SENT for o in outcomes)
    time.sleep(1.0)  # let all of them reach the receiver's ring while its worker is stuck
    release.set()
    wait_until(lambda: n - 1 in got.seqs(), 10.0, what="the latest status")
    delivered = [s for s in got.seqs() if s < n]
    assert delivered == sorted(delivered)  # order kept, oldest dropped
    assert len(delivered) < n // 2


def test_presence_reports_present_joining_and_leaving_agents():
    endpoint = loopback_endpoint()
    watcher = Transport(SWARM, TransportConfig(listen=(endpoint,)))
    member = Transport(SWARM, TransportConfig(listen=("tcp/127.0.0.1:0",), connect=(endpoint,)))
    try:
        member.declare_alive("a0")  # before the watch exists: reported from history
        wait_until(lambda: list(watcher.session.info.peers_zid()), 10.0)
        events = Collector()
        watch = watcher.watch_presence(lambda a: events(("join", a)), lambda a: events(("leave", a)))
        wait_until(lambda: ("join", "a0") in events.items, 10.0, what="historical join")
        token = member.declare_alive("a1")
        wait_until(lambda: ("join", "a1") in events.items, 10.0)
        token.undeclare()
        wait_until(lambda: ("leave", "a1") in events.items, 10.0)
        assert watch.present() == {"a0"}
        member.close()
        wait_until(lambda: ("leave", "a0") in events.items, 10.0)
        assert watch.present() == set()
        assert events.items.count(("join", "a0")) == 1
    finally:
        member.close()
        watcher.close()


def test_closed_transport_refuses_use_and_closes_twice(rng):
    t = Transport(SWARM, TransportConfig(listen=("tcp/127.0.0.1:0",)))
    t.subscribe(MessageKind.STATUS, lambda m: None)
    t.close()
    t.close()
    assert t.closed
    with pytest.raises(RuntimeError):
        t.publish(status(0))
    with pytest.raises(ValueError):
        Transport.subscribe(t, MessageKind.TRUTH, print, agent="a0")


def test_locators_come_from_the_admin_space():
    endpoint = loopback_endpoint()
    with Transport(SWARM, TransportConfig(listen=(endpoint,), admin_space=True)) as t:
        assert endpoint in t.locators()
    with Transport(SWARM, TransportConfig(listen=("tcp/127.0.0.1:0",))) as t:
        assert t.locators() == [] and 0 < int(t.zid, 16) < 2**128  # hex, leading zeros dropped


def test_subscribers_see_the_same_arrays_the_publisher_sent(pair, rng):
    sender, receiver = pair
    got = Collector()
    receiver.subscribe(MessageKind.FEATURES, got)
    fmap = random_message(MessageKind.FEATURES, rng, m=2000, agent="a0", with_ids=True)
    _until_received(sender, got, lambda s: dataclasses.replace(fmap, seq=s))
    last = got.items[-1]
    np.testing.assert_array_equal(last.point_cov_B, fmap.point_cov_B)
    assert last.landmark_ids.dtype == np.int64 and not last.points_B.flags.writeable


def test_a_taken_listen_port_is_a_config_error():
    import socket

    from protocol.errors import ConfigError

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        with pytest.raises(ConfigError, match="Address already in use") as info:
            Transport(SWARM, TransportConfig(listen=(endpoint,)))
    assert info.value.field == "transport.listen" and "\n" not in str(info.value)
