"""``covis bench swarm``: 2, 4 and 8 agent processes on this machine, each for 30 s.

Each size is a real ``covis launch``: a world server and N ``covis agent`` processes over Zenoh
and MAVLink. Per agent it reports the plan-loop rate achieved (planning steps per second of
flight), the planning-step time p50/p99 (wall clock: what the deadline sees) and the step's own
CPU time p50 (the rest of the wall time was waiting for a core), the missed deadlines (planning slots that passed
unserved or whose step overran its 0.1 s budget, as a share of the slots), the agent's CPU use
(process CPU seconds per wall second), the mean candidate count of its planning steps
(:mod:`agent.candidate_governor` lowers it while steps run long;
``--set agent.governor.enabled=false`` keeps the configured 100) and whether its vehicle hit an
obstacle (safety under load). The baseline is the ideal: the configured 10 Hz rate, so the rate
ratio is achieved / 10 Hz. Target: 8 agents at 10 Hz with < 1 % missed deadlines on this 2-core
machine.

The world is ``outdoor`` by default: its start-to-goal distances keep all agents in the air
for the whole measurement.
"""

from __future__ import annotations

import argparse
import collections
import tempfile
from pathlib import Path

import numpy as np

from agent.run_record import read_records
from launch_scripts import cmd_launch
from launch_scripts.bench_report import BenchReport, Table


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", default="2,4,8", help="comma-separated swarm sizes (default 2,4,8)")
    parser.add_argument("--duration-s", type=float, default=30.0, help="flight time measured per size (default 30)")
    parser.add_argument("--world", default="outdoor", help="world (default outdoor)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="2 agents for 8 s (a test of the bench itself)")
    parser.add_argument("--out", default=None, help="keep the run folders here (default: a temporary folder)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override passed to the agents or the world, as for covis launch")


def _agent_figures(path: Path, t_from_ns: int | None, t_to_ns: int | None) -> dict:
    recs = list(read_records(path))
    plans = [r for r in recs if r["kind"] == "plan"]
    flying = next((r["t_ns"] for r in recs if r["kind"] == "phase" and r.get("mode") == "flying"), None)
    lo = max(v for v in (flying, t_from_ns) if v is not None) if flying or t_from_ns else None
    window = [p for p in plans if (lo is None or p["t_ns"] >= lo) and (t_to_ns is None or p["t_ns"] <= t_to_ns)]
    status = [r for r in recs if r["kind"] == "status" and (lo is None or r["t_ns"] >= lo)]
    if len(window) < 2:
        return {"plan_steps": len(window), "rate_hz": float("nan"), "plan_p50_ms": float("nan"),
                "plan_p99_ms": float("nan"), "plan_cpu_p50_ms": float("nan"), "missed_deadlines_pct": float("nan"),
                "cpu_pct": float("nan"), "candidates_mean": float("nan")}
    span_s = (window[-1]["t_ns"] - window[0]["t_ns"]) * 1e-9
    durations = np.array([p["duration_ms"] for p in window])
    missed = sum(int(p.get("missed_slots", 0)) + int(bool(p.get("overrun"))) for p in window)
    slots = len(window) + sum(int(p.get("missed_slots", 0)) for p in window)
    counts = [p["n_candidates"] for p in window if "n_candidates" in p]  # steps that planned
    # The step's own CPU time (the main thread's): what is left of the wall time was waiting for a core.
    cpu_ms = [p["cpu_ms"] for p in window if "n_candidates" in p and "cpu_ms" in p]
    cpu = float("nan")
    if len(status) >= 2:
        cpu = 100.0 * (status[-1]["cpu_s"] - status[0]["cpu_s"]) / ((status[-1]["t_ns"] - status[0]["t_ns"]) * 1e-9)
    return {"plan_steps": len(window), "rate_hz": (len(window) - 1) / span_s if span_s > 0 else float("nan"),
            "plan_p50_ms": float(np.percentile(durations, 50)), "plan_p99_ms": float(np.percentile(durations, 99)),
            "plan_cpu_p50_ms": float(np.percentile(cpu_ms, 50)) if cpu_ms else float("nan"),
            "missed_deadlines_pct": 100.0 * missed / max(slots, 1), "cpu_pct": cpu,
            "candidates_mean": float(np.mean(counts)) if counts else float("nan")}


def _collided(sim_record: Path) -> list[bool]:
    """Per vehicle: whether it ever hit an obstacle (the world server's last frame record)."""
    if not sim_record.exists():
        return []
    frames = collections.deque(read_records(sim_record, "frame"), maxlen=1)
    return list(frames[0]["collided"]) if frames else []


def _yes(flag: bool | None) -> str:
    return "?" if flag is None else ("YES" if flag else "no")


def run(args: argparse.Namespace) -> BenchReport:
    sizes = [2] if args.quick else [int(s) for s in str(args.agents).split(",") if s.strip()]
    duration = 8.0 if args.quick else args.duration_s
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="covis-bench-swarm-"))
    table = Table("swarm: plan loop per agent (target 10 Hz, < 1 % missed deadlines)",
                  ["agents", "agent", "rate Hz", "rate ratio", "plan p50 ms", "plan p99 ms", "plan CPU p50 ms",
                   "missed %", "CPU %", "candidates", "collided"])
    figures: dict = {"target_rate_hz": 10.0, "sizes": {}}
    for n in sizes:
        run_dir = base / f"swarm-{n}"
        ns = argparse.Namespace(world=args.world, agents=n, swarm=None, duration_s=duration + 60.0, seed=args.seed,
                                px4=False, run_dir=str(run_dir), config=None, set=list(args.set), quiet=True)
        plan = cmd_launch.make_plan(ns)
        window: dict = {}

        def on_tick(group, elapsed_s, window=window, run_dir=run_dir, n=n, plan=plan):
            import time

            if "t0" not in window:  # start measuring once every agent is flying
                flying = 0
                for a in plan.agent_argv:
                    p = run_dir / f"{a}.jsonl"
                    if p.exists() and any(r.get("mode") == "flying" for r in read_records(p, "phase")):
                        flying += 1
                if flying == n:
                    window["t0"] = time.time_ns()
            elif time.time_ns() - window["t0"] > duration * 1e9 and "t1" not in window:
                window["t1"] = time.time_ns()
                for a in plan.agent_argv:
                    group.signal(a, 15)  # SIGTERM: land and exit

        cmd_launch.run(plan, duration + 60.0, quiet=True, on_tick=on_tick)
        per_agent = {}
        collided = _collided(run_dir / "sim.jsonl")
        for i, a in enumerate(plan.agent_argv):
            f = _agent_figures(run_dir / f"{a}.jsonl", window.get("t0"), window.get("t1"))
            f["collided"] = bool(collided[i]) if i < len(collided) else None
            per_agent[a] = f
            table.add(n, a, f["rate_hz"], f["rate_hz"] / 10.0, f["plan_p50_ms"], f["plan_p99_ms"], f["plan_cpu_p50_ms"],
                      f["missed_deadlines_pct"], f["cpu_pct"], f["candidates_mean"], _yes(f["collided"]))
        rates = [f["rate_hz"] for f in per_agent.values()]
        misses = [f["missed_deadlines_pct"] for f in per_agent.values()]
        measured_s = (window.get("t1", 0) - window["t0"]) * 1e-9 if "t0" in window else 0.0
        figures["sizes"][str(n)] = {"agents": per_agent, "measured_s": max(measured_s, 0.0),
                                    "min_rate_hz": float(np.nanmin(rates)) if rates else float("nan"),
                                    "max_missed_deadlines_pct": float(np.nanmax(misses)) if misses else float("nan"),
                                    "run_dir": str(run_dir)}
    report = BenchReport("swarm", [table], figures)
    report.notes.append(f"world {args.world}; run folders in {base}")
    return report
