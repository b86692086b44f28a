"""``covis bench soak``: a long swarm flight of real processes, watched for leaks and drift.

    covis bench soak [--agents 8] [--duration-s 600] [--sample-period-s 30] [--seed 0]
                     [--out DIR] [--quick] [--json]

It runs ``covis launch`` (a world server and N ``covis agent`` processes over Zenoh and
MAVLink) on a patrol that never ends by itself: a soak world with one 20 m lane per agent
between two textured walls (written into the run folder, see :func:`soak_world`), each agent
flying ``--goal`` = the far end of its lane, then back to its start, over and over
(``covis agent --waypoints ... --patrol``), with the same planner, alignment and MAVLink path
as any flight. At ``--duration-s`` the agents land and the run ends.

While it flies, every ``--sample-period-s`` it samples each process's resident memory (VmRSS)
and CPU time from ``/proc``. It reports:

* memory of every process at the start of the measurement (all agents flying) and at the end,
  its growth and its least-squares slope (MB/h) over the samples; ``flat`` when the growth stays
  within ``max(FLAT_MB, FLAT_SHARE * start)``;
* per agent: messages received and sent by kind, messages dropped and decoding errors (the
  transport's ``drop.*`` counters), neighbours' messages dropped as stale or out of order;
* per agent: planning steps, the plan-loop rate, missed deadlines (slots that passed unserved
  or whose step overran its budget, as a share of the slots) and CPU use (process CPU seconds
  per wall second); baseline: the configured 10 Hz rate (ratio achieved / 10 Hz);
* per agent: time in the air, waypoints reached, relaunches; the machine's load average;
* safety, from the world's truth (``sim.jsonl``): the least true separation of two vehicles,
  the frames with a pair closer than ``d_safe``, and the error of the agents' corrected
  estimates of each other's position (a long run under load is where a gap in the
  inter-agent check shows: see :mod:`agent.neighbours`).

``--quick`` flies 2 agents for 12 s with samples every 3 s (a test of the bench itself).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.run_record import read_records
from launch_scripts import cmd_launch
from launch_scripts.bench_report import BenchReport, Table

FLAT_MB = 10.0  # growth below this (or below FLAT_SHARE of the start RSS) counts as flat
FLAT_SHARE = 0.03
LANE_SPACING_M = 2.5
LANE_LENGTH_M = 20.0
FLIGHT_HEIGHT_M = 1.5
TARGET_RATE_HZ = 10.0
# The measurement starts when every agent flies, after the warm-up: in a tree whose numba cache
# is empty, eight agents compiling at once on two cores took 250 s to take off. Every time limit
# of the launch leaves this much room for it, so the patrol is measured for its full duration.
WARM_UP_ALLOWANCE_S = 900.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, default=8, help="swarm size (default 8)")
    parser.add_argument("--duration-s", type=float, default=600.0, help="patrol time (default 600)")
    parser.add_argument("--sample-period-s", type=float, default=30.0, help="memory/CPU sampling period (default 30)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="keep the run folder here (default: a temporary folder)")
    parser.add_argument("--quick", action="store_true", help="2 agents for 12 s (a test of the bench itself)")


def soak_world(n: int) -> str:
    """A world (TOML text) with one patrol lane per agent: floor and side walls textured."""
    width = LANE_SPACING_M * (n + 1)
    y0 = -LANE_SPACING_M * (n - 1) / 2
    ys = [y0 + k * LANE_SPACING_M for k in range(n)]
    starts = ", ".join(f"[0.0, {y:.2f}, {FLIGHT_HEIGHT_M}, 0.0]" for y in ys)
    goals = ", ".join(f"[{LANE_LENGTH_M}, {y:.2f}, {FLIGHT_HEIGHT_M}]" for y in ys)
    half = width / 2
    return f"""# Written by covis bench soak: {n} patrol lanes, {LANE_LENGTH_M} m long, {LANE_SPACING_M} m apart
name = "soak"
description = "parallel patrol lanes between two textured walls"
seed = 4242
bounds_min_m = [-6.0, {-half - 1:.2f}, 0.0]
bounds_max_m = [{LANE_LENGTH_M + 6}, {half + 1:.2f}, 4.0]

[[boxes]]
name = "floor"
center_m = [{LANE_LENGTH_M / 2}, 0.0, -0.05]
size_m = [{LANE_LENGTH_M + 12}, {width + 2:.2f}, 0.1]
ground = true

[[boxes]]
name = "north"
center_m = [{LANE_LENGTH_M / 2}, {half + 0.1:.2f}, 1.5]
size_m = [{LANE_LENGTH_M + 12}, 0.2, 3.0]

[[boxes]]
name = "south"
center_m = [{LANE_LENGTH_M / 2}, {-half - 0.1:.2f}, 1.5]
size_m = [{LANE_LENGTH_M + 12}, 0.2, 3.0]

[[textures]]
surface = "floor"
faces = ["+z"]
density_per_m2 = 1.5

[[textures]]
surface = "north"
faces = ["-y"]
density_per_m2 = 6.0

[[textures]]
surface = "south"
faces = ["+y"]
density_per_m2 = 6.0

[agents]
starts = [{starts}]
goals = [{goals}]
start_region_min_xy_m = [-1.0, {-half:.2f}]
start_region_max_xy_m = [1.0, {half:.2f}]
goal_region_min_xy_m = [{LANE_LENGTH_M - 1}, {-half:.2f}]
goal_region_max_xy_m = [{LANE_LENGTH_M + 1}, {half:.2f}]
flight_height_m = {FLIGHT_HEIGHT_M}
"""


# --- /proc sampling -----------------------------------------------------------------------------

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def proc_sample(pid: int) -> tuple[float, float] | None:
    """``(RSS MB, CPU s)`` of a process, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            rss_kb = next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return rss_kb / 1024.0, (int(fields[11]) + int(fields[12])) / _CLK_TCK
    except (OSError, StopIteration, IndexError, ValueError):
        return None


def memory_figures(samples: list[tuple[float, float]]) -> dict:
    """Start, end, growth and least-squares slope of ``[(t_s, rss_mb), ...]``, and the growth
    over the later half of the time (``late_growth_mb``, from the first sample at or after the
    middle): bounded caches filling up grow early and stop, a leak grows in both halves."""
    if not samples:
        return {"start_mb": float("nan"), "end_mb": float("nan"), "growth_mb": float("nan"),
                "late_growth_mb": float("nan"), "slope_mb_per_h": float("nan"), "max_mb": float("nan"),
                "samples": 0, "flat": False}
    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples])
    slope = float(np.polyfit(t, m, 1)[0] * 3600.0) if len(t) >= 2 and np.ptp(t) > 0 else float("nan")
    growth = float(m[-1] - m[0])
    mid = int(np.searchsorted(t, 0.5 * (t[0] + t[-1])))
    return {"start_mb": float(m[0]), "end_mb": float(m[-1]), "growth_mb": growth,
            "late_growth_mb": float(m[-1] - m[min(mid, len(m) - 1)]), "slope_mb_per_h": slope,
            "max_mb": float(m.max()), "samples": len(m), "flat": bool(growth <= max(FLAT_MB, FLAT_SHARE * m[0]))}


# --- records ---------------------------------------------------------------------------------------


def safety_figures(run_dir: Path, t_from_ns: int | None, t_to_ns: int | None, d_safe_m: float) -> dict:
    """Separation and estimate consistency over the measurement window, from the world's truth.

    ``min_separation_m``: the least true distance between two vehicles in the world's frames;
    ``frames_below_d_safe``: how many frames had a pair closer than ``d_safe_m``, and
    ``closest_pair``. ``relative_error_p50_m``/``p95``: the error of the agents' corrected
    estimates of each other's relative position (:func:`launch_scripts.eval_latency.alignment_error`,
    over the time all agents fly).
    """
    from launch_scripts.eval_latency import alignment_error

    path = run_dir / "sim.jsonl"
    records = list(read_records(path)) if path.exists() else []
    frames = [r for r in records if r["kind"] == "frame"]
    names = next((r["agents"] for r in records if r["kind"] == "world"), None)
    lo = t_from_ns if t_from_ns is not None else 0
    hi = t_to_ns if t_to_ns is not None else 2**63
    frames = [f for f in frames if lo <= f["stamp_ns"] <= hi]
    out = {"d_safe_m": d_safe_m, "frames": len(frames), "min_separation_m": float("inf"), "frames_below_d_safe": 0,
           "closest_pair": None}
    if frames and len(frames[0]["p_true"]) >= 2:
        p = np.array([f["p_true"] for f in frames])  # (frames, n, 3)
        d = np.linalg.norm(p[:, :, None] - p[:, None], axis=3)
        d[:, np.arange(p.shape[1]), np.arange(p.shape[1])] = np.inf
        k, i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        out.update(min_separation_m=float(d[k, i, j]), frames_below_d_safe=int((d.min(axis=(1, 2)) < d_safe_m).sum()),
                   closest_pair=[names[min(i, j)], names[max(i, j)]] if names else [int(min(i, j)), int(max(i, j))],
                   closest_t_s=float(frames[k]["t_s"]))
    rel = alignment_error(run_dir)
    out.update(relative_error_p50_m=rel["rel_p50_m"], relative_error_p95_m=rel["rel_p95_m"])
    return out


def agent_figures(path: Path, t_from_ns: int | None, t_to_ns: int | None) -> dict:
    """Messages, deadlines, CPU and flight of one agent over the measurement window."""
    recs = list(read_records(path)) if path.exists() else []
    end = next((r for r in reversed(recs) if r["kind"] == "end"), None)
    statuses = [r for r in recs if r["kind"] == "status"]
    counters = (end or (statuses[-1] if statuses else {})).get("counters", {})
    lo = t_from_ns if t_from_ns is not None else 0
    hi = t_to_ns if t_to_ns is not None else 2**63
    plans = [r for r in recs if r["kind"] == "plan" and lo <= r["t_ns"] <= hi]
    window = [r for r in statuses if lo <= r["t_ns"] <= hi]
    missed = sum(int(p.get("missed_slots", 0)) + int(bool(p.get("overrun"))) for p in plans)
    slots = len(plans) + sum(int(p.get("missed_slots", 0)) for p in plans)
    span_s = (plans[-1]["t_ns"] - plans[0]["t_ns"]) * 1e-9 if len(plans) > 1 else float("nan")
    cpu = float("nan")
    if len(window) >= 2:
        cpu = 100.0 * (window[-1]["cpu_s"] - window[0]["cpu_s"]) / ((window[-1]["t_ns"] - window[0]["t_ns"]) * 1e-9)
    phases = [r for r in recs if r["kind"] == "phase"]
    t_fly = next((p["t_ns"] for p in phases if p.get("mode") == "flying"), None)
    t_land = next((p["t_ns"] for p in phases if p.get("mode") in ("landing", "failed")), None)
    airborne = [s for s in statuses if s.get("mode") in ("flying", "hover")]
    rx = {k.split(".", 1)[1]: v for k, v in counters.items() if k.startswith("transport_rx.")}
    tx = {k.split(".", 1)[1]: v for k, v in counters.items() if k.startswith("transport_tx.")}
    drops = {k.removeprefix("transport_drop."): v for k, v in counters.items() if k.startswith("transport_drop.")}
    rejected = {k.removeprefix("neighbours_"): v for k, v in counters.items()
                if k.startswith("neighbours_") and k.rsplit("_", 1)[-1] in ("stale", "future", "order", "duplicate")}
    return {
        "plan_steps": len(plans), "rate_hz": (len(plans) - 1) / span_s if len(plans) > 1 else float("nan"),
        "plan_p50_ms": float(np.percentile([p["duration_ms"] for p in plans], 50)) if plans else float("nan"),
        "plan_p99_ms": float(np.percentile([p["duration_ms"] for p in plans], 99)) if plans else float("nan"),
        "missed_deadlines_pct": 100.0 * missed / slots if slots else float("nan"),
        "overruns": sum(int(bool(p.get("overrun"))) for p in plans), "cpu_pct": cpu,
        "messages_received": int(sum(rx.values())), "messages_sent": int(sum(tx.values())),
        "received_by_kind": rx, "sent_by_kind": tx, "dropped": int(sum(drops.values())), "drops_by_reason": drops,
        "decode_errors": int(sum(v for k, v in drops.items() if "Error" in k or "agent_mismatch" in k)),
        "neighbour_rejections": rejected,
        "flight_s": ((t_land or (recs[-1].get("t_ns") if recs else 0)) - t_fly) * 1e-9 if t_fly else 0.0,
        "airborne_statuses": len(airborne), "waypoints_reached": int(counters.get("waypoints_reached", 0)),
        "alignments": int(counters.get("alignments", 0)), "relaunches": int(counters.get("relaunches", 0)),
        "exit_code": None if end is None else end.get("code"),
        # Check-recheck (AgentCore.recheck): new plans checked again against neighbour plans that
        # arrived while the step ran; "failed" ones were dropped for the current trajectory.
        "rechecks": sum(p.get("recheck") in ("pass", "fail") for p in plans),
        "rechecks_failed": sum(p.get("recheck") == "fail" for p in plans),
        # Brakes that left vertically out of a neighbour's way (agent.evasive_brake).
        "evasive_brakes": sum(p.get("decision") == "brake" and bool(p.get("brake_climb_m")) for p in plans),
    }


# --- the run ---------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> BenchReport:
    n = 2 if args.quick else int(args.agents)
    duration = 12.0 if args.quick else float(args.duration_s)
    period = 3.0 if args.quick else float(args.sample_period_s)
    if n < 1 or duration <= 0 or period <= 0:
        from protocol.errors import ConfigError

        raise ConfigError("--agents/--duration-s/--sample-period-s", "must be positive")
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="covis-bench-soak-"))
    run_dir = base / f"soak-{n}"
    run_dir.mkdir(parents=True, exist_ok=True)
    world_path = run_dir / "soak_world.toml"
    world_path.write_text(soak_world(n))
    # The bench ends the patrol (SIGTERM: land) after ``duration`` of measurement; the agents' own
    # --duration-s, a minute and the warm-up's allowance later, lands them should the bench
    # itself be stopped.
    limit = duration + 60.0 + (0.0 if args.quick else WARM_UP_ALLOWANCE_S)
    ns = argparse.Namespace(world=str(world_path), agents=n, swarm=None, duration_s=limit, seed=args.seed,
                            px4=False, run_dir=str(run_dir), config=None, set=[], quiet=True)
    plan = cmd_launch.make_plan(ns)
    from sim_world.world import SimConfig, World

    world = World(str(world_path), n, seed=args.seed, config=SimConfig(render_depth=False))
    argv = {}
    for i, (a, cmd) in enumerate(plan.agent_argv.items()):
        x, y, _, _ = world.starts[i]
        back = f"{x:.3f},{y:.3f},{world.goals[i][2]:.3f}"  # the start, at the goal's flight height
        argv[a] = [*cmd, "--waypoints", back, "--patrol"]
    plan = dataclasses.replace(plan, agent_argv=argv)
    samples: dict[str, list[tuple[float, float, float]]] = {}  # name -> [(t_s, rss_mb, cpu_s)]
    marks: dict = {"load_start": os.getloadavg()}

    def sample(group, now: float) -> None:
        for name, child in group.children.items():
            got = proc_sample(child.pid) if child.returncode() is None else None
            if got is not None:
                samples.setdefault(name, []).append((now, *got))

    def on_tick(group, elapsed_s: float) -> None:
        now = time.monotonic()
        if "t0" not in marks:
            flying = sum(1 for a in plan.agent_argv
                         if (run_dir / f"{a}.jsonl").exists() and
                         any(r.get("mode") == "flying" for r in read_records(run_dir / f"{a}.jsonl", "phase")))
            if flying == n:
                marks["t0"], marks["t0_ns"], marks["next"] = now, time.time_ns(), now
            return
        if now >= marks["next"] and "t1" not in marks:
            sample(group, now - marks["t0"])
            marks["next"] += period
        if now - marks["t0"] >= duration and "t1" not in marks:
            sample(group, now - marks["t0"])
            marks["t1"], marks["t1_ns"] = now, time.time_ns()
            marks["load_end"] = os.getloadavg()
            for a in plan.agent_argv:
                group.signal(a, 15)  # SIGTERM: land and exit

    cmd_launch.run(plan, limit, quiet=True, on_tick=on_tick)
    return _report(args, plan, run_dir, samples, marks, n, duration)


def _report(args, plan, run_dir: Path, samples: dict, marks: dict, n: int, duration: float) -> BenchReport:
    memory = Table("soak: resident memory per process (start = all agents flying)",
                   ["process", "start MB", "end MB", "growth MB", "later half MB", "slope MB/h", "max MB",
                    "samples", "flat"])
    # Complete: every agent flew and the patrol lasted ``duration``; otherwise the figures cover
    # what was measured (until the last sample), and the report says so.
    complete = "t1" in marks
    if complete:
        measured = marks["t1"] - marks["t0"]
    else:
        last = [s[-1][0] for s in samples.values() if s]
        measured = max(last, default=0.0)
    figures: dict = {"agents": n, "duration_s": duration, "measured_s": measured, "complete": complete,
                     "target_rate_hz": TARGET_RATE_HZ, "run_dir": str(run_dir),
                     "load_average_start": marks.get("load_start"), "load_average_end": marks.get("load_end"),
                     "flat_bound": f"growth <= max({FLAT_MB} MB, {FLAT_SHARE:.0%} of start)", "processes": {},
                     "per_agent": {}}
    for name in ["sim", *plan.agent_argv]:
        s = samples.get(name, [])
        mem = memory_figures([(t, rss) for t, rss, _ in s])
        timed = len(s) >= 2 and s[-1][0] > s[0][0]
        mem["cpu_pct"] = 100.0 * (s[-1][2] - s[0][2]) / (s[-1][0] - s[0][0]) if timed else float("nan")
        figures["processes"][name] = mem
        memory.add(name, mem["start_mb"], mem["end_mb"], mem["growth_mb"], mem["late_growth_mb"],
                   mem["slope_mb_per_h"], mem["max_mb"], mem["samples"], "yes" if mem["flat"] else "NO")
    # The series itself, for a growth that the figures cannot explain.
    (run_dir / "memory.json").write_text(json.dumps({name: [[t, rss] for t, rss, _ in s]
                                                     for name, s in samples.items()}))
    messages = Table("soak: messages per agent", ["agent", "received", "sent", "dropped", "decode errors",
                                                  "neighbour msgs stale or out of order", "alignments"])
    deadlines = Table("soak: planning and CPU per agent (target 10 Hz)",
                      ["agent", "plan steps", "rate Hz", "rate ratio", "plan p50 ms", "plan p99 ms", "missed %",
                       "overruns", "CPU %"])
    flight = Table("soak: flight per agent", ["agent", "flight s", "waypoints reached", "relaunches", "rechecks",
                                             "rechecks failed", "evasive brakes", "exit code"])
    for a in plan.agent_argv:
        f = agent_figures(run_dir / f"{a}.jsonl", marks.get("t0_ns"), marks.get("t1_ns"))
        figures["per_agent"][a] = f
        messages.add(a, f["messages_received"], f["messages_sent"], f["dropped"], f["decode_errors"],
                     sum(v for k, v in f["neighbour_rejections"].items() if not k.endswith("duplicate")),
                     f["alignments"])
        deadlines.add(a, f["plan_steps"], f["rate_hz"], f["rate_hz"] / TARGET_RATE_HZ, f["plan_p50_ms"],
                      f["plan_p99_ms"], f["missed_deadlines_pct"], f["overruns"], f["cpu_pct"])
        flight.add(a, f["flight_s"], f["waypoints_reached"], f["relaunches"], f["rechecks"], f["rechecks_failed"],
                   f["evasive_brakes"], f["exit_code"])
    from agent.planner_config import PlannerConfig

    safety = safety_figures(run_dir, marks.get("t0_ns"), marks.get("t1_ns"), PlannerConfig().safety.d_safe_m)
    figures["safety"] = safety
    safe = Table("soak: separation (true) and estimate consistency",
                 ["min separation m", "d_safe m", "frames below d_safe", "of frames", "closest pair",
                  "relative error p50 m", "relative error p95 m"])
    safe.add(safety["min_separation_m"], safety["d_safe_m"], safety["frames_below_d_safe"], safety["frames"],
             "-".join(map(str, safety["closest_pair"] or [])), safety["relative_error_p50_m"],
             safety["relative_error_p95_m"])
    agents = figures["per_agent"].values()
    figures["total_decode_errors"] = sum(f["decode_errors"] for f in agents)
    figures["total_messages_received"] = sum(f["messages_received"] for f in agents)
    figures["max_missed_deadlines_pct"] = max((f["missed_deadlines_pct"] for f in agents), default=float("nan"))
    figures["memory_flat"] = all(p["flat"] for p in figures["processes"].values() if p["samples"])
    report = BenchReport("soak", [memory, messages, deadlines, flight, safe], figures)
    if not complete:
        report.notes.append(f"INCOMPLETE: {'the patrol ended' if 't0' in marks else 'not every agent flew'} "
                            f"after {measured:.0f} s of the {duration:.0f} s asked for")
    report.notes.append(f"{n} agents patrolling parallel {LANE_LENGTH_M:.0f} m lanes for {duration:.0f} s; "
                        f"flat = {figures['flat_bound']}; load average {marks.get('load_start')} at the start, "
                        f"{marks.get('load_end')} at the end; run folder {run_dir}")
    return report
