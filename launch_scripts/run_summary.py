"""Summarise a run folder: the agents' records (``a*.jsonl``) and the world's truth (``sim.jsonl``).

Per agent: whether it reached its goal (by its own estimate, as it decides), how its flight
ended (``goal``, ``max_duration``, ``stop``, ``failed: ...``) and how long it found nothing
feasible (the first thing to read when it did not arrive), its final true
distance to the goal (when it ended its flight by asking to land, else at the end), mean visible
and covisible landmark counts while flying (ground truth), planning time p50/p99, its final
alignment correction, messages received and dropped, and the closest approach to any other
vehicle. Also writes ``summary.json`` and ``topview.png``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from agent.run_record import read_records
from launch_scripts.bench_report import Table


def _records(path: Path) -> list[dict[str, Any]]:
    return list(read_records(path)) if path.exists() else []


def summarize(run_dir: str | Path) -> dict[str, Any]:
    run_dir = Path(run_dir)
    sim = _records(run_dir / "sim.jsonl")
    world = next((r for r in sim if r["kind"] == "world"), None)
    frames = [r for r in sim if r["kind"] == "frame"]
    landmarks = next((r for r in sim if r["kind"] == "landmarks"), None)
    agents = world["agents"] if world else sorted(p.stem for p in run_dir.glob("a*.jsonl"))
    goals = np.array(world["goals"]) if world else None
    p_true = np.array([f["p_true"] for f in frames]) if frames else np.zeros((0, len(agents), 3))
    t_frames = np.array([f["t_s"] for f in frames]) if frames else np.zeros(0)
    out_agents = []
    for i, a in enumerate(agents):
        recs = _records(run_dir / f"{a}.jsonl")
        start = next((r for r in recs if r["kind"] == "start"), {})
        phases = [r for r in recs if r["kind"] == "phase"]
        plans = [r for r in recs if r["kind"] == "plan" and r.get("decision") not in (None, "skip")]
        comms = [r for r in recs if r["kind"] == "comm"]
        end = next((r for r in recs if r["kind"] == "end"), {})
        goal = np.array(start.get("goal_W", goals[i] if goals is not None else [np.nan] * 3))
        reached = any(p.get("mode") == "landing" and p.get("reason") == "goal" for p in phases)
        flying = _flying_mask(phases, frames)
        # Where the agent was when it ended its flight (asked to land), else at the end of the run:
        # after landing it stands on the ground below its goal.
        t_end = next((p["t_ns"] for p in phases if p.get("mode") in ("landing", "failed")), None)
        k_end = len(frames) - 1 if t_end is None or not frames else int(
            np.searchsorted([f["stamp_ns"] for f in frames], t_end).clip(0, len(frames) - 1))
        final_err = float(np.linalg.norm(p_true[k_end, i] - goal)) if len(p_true) else float("nan")
        vis = np.array([f["visible"][i] for f in frames]) if frames else np.zeros(0)
        covis = np.array([_pair_sum(f["covisible"], i, len(agents)) for f in frames]) if frames else np.zeros(0)
        plan_ms = np.array([p["duration_ms"] for p in plans]) if plans else np.zeros(0)
        counters = end.get("counters", {})
        rx = sum(v for k, v in counters.items() if k.startswith("transport_rx."))
        dropped = sum(v for k, v in counters.items() if k.startswith("transport_") and "drop" in k)
        T0 = np.array(start.get("T_W_V0")) if start.get("T_W_V0") is not None else np.eye(4)
        last_T = np.array(comms[-1]["T_W_V_translation_m"]) if comms else T0[:3, 3]
        others = [j for j in range(len(agents)) if j != i]
        min_sep = float(np.min(np.linalg.norm(p_true[:, i, None] - p_true[:, others], axis=2))) \
            if others and len(p_true) else float("inf")
        out_agents.append({
            "agent": a, "reached_goal": reached, "ended": _ending(phases),
            "no_plan_s": _no_plan_s([r for r in recs if r["kind"] == "plan" and "t_ns" in r]),
            "landed": any(p.get("mode") == "landed" for p in phases),
            "exit_code": end.get("code"), "final_error_m": final_err,
            "mean_visible": float(vis[flying].mean()) if flying.any() else float("nan"),
            "mean_covisible": float(covis[flying].mean()) if flying.any() else float("nan"),
            "plan_p50_ms": float(np.percentile(plan_ms, 50)) if plan_ms.size else float("nan"),
            "plan_p99_ms": float(np.percentile(plan_ms, 99)) if plan_ms.size else float("nan"),
            "plan_overruns": int(sum(p.get("overrun", False) for p in plans)),
            "alignments": int(sum(c.get("status") == "aligned" for c in comms)),
            "correction_m": float(np.linalg.norm(last_T - T0[:3, 3])),
            "messages_received": int(rx), "messages_dropped": int(dropped),
            "min_separation_m": min_sep,
            "flight_s": float(np.ptp(t_frames[flying])) if flying.sum() > 1 else 0.0,
        })
    return {"run_dir": str(run_dir), "world": world["name"] if world else None, "agents": out_agents,
            "min_separation_m": min((a["min_separation_m"] for a in out_agents), default=float("inf")),
            "landmarks": len(landmarks["seen_by"]) if landmarks else 0}


def _ending(phases: list[dict]) -> str:
    """How the flight ended: the reason of the last landing request, ``failed: <reason>``, or
    ``none`` (the agent was still flying, or it was killed)."""
    last = next((p for p in reversed(phases) if p.get("mode") in ("landing", "failed")), None)
    if last is None:
        return "none"
    if last["mode"] == "failed":
        return f"failed: {last.get('reason', 'vehicle')}"
    return str(last.get("reason", "?"))


def _no_plan_s(plans: list[dict], max_gap_s: float = 1.0) -> float:
    """Seconds spent with nothing feasible: from each planning step that found no feasible
    candidate to the next step (gaps capped at ``max_gap_s``: a killed or stalled process)."""
    t = np.array([p["t_ns"] for p in plans], dtype=np.int64)
    stuck = np.array([p.get("reason") == "no_feasible_candidate" for p in plans], dtype=bool)
    if t.size < 2:
        return 0.0
    order = np.argsort(t, kind="stable")
    gaps = np.minimum(np.diff(t[order]) * 1e-9, max_gap_s)
    return float(gaps[stuck[order][:-1]].sum())


def _flying_mask(phases: list[dict], frames: list[dict]) -> np.ndarray:
    """Frames between the agent's take-off being done ("flying") and its landing request."""
    stamps = np.array([f["stamp_ns"] for f in frames], dtype=np.int64)
    t_fly = next((p["t_ns"] for p in phases if p.get("mode") == "flying"), None)
    t_land = next((p["t_ns"] for p in phases if p.get("mode") in ("landing", "landed", "failed")), None)
    if t_fly is None:
        return np.zeros(len(frames), dtype=bool)
    return (stamps >= t_fly) & (stamps <= (t_land if t_land is not None else np.iinfo(np.int64).max))


def _pair_sum(upper: list[int], i: int, n: int) -> int:
    """Sum of the covisible counts of agent i with every other agent (upper-triangle list)."""
    iu = np.triu_indices(n, 1)
    return int(sum(c for c, a, b in zip(upper, *iu, strict=True) if i in (a, b)))


def summary_table(summary: dict[str, Any]) -> Table:
    t = Table("swarm run", ["agent", "reached goal", "ended", "no plan s", "final error m", "visible", "covisible",
                            "plan p50 ms", "plan p99 ms", "overruns", "alignments", "correction m", "received",
                            "dropped", "min separation m"])
    for a in summary["agents"]:
        t.add(a["agent"], "yes" if a["reached_goal"] else "no", a["ended"], a["no_plan_s"], a["final_error_m"],
              a["mean_visible"],
              a["mean_covisible"], a["plan_p50_ms"], a["plan_p99_ms"], a["plan_overruns"], a["alignments"],
              a["correction_m"], a["messages_received"], a["messages_dropped"], a["min_separation_m"])
    return t


def write_outputs(run_dir: str | Path, summary: dict[str, Any]) -> Path | None:
    """``summary.json`` and, when the world's record is there, ``topview.png`` (returned)."""
    run_dir = Path(run_dir)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    sim = _records(run_dir / "sim.jsonl")
    world = next((r for r in sim if r["kind"] == "world"), None)
    landmarks = next((r for r in sim if r["kind"] == "landmarks"), None)
    if world is None or landmarks is None:
        return None
    from launch_scripts.topview import plot_topview

    frames = [r for r in sim if r["kind"] == "frame"]
    n = len(world["agents"])
    p_true = np.array([f["p_true"] for f in frames]).reshape(len(frames), n, 3)
    scene = None
    try:
        from sim_world.worlds import build_environment, load_world

        scene = build_environment(load_world(world["name"]), landmark_count=0).scene
    except Exception:  # the plot is still useful without obstacle outlines
        scene = None
    return plot_topview(run_dir / "topview.png", landmarks_W=np.array(landmarks["positions_W"]),
                        seen_by=np.array(landmarks["seen_by"]), coseen=np.array(landmarks["coseen"]),
                        trajectories=[p_true[:, i] for i in range(n)], agents=world["agents"],
                        starts=np.array(world["starts"]), goals=np.array(world["goals"]), scene=scene,
                        title=f"{world['name']}: {len(world['agents'])} agents")
