"""``covis bench protocol``: codec time, and one-way delivery latency between two processes.

Codec: encode and decode time of FeatureMaps of 1,000 and 10,000 features (decode includes
all validation), beside a copy of the same number of bytes (the floor any codec pays).

Delivery: a child process subscribes; this process publishes, interleaved, a 1,000-feature
FeatureMap through the covis transport (rate limiter, encode, Zenoh, decode, validation,
callback) and bare Zenoh bytes of the same size on a raw key with the same QoS (received by
a plain Zenoh callback that reads the payload), each at ``--rate-hz``. One-way latency is
receive time minus send time on CLOCK_MONOTONIC (``time.monotonic_ns``), which is one
system-wide clock shared by all processes of a Linux host. The ratio covis / bare is the
overhead covis adds over Zenoh itself. Measured with Zenoh's same-host shared memory off
(what separate hosts see) and on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from launch_scripts.bench_report import BenchReport, Table, summarize_ms
from protocol.codec import decode, encode
from protocol.fuzzing import random_message
from protocol.messages import MessageKind
from protocol.qos import KIND_QOS, ZENOH_CONGESTION
from protocol.zenoh_config import Congestion, RateLimits, TransportConfig

SWARM = "bench"
RAW_KEY = "covis-bench/raw"  # outside covis/**: bare Zenoh bytes, no codec
PROBE_SEQ = 1_000_000_000  # warm-up samples carry seq >= this
UNLIMITED = RateLimits(**{f"{k.value}_hz": 0.0 for k in MessageKind})
REPO = Path(__file__).resolve().parents[1]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="a few samples only (for tests)")
    parser.add_argument("--reps", type=int, default=300, help="codec repetitions per size (default 300)")
    parser.add_argument("--messages", type=int, default=500, help="latency samples per path and setting (500)")
    parser.add_argument("--rate-hz", type=float, default=100.0, help="send rate of each path (default 100)")
    parser.add_argument("--features", type=int, default=1000, help="features of the latency map (default 1000)")


# --- codec ------------------------------------------------------------------------------


def _time_s(fn, reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _time_idle_s(fn, reps: int, idle_s: float = 0.01) -> list[float]:
    """Like :func:`_time_s`, but each call follows ``idle_s`` of sleep, as a 10 Hz publisher's does."""
    out = []
    for _ in range(reps):
        time.sleep(idle_s)
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bench_codec(m: int, reps: int, idle_reps: int, rng: np.random.Generator) -> dict[str, float]:
    msg = random_message(MessageKind.FEATURES, rng, m=m, with_ids=True)
    wire = encode(msg)
    assert decode(wire) == msg
    buf = bytearray(wire)
    enc = summarize_ms(_time_s(lambda: encode(msg), reps))
    dec = summarize_ms(_time_s(lambda: decode(wire), reps))
    copy = summarize_ms(_time_s(lambda: bytes(buf), reps))
    enc_idle = summarize_ms(_time_idle_s(lambda: encode(msg), idle_reps))
    dec_idle = summarize_ms(_time_idle_s(lambda: decode(wire), idle_reps))
    return {"bytes": len(wire), "encode_p50_ms": enc["p50_ms"], "encode_p99_ms": enc["p99_ms"],
            "decode_p50_ms": dec["p50_ms"], "decode_p99_ms": dec["p99_ms"], "copy_p50_ms": copy["p50_ms"],
            "encode_vs_copy_ratio": enc["p50_ms"] / copy["p50_ms"],
            "decode_vs_copy_ratio": dec["p50_ms"] / copy["p50_ms"],
            "encode_after_idle_p50_ms": enc_idle["p50_ms"], "decode_after_idle_p50_ms": dec_idle["p50_ms"]}


# --- delivery latency -------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Receiver:
    """The child process, and the lines it prints."""

    def __init__(self, endpoint: str, shm: bool):
        self.proc = subprocess.Popen([sys.executable, "-m", "launch_scripts.bench_protocol", endpoint, str(int(shm))],
                                     cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [self.lines.put(x.strip()) for x in self.proc.stdout], daemon=True).start()

    def expect(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.05)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            if line.startswith(prefix):
                return line
        raise RuntimeError(f"bench receiver did not report {prefix!r} within {timeout_s} s")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def bench_delivery(shm: bool, n: int, rate_hz: float, features: int, rng: np.random.Generator) -> dict[str, float]:
    from protocol.transport import Transport

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    receiver = _Receiver(endpoint, shm)
    try:
        receiver.expect("READY", 30.0)
        cfg = TransportConfig(connect=(endpoint,), listen=("tcp/127.0.0.1:0",), shared_memory=shm,
                              rate_limits=UNLIMITED)
        with Transport(SWARM, cfg) as t:
            qos = KIND_QOS[MessageKind.FEATURES]
            # The covis publisher's QoS, every setting spelled out (not left to Zenoh's defaults).
            raw = t.session.declare_publisher(RAW_KEY, congestion_control=ZENOH_CONGESTION[Congestion.DROP],
                                              priority=qos.priority, express=qos.express,
                                              reliability=qos.reliability)
            base = random_message(MessageKind.FEATURES, rng, m=features, agent="a0", with_ids=False)
            bare = bytearray(len(encode(base)))
            _warm_up(t, raw, base, bare, receiver)
            sent_covis, sent_bare = _send(t, raw, base, bare, n, rate_hz)
            receiver.proc.stdin.write("DUMP\n")
            receiver.proc.stdin.flush()
            got = json.loads(receiver.expect("{", 30.0))
            raw.undeclare()
    finally:
        receiver.close()
    covis = _latencies(sent_covis, got["covis"])
    plain = _latencies(sent_bare, got["bare"])
    c, b = summarize_ms(covis), summarize_ms(plain)
    return {"covis_p50_ms": c["p50_ms"], "covis_p99_ms": c["p99_ms"], "bare_p50_ms": b["p50_ms"],
            "bare_p99_ms": b["p99_ms"], "ratio_p50": c["p50_ms"] / b["p50_ms"], "ratio_p99": c["p99_ms"] / b["p99_ms"],
            "payload_bytes": len(bare), "n": n, "lost_covis": n - len(covis), "lost_bare": n - len(plain)}


def _warm_up(t, raw, base, bare: bytearray, receiver: _Receiver, timeout_s: float = 30.0) -> None:
    """Send probes on both paths until the receiver has seen each (declarations propagate)."""
    seen: set[str] = set()
    deadline = time.monotonic() + timeout_s
    k = PROBE_SEQ
    while seen != {"covis", "bare"}:
        if time.monotonic() > deadline:
            raise RuntimeError("the bench receiver never saw the warm-up samples")
        k += 1
        t.publish(dataclasses.replace(base, seq=k))
        bare[:8] = k.to_bytes(8, "little")
        raw.put(bytes(bare))
        try:
            line = receiver.lines.get(timeout=0.1)
        except queue.Empty:
            continue
        if line.startswith("SEEN"):
            seen.add(line.split()[1])
    time.sleep(0.2)


def _send(t, raw, base, bare: bytearray, n: int, rate_hz: float) -> tuple[dict[int, int], dict[int, int]]:
    """Interleave the two paths, each at ``rate_hz``; return send times (ns) by seq."""
    half_period = 0.5 / rate_hz
    sent_covis, sent_bare = {}, {}
    next_at = time.monotonic()

    def send_covis(seq: int, msg) -> None:
        sent_covis[seq] = time.monotonic_ns()
        t.publish(msg)

    def send_bare(seq: int, payload: bytes) -> None:
        sent_bare[seq] = time.monotonic_ns()
        raw.put(payload)

    for seq in range(n):
        msg = dataclasses.replace(base, seq=seq)  # built (and validated) before the clock starts
        bare[:8] = seq.to_bytes(8, "little")
        payload = bytes(bare)
        # Alternate which path goes first, so that neither always follows the idle gap.
        first, second = ((send_covis, msg), (send_bare, payload)) if seq % 2 == 0 else \
            ((send_bare, payload), (send_covis, msg))
        next_at = _sleep_until(next_at + half_period)
        first[0](seq, first[1])
        next_at = _sleep_until(next_at + half_period)
        second[0](seq, second[1])
    time.sleep(0.5)  # let the last samples land
    return sent_covis, sent_bare


def _sleep_until(t: float) -> float:
    delay = t - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    return t


def _latencies(sent: dict[int, int], received: list[list[int]]) -> list[float]:
    out = []
    for seq, t_ns in received:
        if seq in sent:
            out.append((t_ns - sent[seq]) * 1e-9)
    return out


def _receiver_main(endpoint: str, shm: bool) -> None:
    """The child: record (seq, arrival ns) of covis maps and bare payloads until DUMP."""
    import zenoh

    from protocol.transport import Transport

    cfg = TransportConfig(listen=(endpoint,), shared_memory=shm, rate_limits=UNLIMITED)
    covis: list[tuple[int, int]] = []
    bare: list[tuple[int, int]] = []
    seen: set[str] = set()
    lock = threading.Lock()

    def note(path: str, seq: int, store: list) -> None:
        now = time.monotonic_ns()
        if seq >= PROBE_SEQ:
            with lock:
                if path not in seen:
                    seen.add(path)
                    print(f"SEEN {path}", flush=True)
            return
        store.append((seq, now))

    def on_bare(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()  # what any Python consumer of the bytes does
        note("bare", int.from_bytes(data[:8], "little"), bare)

    with Transport(SWARM, cfg) as t:
        t.subscribe(MessageKind.FEATURES, lambda msg: note("covis", msg.seq, covis))
        t.session.declare_subscriber(RAW_KEY, on_bare)
        print("READY", flush=True)
        for line in sys.stdin:
            if line.strip() == "DUMP":
                print(json.dumps({"covis": covis, "bare": bare}), flush=True)
                break


# --- report -----------------------------------------------------------------------------


def run(args: argparse.Namespace) -> BenchReport:
    reps = 20 if args.quick else args.reps
    n = 30 if args.quick else args.messages
    rng = np.random.default_rng(7)
    report = BenchReport("protocol")

    codec = Table("Codec: FeatureMap encode / decode (decode includes validation), one process",
                  ["features", "bytes", "encode p50 ms", "encode p99 ms", "decode p50 ms", "decode p99 ms",
                   "copy p50 ms", "encode/copy", "decode/copy", "encode after 10 ms idle p50 ms",
                   "decode after 10 ms idle p50 ms"])
    report.figures["codec"] = {}
    for m in (1000, 10_000):
        r = bench_codec(m, reps, max(10, reps // 3), rng)
        report.figures["codec"][f"m{m}"] = r
        codec.add(m, r["bytes"], r["encode_p50_ms"], r["encode_p99_ms"], r["decode_p50_ms"], r["decode_p99_ms"],
                  r["copy_p50_ms"], r["encode_vs_copy_ratio"], r["decode_vs_copy_ratio"],
                  r["encode_after_idle_p50_ms"], r["decode_after_idle_p50_ms"])
    report.tables.append(codec)

    latency = Table(f"One-way delivery of a {args.features}-feature FeatureMap between two processes "
                    f"(interleaved, {args.rate_hz:g} Hz each)",
                    ["shared memory", "n", "covis p50 ms", "covis p99 ms", "bare Zenoh p50 ms", "bare Zenoh p99 ms",
                     "ratio p50", "ratio p99", "lost covis/bare"])
    report.figures["delivery"] = {}
    for shm in (False, True):
        r = bench_delivery(shm, n, args.rate_hz, args.features, rng)
        report.figures["delivery"]["shm_on" if shm else "shm_off"] = r
        latency.add("on" if shm else "off", r["n"], r["covis_p50_ms"], r["covis_p99_ms"], r["bare_p50_ms"],
                    r["bare_p99_ms"], r["ratio_p50"], r["ratio_p99"], f"{r['lost_covis']}/{r['lost_bare']}")
    report.tables.append(latency)
    report.figures["clock"] = "one-way, time.monotonic_ns (CLOCK_MONOTONIC, shared by the processes of one host)"
    report.figures["target_ratio_p50"] = 1.3
    report.notes.append("latency is receive minus send on CLOCK_MONOTONIC; covis includes encode, decode and "
                        "validation, bare Zenoh includes reading the payload bytes")
    report.notes.append("both paths share one link and are interleaved (alternating which goes first), so machine "
                        "load affects them alike; the machine is shared, absolute numbers are noisy")
    report.notes.append("covis minus bare is the codec's CPU time as it runs between idle gaps (the 'after 10 ms "
                        "idle' columns), not its hot-loop time; a faster --rate-hz keeps caches warm")
    return report


if __name__ == "__main__":
    _receiver_main(sys.argv[1], bool(int(sys.argv[2])))
