"""Transport parts without a network: config, Zenoh config mapping, rate limiter, inbox."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import threading
from fractions import Fraction

import numpy as np
import pytest
import zenoh

from protocol.codec import DecodeLimits
from protocol.config import config_from_dict, load_config
from protocol.errors import ConfigError
from protocol.fuzzing import random_message
from protocol.inbox import TRUTH_SLOT, LatestInbox
from protocol.messages import MessageKind
from protocol.qos import KIND_QOS, TokenBucket
from protocol.zenoh_config import Mode, RateLimits, TransportConfig, build_zenoh_config, zenoh_config_entries

# --- TransportConfig ----------------------------------------------------------------------


def test_transport_config_loads_from_toml(tmp_path):
    path = tmp_path / "swarm.toml"
    path.write_text(
        '[transport]\nmode = "client"\n'
        'connect = ["tcp/10.0.0.1:7447", "tls/[fe80::1]:7447", "tcp/router.local:7447"]\n'
        "lease_ms = 2000\n"
        "[transport.rate_limits]\nfeatures_hz = 12.5\n"
        "[transport.decode_limits]\nmax_features = 9000\n")
    cfg = load_config(TransportConfig, path, section="transport")
    assert cfg.mode is Mode.CLIENT and cfg.connect[1] == "tls/[fe80::1]:7447" and cfg.lease_ms == 2000
    assert cfg.rate_limits.features_hz == 12.5 and cfg.rate_limits.status_hz == RateLimits().status_hz
    assert cfg.decode_limits == DecodeLimits(max_features=9000)
    assert not cfg.multicast_scouting and cfg.shared_memory


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"listen": ["tcp/127.0.0.1"]}, "listen[0]"),
        ({"listen": ["tcp/127.0.0.1:99999"]}, "listen[0]"),
        ({"connect": ["tcp/127.0.0.1:7447", "http/x:80"]}, "connect[1]"),
        ({"connect": ["tcp/[not-ipv6]:7447"]}, "connect[0]"),
        ({"connect": ["tcp/bad_host!:7447"]}, "connect[0]"),
        ({"connect": ["tcp/host:7447 "]}, "connect[0]"),
        ({"mode": "broker"}, "mode"),
        ({"lease_ms": 10}, "lease_ms"),
        ({"subscriber_queue": 0}, "subscriber_queue"),
        ({"rate_limits": {"status_hz": -1.0}}, "rate_limits.status_hz"),
        ({"rate_limits": {"burst": 0}}, "rate_limits.burst"),
        ({"decode_limits": {"max_bytes": 0}}, "decode_limits.max_bytes"),
        ({"tls_ca": "ca.pem"}, "tls_ca"),
    ],
)
def test_bad_transport_config_names_the_field(data, field):
    with pytest.raises(ConfigError) as info:
        config_from_dict(TransportConfig, data)
    assert info.value.field == field


def test_zenoh_config_entries_map_every_setting():
    cfg = TransportConfig(mode=Mode.ROUTER, listen=("tcp/0.0.0.0:7447",), connect=("tcp/10.0.0.2:7447",),
                          multicast_scouting=True, shared_memory=False, lease_ms=1500,
                          decode_limits=DecodeLimits(max_bytes=1 << 20))
    e = zenoh_config_entries(cfg)
    assert e["mode"] == "router" and e["listen/endpoints"] == ["tcp/0.0.0.0:7447"]
    assert e["connect/endpoints"] == ["tcp/10.0.0.2:7447"] and e["connect/exit_on_failure"] is False
    assert e["scouting/multicast/enabled"] is True and e["transport/shared_memory/enabled"] is False
    assert e["transport/link/tx/lease"] == 1500
    assert e["transport/link/rx/max_message_size"] == (1 << 20) + 64 * 1024
    assert "transport/link/tls" not in e and "listen/endpoints" not in zenoh_config_entries(TransportConfig())


def test_zenoh_accepts_the_built_config_including_tls():
    cfg = TransportConfig(listen=("tls/127.0.0.1:0",), tls_ca="/ca.pem", tls_cert="/a.pem", tls_key="/a.key")
    z = build_zenoh_config(cfg)
    tls = json.loads(z.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == "/ca.pem" and tls["enable_mtls"] is True
    assert tls["connect_private_key"] == tls["listen_private_key"] == "/a.key"
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("transport/link/tx/lease")) == 3000


def test_every_kind_has_a_qos_and_small_urgent_kinds_outrank_maps():
    assert set(KIND_QOS) == set(MessageKind)
    # zenoh priorities: a lower number is more urgent
    rank = {k: int(q.priority) for k, q in KIND_QOS.items()}
    assert rank[MessageKind.TRAJECTORY] < rank[MessageKind.VIO] < rank[MessageKind.FEATURES] < rank[MessageKind.TRUTH]
    assert all(q.reliability == zenoh.Reliability.RELIABLE for q in KIND_QOS.values())


# --- TokenBucket ----------------------------------------------------------------------------


def _reference_bucket(times_ns, rate_hz, burst):
    """An independent token bucket in exact rational arithmetic."""
    tokens, last, out = Fraction(burst), None, []
    for t in times_ns:
        if last is not None and t > last:
            tokens = min(Fraction(burst), tokens + Fraction(t - last, 10**9) * Fraction(rate_hz))
        last = t if last is None else max(last, t)
        out.append(tokens >= 1)
        if out[-1]:
            tokens -= 1
    return out


def test_token_bucket_closed_form_for_a_fast_steady_publisher():
    bucket = TokenBucket(rate_hz=10.0, burst=3)
    allowed = sum(bucket.allow(k * 1_000_000) for k in range(1000))  # 1 kHz for 0.999 s
    assert allowed == 3 + 9  # the burst, then one per 100 ms


def test_token_bucket_allows_exactly_one_period_later():
    bucket = TokenBucket(rate_hz=10.0, burst=1)
    assert bucket.allow(0) and not bucket.allow(99_999_999) and bucket.allow(100_000_000)


def test_token_bucket_matches_a_reference_on_random_arrivals(rng):
    for _ in range(20):
        rate, burst = float(rng.choice([1.0, 8.0, 25.0, 100.0])), int(rng.integers(1, 5))
        times = np.cumsum(rng.exponential(scale=1e9 / (2 * rate), size=400).astype(np.int64)).tolist()
        bucket = TokenBucket(rate, burst)
        assert [bucket.allow(t) for t in times] == _reference_bucket(times, rate, burst)


def test_token_bucket_zero_rate_is_unlimited_and_a_backward_clock_adds_nothing():
    assert all(TokenBucket(0.0, 1).allow(0) for _ in range(100))
    bucket = TokenBucket(1.0, 1)
    assert bucket.allow(10**9) and not bucket.allow(0) and not bucket.allow(10**9 + 10**8)


# --- LatestInbox ----------------------------------------------------------------------------


class FakeClock:
    def __init__(self):
        self.now = 0

    def __call__(self):
        return self.now


def _maps(rng, agent, n):
    return [random_message(MessageKind.FEATURES, rng, m=2, agent=agent) for _ in range(n)]


def test_inbox_keeps_the_latest_per_kind_and_agent(rng):
    clock = FakeClock()
    inbox = LatestInbox(clock)
    a = _maps(rng, "a", 3)
    b = _maps(rng, "b", 1)
    for i, msg in enumerate(a):
        clock.now = 100 * (i + 1)
        inbox.put(msg)
    inbox(b[0])  # an inbox is a subscription callback
    plan = random_message(MessageKind.TRAJECTORY, rng, agent="a")
    inbox.put(plan)
    entry = inbox.latest(MessageKind.FEATURES, "a")
    assert entry.message == a[-1] and entry.received_ns == 300 and entry.received == 3 and entry.superseded == 2
    assert set(inbox.snapshot(MessageKind.FEATURES)) == {"a", "b"}
    assert inbox.latest(MessageKind.TRAJECTORY, "a").message == plan
    assert inbox.latest(MessageKind.FEATURES, "zz") is None


def test_take_new_returns_each_update_once(rng):
    inbox = LatestInbox()
    first, second = _maps(rng, "a", 2)
    inbox.put(first)
    assert inbox.take_new(MessageKind.FEATURES)["a"].message == first
    assert inbox.take_new(MessageKind.FEATURES) == {}
    inbox.put(second)
    assert inbox.take_new(MessageKind.TRAJECTORY) == {}
    assert inbox.take_new(MessageKind.FEATURES)["a"].superseded == 0  # it was seen before replacement
    truth = random_message(MessageKind.TRUTH, rng)
    inbox.put(truth)
    assert inbox.take_new(MessageKind.TRUTH)[TRUTH_SLOT].message == truth


def _stamped(msg, stamp_ns, seq):
    field = "t_start_ns" if msg.KIND is MessageKind.TRAJECTORY else "stamp_ns"
    return dataclasses.replace(msg, **{field: stamp_ns, "seq": seq})


@pytest.mark.parametrize("kind", [MessageKind.FEATURES, MessageKind.TRAJECTORY, MessageKind.VIO])
def test_a_newest_first_inbox_keeps_the_newest_against_replays(rng, kind):
    """A replay burst after each genuine message (the fault test's replayer) must not own the slot."""
    clock = FakeClock()
    clock.now = 10_000
    inbox = LatestInbox(clock, keep_newest=True, max_future_ns=500)
    base = random_message(kind, rng, agent="a")
    genuine = [_stamped(base, 1000 * k, k) for k in range(1, 6)]
    for k, msg in enumerate(genuine):
        inbox.put(msg)
        inbox.put(msg)  # a duplicate replaces it (same key): it proves the sender alive
        for old in genuine[:k][::-1]:  # the older ones, newest first: out of order
            inbox.put(old)
        entry = inbox.take_new(kind)["a"]
        assert entry.message.order_key == msg.order_key
    assert inbox.counts() == {f"{kind.value}_out_of_order": 10}  # 0 + 1 + 2 + 3 + 4
    assert inbox.latest(kind, "a").received == 10  # the 5 genuine and their 5 duplicates
    # A restarted sender counts seq from 0 again on a later clock: newer, accepted.
    inbox.put(_stamped(base, 6000, 0))
    assert inbox.latest(kind, "a").message.order_key == (6000, 0)


def test_a_held_message_from_the_future_does_not_lock_a_sender_out(rng):
    clock = FakeClock()
    clock.now = 10_000
    inbox = LatestInbox(clock, keep_newest=True, max_future_ns=500)
    base = random_message(MessageKind.FEATURES, rng, agent="a")
    inbox.put(_stamped(base, 10_400, 1))  # within the tolerated lead: it holds the slot
    inbox.put(_stamped(base, 10_300, 2))
    assert inbox.latest(MessageKind.FEATURES, "a").message.seq == 1
    inbox.put(_stamped(base, 90_000, 3))  # a clock far ahead: stored (dropped downstream) ...
    inbox.put(_stamped(base, 10_500, 4))  # ... but it does not block the next genuine one
    assert inbox.latest(MessageKind.FEATURES, "a").message.seq == 4
    assert inbox.counts() == {"features_out_of_order": 1}


def test_a_last_arrival_inbox_takes_older_messages_too(rng):
    inbox = LatestInbox()
    base = random_message(MessageKind.FEATURES, rng, agent="a")
    inbox.put(_stamped(base, 2000, 2))
    inbox.put(_stamped(base, 1000, 1))
    assert inbox.latest(MessageKind.FEATURES, "a").message.seq == 1 and inbox.counts() == {}


def test_discard_forgets_a_departed_agent(rng):
    inbox = LatestInbox()
    inbox.put(_maps(rng, "a", 1)[0])
    inbox.put(random_message(MessageKind.TRAJECTORY, rng, agent="a"))
    inbox.put(_maps(rng, "b", 1)[0])
    inbox.discard("a")
    assert set(inbox.snapshot(MessageKind.FEATURES)) == {"b"} and inbox.take_new(MessageKind.TRAJECTORY) == {}


def test_wait_wakes_on_put_from_another_thread(rng):
    inbox = LatestInbox()
    assert not inbox.wait(0.01)
    msg = _maps(rng, "a", 1)[0]
    threading.Timer(0.05, inbox.put, args=(msg,)).start()
    assert inbox.wait(10.0)
    assert inbox.take_new(MessageKind.FEATURES)["a"].message == msg
    assert not inbox.wait(0.01)  # the wake-up was consumed


def test_wait_async_wakes_the_bound_loop(rng):
    msg = _maps(rng, "a", 1)[0]
    inbox = LatestInbox()

    async def main():
        inbox.bind_loop()
        assert not await inbox.wait_async(0.01)
        threading.Timer(0.05, inbox.put, args=(msg,)).start()
        return await inbox.wait_async(10.0)

    assert asyncio.run(main())
    assert inbox.latest(MessageKind.FEATURES, "a").message == msg


def test_concurrent_puts_lose_no_count_and_keep_the_last(rng):
    base = _maps(rng, "a", 1)[0]
    inbox = LatestInbox()
    per_thread = 500

    def producer(agent):
        for seq in range(per_thread):
            inbox.put(dataclasses.replace(base, agent=agent, seq=seq))

    threads = [threading.Thread(target=producer, args=(f"a{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    snap = inbox.snapshot(MessageKind.FEATURES)
    assert {a: (e.message.seq, e.received) for a, e in snap.items()} == {
        f"a{i}": (per_thread - 1, per_thread) for i in range(4)}
