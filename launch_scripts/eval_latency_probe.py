"""Transport latency between agent processes: the first half of ``covis eval latency``.

``N`` probe processes join one swarm over Zenoh exactly as ``covis agent`` processes do (peer
mode, the covis transport with its codec, rate limits and subscription workers; probe 0
listens, the others connect to it and find each other by gossip, as agents find each other
through the world server). Shared memory is off, since agents on separate vehicles have none.
Each probe publishes what an agent publishes to its neighbours, at an agent's rates: a
``FeatureMap`` of ``--features`` features and a ``TrajectoryPlan`` at 10 Hz, an
``AgentStatus`` at 1 Hz, and subscribes to every other probe's. One-way latency is the
receive time (after decoding and validation, where an agent's inbox gets the message) minus
the publish time carried in the message's stamp (``stamp_ns``; ``t_start_ns`` for plans), both
``time.time_ns`` on one host. Every probe measures the same wall-clock window. Delivery is the
share of the other probes' messages received (the subscriber queue keeps the latest when a
receiver falls behind).

Run one probe by hand with ``python -m launch_scripts.eval_latency_probe --id a0 ...``;
:func:`measure` starts ``N`` and collects their results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from launch_scripts.bench_report import summarize_ms
from launch_scripts.cmd_launch import free_tcp_port
from protocol.fuzzing import random_message
from protocol.messages import AgentMode, AgentStatus, MessageKind
from protocol.zenoh_config import TransportConfig

KINDS = (MessageKind.FEATURES, MessageKind.TRAJECTORY, MessageKind.STATUS)
RATES_HZ = {MessageKind.FEATURES: 10.0, MessageKind.TRAJECTORY: 10.0, MessageKind.STATUS: 1.0}
REPO = Path(__file__).resolve().parents[1]


def _messages(agent: str, features: int, seed: int) -> dict[MessageKind, Any]:
    rng = np.random.default_rng(seed)
    fm = random_message(MessageKind.FEATURES, rng, m=features, agent=agent, with_ids=True)
    tp = random_message(MessageKind.TRAJECTORY, rng, agent=agent)
    st = AgentStatus(agent=agent, seq=0, stamp_ns=0, mode=AgentMode.FLYING, goal_W=np.zeros(3), p_W=np.zeros(3),
                     health=0, counters={"plans": 1})
    return {MessageKind.FEATURES: fm, MessageKind.TRAJECTORY: tp, MessageKind.STATUS: st}


def _stamped(msg, seq: int, now_ns: int):
    field = "t_start_ns" if msg.KIND is MessageKind.TRAJECTORY else "stamp_ns"
    return dataclasses.replace(msg, seq=seq, **{field: now_ns})


def _stamp_of(msg) -> int:
    return msg.t_start_ns if msg.KIND is MessageKind.TRAJECTORY else msg.stamp_ns


def probe(agent: str, swarm: str, transport: TransportConfig, features: int, begin_ns: int, end_ns: int,
          seed: int, linger_s: float = 1.0) -> dict[str, Any]:
    """Publish from now until ``end_ns`` (wall clock); record the messages stamped in
    ``[begin_ns, end_ns)`` (every probe shares the window, whenever its process started), and
    stay subscribed ``linger_s`` longer so the last ones can arrive."""
    from protocol.transport import Transport

    lat: dict[str, list[float]] = defaultdict(list)
    received: dict[str, int] = defaultdict(int)
    lock = threading.Lock()

    def on_msg(msg) -> None:
        now = time.time_ns()
        stamp = _stamp_of(msg)
        if msg.agent == agent or not begin_ns <= stamp < end_ns:
            return
        with lock:
            lat[msg.KIND.value].append((now - stamp) * 1e-9)
            received[msg.KIND.value] += 1

    templates = _messages(agent, features, seed)
    sent = {k.value: 0 for k in KINDS}
    with Transport(swarm, transport, clock=time.time_ns) as tr:
        for kind in KINDS:
            tr.subscribe(kind, on_msg)
        phase = (seed * 0.137) % 1.0  # probes do not all publish at the same instant, as agents would not
        t0 = time.monotonic()
        next_due = {k: t0 + phase / RATES_HZ[k] for k in KINDS}
        seq = 0
        while time.time_ns() < end_ns:
            now_m = time.monotonic()
            for kind in KINDS:
                if now_m >= next_due[kind]:
                    next_due[kind] += 1.0 / RATES_HZ[kind]
                    now = time.time_ns()
                    if now >= end_ns:
                        break
                    tr.publish(_stamped(templates[kind], seq, now))
                    seq += 1
                    sent[kind.value] += int(now >= begin_ns)
            time.sleep(max(0.0, min(min(next_due.values()) - time.monotonic(), (end_ns - time.time_ns()) * 1e-9)))
        time.sleep(linger_s)
        counters = tr.counters()
    with lock:
        return {"agent": agent, "latency_s": {k: v for k, v in lat.items()}, "received": dict(received),
                "sent": sent, "counters": counters}


def measure(n_agents: int, features: int, *, duration_s: float = 10.0, settle_s: float = 6.0,
            swarm: str | None = None, shared_memory: bool = False, timeout_s: float = 120.0) -> dict[str, Any]:
    """Start ``n_agents`` probe processes, collect them, and summarise per message kind.

    The measurement window opens ``settle_s`` after the start (processes started, sessions
    connected and meshed) and lasts ``duration_s``.
    """
    swarm = swarm or f"lat-{int(time.time() * 1e3) % 10**8}"
    begin_ns = time.time_ns() + int(settle_s * 1e9)
    end_ns = begin_ns + int(duration_s * 1e9)
    seed_port = free_tcp_port()
    procs = []
    out_dir = Path(f"/tmp/covis-latency-{swarm}")
    out_dir.mkdir(parents=True, exist_ok=True)
    for i in range(n_agents):
        argv = [sys.executable, "-m", "launch_scripts.eval_latency_probe", "--id", f"a{i}", "--swarm", swarm,
                "--features", str(features), "--begin-ns", str(begin_ns), "--end-ns", str(end_ns),
                "--out", str(out_dir / f"a{i}.json"), "--seed", str(i)]
        argv += ["--listen", f"tcp/127.0.0.1:{seed_port if i == 0 else 0}"]
        if i > 0:
            argv += ["--connect", f"tcp/127.0.0.1:{seed_port}"]
        if shared_memory:
            argv += ["--shared-memory"]
        procs.append(subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    errors = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        if p.returncode != 0:
            errors.append((err or "").strip().splitlines()[-1:] or [f"exit {p.returncode}"])
    results = []
    for i in range(n_agents):
        f = out_dir / f"a{i}.json"
        if f.exists():
            results.append(json.loads(f.read_text()))
            f.unlink()
    try:
        out_dir.rmdir()
    except OSError:
        pass
    return summarize_probes(results, n_agents, features, errors)


def summarize_probes(results: list[dict[str, Any]], n_agents: int, features: int, errors=()) -> dict[str, Any]:
    """Per kind: p50/p95/p99 (ms) over every received message of every probe, and delivery."""
    out: dict[str, Any] = {"agents": n_agents, "map_features": features, "probes_reporting": len(results),
                           "errors": [" ".join(e) for e in errors]}
    for kind in KINDS:
        k = kind.value
        samples = [s for r in results for s in r["latency_s"].get(k, [])]
        expected = sum(r["sent"].get(k, 0) for r in results) * (n_agents - 1)
        got = sum(r["received"].get(k, 0) for r in results)
        out[k] = {**summarize_ms(samples), "delivery": got / expected if expected else float("nan")}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m launch_scripts.eval_latency_probe")
    parser.add_argument("--id", required=True)
    parser.add_argument("--swarm", required=True)
    parser.add_argument("--features", type=int, default=1000)
    parser.add_argument("--begin-ns", type=int, required=True, help="measurement window start (time.time_ns)")
    parser.add_argument("--end-ns", type=int, required=True, help="measurement window end")
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--shared-memory", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    from protocol.zenoh_config import RateLimits

    cfg = TransportConfig(listen=tuple(args.listen), connect=tuple(args.connect), shared_memory=args.shared_memory,
                          rate_limits=RateLimits())
    res = probe(args.id, args.swarm, cfg, args.features, args.begin_ns, args.end_ns, args.seed)
    Path(args.out).write_text(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
