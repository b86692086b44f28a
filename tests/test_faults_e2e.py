"""Faults injected into real swarm flights (issue 9): every swarm still finishes its flight.

Two flights of separate OS processes (``covis sim`` with PX4-like MAVLink vehicles and
``covis agent`` processes, as ``covis launch`` starts them) in a small world with three parallel
12 m lanes (``tests/worlds/faults.toml``); independent faults share a flight to keep the suite
short, and every check reads the run records and the world's ground truth.

1. Peer mode, three agents: a0 is SIGKILLed in the air and restarted with the same id; a1's
   MAVLink link is black-holed for 5 s; a Zenoh session replays a1's maps and plans (duplicates,
   reversed order, old stamps) on a1's keys; a rogue publishes wildly wrong maps under ids of its
   own.
2. Client mode through ``covis router``, two agents: the router is killed and restarted, then the
   world server is killed and restarted with ``--resume``.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fault_tools import Replayer, Rogue, UdpRelay

from agent.run_record import read_records
from launch_scripts import cmd_launch
from launch_scripts.process_group import ProcessGroup

pytestmark = [pytest.mark.slow, pytest.mark.network]

WORLD = Path(__file__).resolve().parent / "worlds" / "faults.toml"
D_SAFE_M = 0.6
REJECTED_EDGES = {"inconsistent", "contradicted", "no_overlap", "too_few_matches", "too_few_inliers", "degenerate"}


def _plan(tmp_path: Path, agents: int, duration_s: float = 90.0) -> cmd_launch.Plan:
    args = argparse.Namespace(world=str(WORLD), agents=agents, swarm=None, duration_s=duration_s, seed=1, px4=False,
                              run_dir=str(tmp_path), config=None, set=[], quiet=True)
    return cmd_launch.make_plan(args)


def _records(run_dir: Path, agent: str, kind: str | None = None) -> list[dict]:
    path = run_dir / f"{agent}.jsonl"
    return list(read_records(path, kind)) if path.exists() else []


def _phases(run_dir: Path, agent: str) -> list[dict]:
    return _records(run_dir, agent, "phase")


def _flying_since_ns(run_dir: Path, agent: str) -> int | None:
    return next((p["t_ns"] for p in _phases(run_dir, agent) if p.get("mode") == "flying"), None)


def _aligned_with_since(run_dir: Path, agent: str, other: str, since_ns: int) -> bool:
    """``agent`` aligned with ``other``'s map after ``since_ns`` (it receives that map again)."""
    return any(c["t_ns"] > since_ns and other in c.get("neighbours", []) for c in _records(run_dir, agent, "comm"))


def _truth(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (k,), true positions (k, n, 3)) of the world's frames, in stamp order."""
    frames = list(read_records(run_dir / "sim.jsonl", "frame"))
    stamps = np.array([f["stamp_ns"] for f in frames], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], np.array([f["p_true"] for f in frames])[order]


def _replace_arg(argv: list[str], flag: str, value: str) -> list[str]:
    out = list(argv)
    out[out.index(flag) + 1] = value
    return out


def _end_counters(run_dir: Path, agent: str) -> dict:
    ends = _records(run_dir, agent, "end")
    return ends[-1]["counters"] if ends else {}


def _timeline(run_dir: Path, agent: str) -> str:
    """What an agent that did not finish went through, for the failure message (CI keeps only the
    output): its phases, control changes and vehicle events, then its plan decisions per 5 s."""
    recs = _records(run_dir, agent)
    t0 = next((r["t_ns"] for r in recs if "t_ns" in r), 0)
    lines = [f"timeline of {agent} (s from its first record):"]
    for r in recs:
        if r["kind"] in ("phase", "control", "vehicle_event", "end"):
            what = {k: v for k, v in r.items() if k not in ("kind", "t_ns", "counters", "events")}
            lines.append(f"  {(r.get('t_ns', t0) - t0) * 1e-9:7.2f} {r['kind']} {what}")
    bins: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)
    for r in recs:
        if r["kind"] == "plan" and "t_ns" in r:
            bins[int((r["t_ns"] - t0) * 1e-9 // 5)][f"{r.get('decision')}/{r.get('reason')}"] += 1
    lines += [f"  plans {5 * k:3d}-{5 * k + 5:3d} s: {dict(c)}" for k, c in sorted(bins.items())]
    last = next((r for r in reversed(recs) if r["kind"] == "plan" and "p_W" in r), None)
    if last is not None:
        lines.append(f"  last estimate p_W {np.round(last['p_W'], 2).tolist()}")
    return "\n".join(lines)


def _finished(summary: dict, agents) -> None:
    by_name = {a["agent"]: a for a in summary["agents"]}
    run_dir = Path(summary["run_dir"])
    for name in agents:
        a = by_name[name]
        assert a["reached_goal"] and a["landed"] and a["exit_code"] == 0, f"{name}: {a}\n{_timeline(run_dir, name)}"
        assert a["final_error_m"] < 0.6, (name, a["final_error_m"])
    assert summary["min_separation_m"] >= D_SAFE_M, summary["min_separation_m"]
    assert all(code is not None for code in summary["exit_codes"].values())  # nothing left running


def test_restart_link_drop_replays_and_a_rogue_in_one_flight(tmp_path):
    plan = _plan(tmp_path, 3)
    # a1 talks to its vehicle through a relay that can cut the link: the vehicle sends to the
    # relay (on the port the launcher gave a1) and the relay forwards to a1's new port.
    relay_agent_port = cmd_launch.free_udp_base(1)
    relay = UdpRelay(plan.mavlink_base + 1, relay_agent_port).start()
    argv = dict(plan.agent_argv)
    argv["a1"] = _replace_arg(argv["a1"], "--mavlink", f"udpin:127.0.0.1:{relay_agent_port}")
    plan = dataclasses.replace(plan, agent_argv=argv)
    replayer = Replayer(plan.swarm, plan.zenoh_endpoint, "a1")
    rogue = Rogue(plan.swarm, plan.zenoh_endpoint, "a2")
    t = {}

    def on_tick(group: ProcessGroup, elapsed_s: float) -> None:
        now = time.time_ns()
        for a in ("a0", "a1"):
            if a not in t and (since := _flying_since_ns(tmp_path, a)) is not None:
                t[a] = since
        if "a0" in t and "kill" not in t and now - t["a0"] > 3e9:
            group.signal("a0", signal.SIGKILL)
            t["kill"] = now
        if "kill" in t and "restart" not in t and now - t["kill"] > 2e9:
            group.children["a0"].process.wait(5.0)
            group.start("a0", plan.agent_argv["a0"])
            t["restart"] = now
        if "a1" in t and "blackhole" not in t and now - t["a1"] > 3e9:
            relay.blackhole(5.0)
            t["blackhole"] = now
        if "a1" in t and "replay" not in t and now - t["a1"] > 1e9:
            replayer.active(True)
            t["replay"] = now
        if "restart" in t and "a0_back" not in t and _aligned_with_since(tmp_path, "a0", "a1", t["restart"]):
            t["a0_back"] = now
        # The replays run for 8 s, and for 6 s more once the restarted a0 takes a1's maps again:
        # its counters start from zero, and on a slow machine it restarts late in the window.
        if "replay" in t and "replay_end" not in t and now - t["replay"] > 8e9 and \
                "a0_back" in t and now - t["a0_back"] > 6e9:
            replayer.active(False)
            t["replay_end"] = now

    try:
        summary = cmd_launch.run(plan, 90.0, quiet=True, on_tick=on_tick)
    finally:
        replayer.close()
        rogue.close()
        relay.close()
    for key in ("kill", "restart", "blackhole", "replay_end"):
        assert key in t, f"fault {key} never happened ({t})"
    _finished(summary, ("a0", "a1", "a2"))
    stamps, p_true = _truth(tmp_path)
    _check_restarted_agent(tmp_path, t, stamps, p_true)
    _check_link_drop(tmp_path, t, relay)
    _check_replays(tmp_path, replayer)
    _check_rogue(tmp_path, rogue)


def _check_restarted_agent(run_dir: Path, t: dict, stamps: np.ndarray, p_true: np.ndarray) -> None:
    """a0's vehicle failed safe and landed; the new a0 waited for that, took off again, realigned."""
    recs = _records(run_dir, "a0")
    starts = [i for i, r in enumerate(recs) if r["kind"] == "start"]
    assert len(starts) == 2, "a0 ran twice, appending to its record"
    second = recs[starts[1]:]
    takeoff = next(r["t_ns"] for r in second if r["kind"] == "phase" and r.get("mode") == "takeoff")
    # Between the kill and the second takeoff the vehicle came down (its offboard-loss fail-safe).
    down = (stamps > t["kill"]) & (stamps < takeoff)
    assert down.any() and p_true[down, 0, 2].min() < 0.3, "a0's vehicle never came down in its fail-safe"
    events = [r.get("text", "") for r in second if r["kind"] == "vehicle_event"]
    waited = any(r["kind"] == "phase" and r.get("mode") == "waiting" for r in second)
    assert waited or not any("Failsafe" in e for e in events)  # it never took the vehicle out of the fail-safe
    # The new process starts from the launch placement (its correction is gone) and realigns.
    comms = [r for r in second if r["kind"] == "comm" and r["t_ns"] > takeoff]
    assert any(c.get("status") == "aligned" and c.get("applied") for c in comms), "a0 never realigned"
    assert any("a0" in c.get("neighbours", []) for c in _records(run_dir, "a2", "comm") if c["t_ns"] > takeoff)


def _check_link_drop(run_dir: Path, t: dict, relay: UdpRelay) -> None:
    """a1's vehicle failed safe while its link was black-holed; a1 reported the loss, held, reclaimed."""
    assert relay.dropped > 100
    recs = _records(run_dir, "a1")
    after = [r for r in recs if r.get("t_ns", 0) >= t["blackhole"]]
    events = [r["event"] for r in after if r["kind"] == "vehicle_event"]
    assert "link_lost" in events and "link_restored" in events, events
    assert "reclaim" in events or any(r["kind"] == "phase" and r.get("mode") == "relaunch" for r in after)
    control = [r for r in after if r["kind"] == "control"]
    assert [c["state"] for c in control][:1] == ["suspended"] and control[-1]["state"] == "resumed", control
    counters = _end_counters(run_dir, "a1")
    assert counters["mavlink_link_losses"] >= 1
    assert counters["mavlink_setpoints_sent"] > 0 and counters["mavlink_internal_errors"] == 0


def _check_replays(run_dir: Path, replayer: Replayer) -> None:
    """a0 and a2 dropped and counted every kind of replay of a1's messages.

    The inbox keeps the newest message per sender and kind (by stamp and seq) and drops the
    older ones (the reordered and the stale replays) as ``inbox_<kind>_out_of_order``; a
    duplicate of the newest passes to the neighbour table, which drops it as a duplicate (or
    as stale, once its stamp is old). The test counts these together, per agent and kind.
    (a1's plans are republished unchanged while kept, so its replayed plans are also
    duplicates.)
    """
    assert min(replayer.sent.values()) >= 10, replayer.sent
    for name in ("a0", "a2"):
        c = _end_counters(run_dir, name)
        for kind, wire in (("map", "features"), ("plan", "trajectory")):
            dropped = c.get(f"inbox_{wire}_out_of_order", 0) + sum(
                c.get(f"neighbours_{kind}_{why}", 0) for why in ("duplicate", "out_of_order", "stale"))
            assert dropped >= 5, (name, kind, c)
            assert c.get(f"inbox_{wire}_out_of_order", 0) >= 1, (name, kind, c)  # the replays are older


def _check_rogue(run_dir: Path, rogue: Rogue) -> None:
    """Every edge to a rogue map was rejected and the honest agents' corrected estimates stayed
    accurate (the consensus was not dragged towards the rogue's frame)."""
    assert rogue.sent > 50
    stamps, p_true = _truth(run_dir)
    for k, name in ((1, "a1"), (2, "a2")):  # the world's vehicle index and the agent (a0 restarts)
        comms = _records(run_dir, name, "comm")
        rogue_edges = [e for c in comms for e in c.get("edges", []) if set(e["agents"]) & set(Rogue.IDS)]
        assert rogue_edges, f"{name} never considered the rogue maps"
        assert {e["status"] for e in rogue_edges} <= REJECTED_EDGES, {e["status"] for e in rogue_edges}
        assert any(c.get("status") == "aligned" for c in comms), f"{name} never aligned with an honest neighbour"
        # The corrected estimate (what the agent plans with) against the truth at the same time.
        # Not the shift of T_W_V's origin: a VIO that failed for a while (a2 at the end of its lane
        # in one run) needs a yaw correction, which moves the origin of its frame, 12 m away, by
        # 0.8 m while the estimate moves by centimetres.
        plans = [p for p in _records(run_dir, name, "plan") if "p_W" in p]
        at = np.clip(np.searchsorted(stamps, [p["t_ns"] for p in plans]), 0, len(stamps) - 1)
        err = np.linalg.norm(np.array([p["p_W"] for p in plans]) - p_true[at, k], axis=1)
        assert err.max() < 0.5, (name, float(err.max()))


def _client_mode(argv: list[str], router: str) -> list[str]:
    """A launcher argument list moved from peer mode to client mode through ``router``."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] in ("--zenoh-listen", "--zenoh-connect"):
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return [*out, "--mode", "client", "--zenoh-connect", router]


def test_router_restart_and_world_server_restart_in_one_flight(tmp_path):
    plan = _plan(tmp_path, 2)
    router = plan.zenoh_endpoint  # a free loopback port, now the router's
    plan = dataclasses.replace(plan, sim_argv=_client_mode(plan.sim_argv, router),
                               agent_argv={a: _client_mode(v, router) for a, v in plan.agent_argv.items()})
    router_argv = [sys.executable, "-m", "launch_scripts.cli", "router", "--listen", router]
    routers = ProcessGroup(tmp_path / "logs")
    routers.start("router", router_argv)
    t = {}

    def on_tick(group: ProcessGroup, elapsed_s: float) -> None:
        now = time.time_ns()
        if "fly" not in t:
            flying = [_flying_since_ns(tmp_path, a) for a in plan.agent_argv]
            if all(f is not None for f in flying):
                t["fly"] = max(flying)
            return
        if "router_kill" not in t and now - t["fly"] > 2e9:
            routers.signal("router", signal.SIGKILL)
            t["router_kill"] = now
        elif "router_kill" in t and "router_start" not in t and now - t["router_kill"] > 2e9:
            routers.children["router"].process.wait(5.0)
            routers.start("router", router_argv)
            t["router_start"] = now
        elif "router_start" in t and "sim_kill" not in t and now - t["router_start"] > 5e9:
            group.signal("sim", signal.SIGKILL)
            group.children["sim"].process.wait(5.0)
            t["sim_kill"] = now
            group.start("sim", [*plan.sim_argv, "--resume"])

    try:
        summary = cmd_launch.run(plan, 90.0, quiet=True, on_tick=on_tick)
    finally:
        routers.stop(grace_s=5.0)
    for key in ("router_kill", "router_start", "sim_kill"):
        assert key in t, f"fault {key} never happened ({t})"
    _finished(summary, plan.agent_argv)
    log = (tmp_path / "logs" / "sim.log").read_text()
    assert "covis sim: resumed from" in log, "the world server did not resume from its checkpoint"
    for name in plan.agent_argv:
        recs = _records(tmp_path, name)
        # Both outages starved the agent of VIO: it held (braked) instead of flying blind, then went on.
        # The world server's restart also silenced its vehicle's MAVLink link, and the client may
        # notice that first (0.5 s each): then the agent holds for the lost link.
        for outage, lo, hi, why in (
                ("router", t["router_kill"], t["router_start"] + 10e9, {"vio_stale"}),
                ("world", t["sim_kill"], t["sim_kill"] + 10e9, {"vio_stale", "vehicle_link_lost"})):
            plans = [r for r in recs if r["kind"] == "plan" and lo <= r["t_ns"] <= hi]
            seen = collections.Counter(f"{p.get('decision')}/{p.get('reason')}" for p in plans)
            assert any(p.get("reason") in why for p in plans), (name, outage, dict(seen))
            assert any(p.get("decision") == "new" for p in plans), (name, "never planned again")
        # Presence went and came back with the router: the neighbour was forgotten, then rejoined.
        other = next(a for a in plan.agent_argv if a != name)
        pres = [(r["alive"], r["t_ns"]) for r in recs if r["kind"] == "presence" and r["agent"] == other]
        assert any(not alive and ts >= t["router_kill"] for alive, ts in pres)
        assert any(alive and ts >= t["router_start"] for alive, ts in pres)
        assert _end_counters(tmp_path, name).get("relaunches", 0) == 0  # the resumed world kept them flying
