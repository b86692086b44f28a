"""``covis eval planning``: the paper's Table III, perception-aware vs perception-agnostic planning.

Protocol (the paper's Section V-E): worlds ``room``, ``hallway`` and ``outdoor`` (Fig. 7), two
agents flying from the world's starts to its goals (they cross), each replanning every 0.1 s
over 100 minimum-jerk candidates with end points in its camera view, durations in [1, 3] s and
10 poses per candidate, sharing its chosen trajectory and its map. The perception-agnostic
baseline is the same agent with ``k_perc = 0`` (goal progress only); the perception-aware one
uses the configured ``k_perc`` (default: :class:`agent.planner_config.PlannerConfig`'s). Both
methods fly the same seeds, so each pair of runs shares the world, the drift and sensor noise
streams and the start: differences are paired by seed.

Each run is a lockstep flight (:mod:`launch_scripts.eval_flight`: the agents' own decision
logic, the simulated world, ground truth) with a time limit of ``20 s + 2 s/m`` of the longest
straight start-goal distance (39 s in the room, 72 s in the hallway, 80 s outdoors). Per run:
mean visible and covisible landmarks per planning step while flying, each agent's final
position error, final VIO error, VIO failures, the minimum separation and success. The tables
give means with 95 % confidence intervals over runs, the paired change aware - agnostic, and
whether the goal (more visible and covisible features in every world, final error no worse)
is met. Top-view figures of the first seed show both methods side by side.

``--quick``: the room only, two seeds, 25 s limit (CI checks structure and that the
perception-aware agents see more features).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from typing import Any

import numpy as np

from agent.agent_config import AgentConfig
from agent.planner_config import PlannerConfig
from launch_scripts.bench_report import BenchReport, Table
from launch_scripts.eval_common import (
    Progress,
    add_common_arguments,
    fmt_ci,
    mean_ci,
    open_run_folder,
    paired_ci,
    proportion_ci,
    run_tasks,
    runs_of,
    workers_of,
)
from launch_scripts.eval_flight import FlightTask, agent_values, fly
from protocol.config import config_to_dict
from protocol.errors import ConfigError

WORLDS = ("room", "hallway", "outdoor")
METHODS = ("agnostic", "aware")
FULL_RUNS = 100  # per world and method: the paper's protocol
FULL_CANDIDATES = 100  # per planning step: the paper's protocol
TARGET_MIN = 30.0  # the full table's time target on a 2-core machine (the evaluation issue)
# The paper's Table III (mean over 100 runs): visible, covisible, error A, error B.
PAPER = {
    ("room", "agnostic"): (149, 18, 0.52, 0.56), ("room", "aware"): (169, 30, 0.80, 0.56),
    ("hallway", "agnostic"): (132, 0, 0.23, 0.24), ("hallway", "aware"): (141, 0, 0.39, 0.50),
    ("outdoor", "agnostic"): (43, 3, 1.07, 1.06), ("outdoor", "aware"): (72, 8, 0.96, 1.01),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, runs=100, runs_help="per world and method")
    parser.add_argument("--worlds", nargs="+", default=None, choices=WORLDS, help="worlds (default all three)")
    parser.add_argument("--k-perc", type=float, default=None,
                        help="perception weight of the perception-aware method (default: the planner's)")
    parser.add_argument("--candidates", type=int, default=FULL_CANDIDATES,
                        help=f"candidates per planning step (default {FULL_CANDIDATES})")
    parser.add_argument("--progress-floor", type=float, default=None,
                        help="progress floor of the perception-aware method (default: the planner's)")


def agent_config(method: str, k_perc: float | None, candidates: int,
                 progress_floor: float | None = None) -> AgentConfig:
    """The paper's planner setting (stated explicitly so a change of defaults cannot alter the protocol).

    ``progress_floor`` (perception-aware only; None: the planner's default) is for ablations.
    """
    base = AgentConfig()
    p = base.planner
    sampling = dataclasses.replace(p.sampling, n_traj=candidates, duration_min_s=1.0, duration_max_s=3.0)
    perception = dataclasses.replace(p.perception, n_poses=10)
    weight = 0.0 if method == "agnostic" else (PlannerConfig().k_perc if k_perc is None else k_perc)
    floor = p.progress_floor if progress_floor is None or method == "agnostic" else progress_floor
    planner = dataclasses.replace(p, k_perc=weight, sampling=sampling, perception=perception, progress_floor=floor)
    loops = dataclasses.replace(base.loops, plan_period_s=0.1, comm_rate_hz=10.0)
    return dataclasses.replace(base, planner=planner, loops=loops)


def time_limit_s(world: str) -> float:
    """``20 s + 2 s/m`` of the longest straight start-to-goal distance of the world's two agents."""
    from sim_world.world import SimConfig, World

    w = World(world, 2, 0, SimConfig(start_airborne=True, render_depth=False, landmark_count=0))
    return round(20.0 + 2.0 * float(np.max(np.linalg.norm(w.goals - w.starts[:, :3], axis=1))))


def make_tasks(args: argparse.Namespace) -> tuple[list[FlightTask], dict[str, Any]]:
    n = runs_of(args, quick_runs=2)
    worlds = tuple(args.worlds or (("room",) if args.quick else WORLDS))
    if args.candidates < 1:
        raise ConfigError("--candidates", "must be at least 1")
    if args.k_perc is not None and not args.k_perc > 0:
        raise ConfigError("--k-perc", "must be positive (0 is the agnostic baseline)")
    limits = {w: (25.0 if args.quick else time_limit_s(w)) for w in worlds}
    if args.progress_floor is not None and not 0.0 <= args.progress_floor < 1.0:
        raise ConfigError("--progress-floor", "must be in [0, 1)")
    configs = {m: agent_config(m, args.k_perc, args.candidates, args.progress_floor) for m in METHODS}
    tasks = [FlightTask(w, args.seed + k, m, configs[m], time_limit_s=limits[w], keep_trace=k == 0)
             for w in worlds for k in range(n) for m in METHODS]
    # Longest flights first, so that the pool's last tasks are short ones.
    tasks.sort(key=lambda t: -limits[t.world])
    info = {"worlds": list(worlds), "runs_per_setting": n, "time_limit_s": limits,
            "k_perc_aware": configs["aware"].planner.k_perc,
            "progress_floor_aware": configs["aware"].planner.progress_floor,
            "candidates": args.candidates, "n_poses": 10,
            "duration_range_s": [1.0, 3.0], "plan_period_s": 0.1, "agent_config": config_to_dict(configs["aware"])}
    return tasks, info


def run(args: argparse.Namespace) -> BenchReport:
    tasks, info = make_tasks(args)
    folder = open_run_folder("planning", args)
    progress = Progress("eval planning", len(tasks))
    outcomes = run_tasks(fly, tasks, workers=workers_of(args), progress=progress)
    runs, failures = [], []
    for task, o in zip(tasks, outcomes, strict=True):
        if o.ok:
            runs.append(o.value)
        else:
            failures.append({"world": task.world, "seed": task.seed, "label": task.label, "error": o.error})
    folder.save_raw(runs)
    report = summarize(runs, info["worlds"], info)
    note = time_note(len(tasks), (time.perf_counter() - folder.t0) / 60.0, info)
    if note:
        report.notes.append(note)
    if failures:
        report.notes.append(f"{len(failures)} runs failed to execute and are excluded (see results.json 'failures')")
    figures(folder, runs, info["worlds"])
    traces_dropped = [{k: v for k, v in r.items() if k != "trace"} for r in runs]
    folder.write(report, config=info, runs=traces_dropped, seed=args.seed, publish=args.publish,
                 extra={"failures": failures})
    report.notes.append(f"run folder: {folder.path}")
    return report


def time_note(n_flights: int, minutes: float, info: dict[str, Any]) -> str | None:
    """The table's line on its time target, for the full protocol only (every world,
    ``FULL_RUNS`` runs, ``FULL_CANDIDATES`` candidates): met or MISSED, as measured; None otherwise."""
    full = (sorted(info["worlds"]) == sorted(WORLDS) and info["runs_per_setting"] == FULL_RUNS
            and info["candidates"] == FULL_CANDIDATES)
    if not full:
        return None
    verdict = "met" if minutes <= TARGET_MIN else "MISSED"
    return f"time: {n_flights} flights in {minutes:.1f} min, target {TARGET_MIN:.0f} min: {verdict}"


def _group(runs: list[dict], world: str, method: str) -> list[dict]:
    return sorted((r for r in runs if r["world"] == world and r["label"] == method), key=lambda r: r["seed"])


def summarize(runs: list[dict[str, Any]], worlds: list[str], info: dict[str, Any]) -> BenchReport:
    """The tables and the figures dictionary (same numbers) from the per-run records."""
    main = Table("Table III: mean per run with 95 % CI (visible/covisible: landmarks per planning step while flying)",
                 ["world", "method", "runs", "visible", "covisible", "error A m", "error B m", "VIO error m",
                  "VIO failures", "min sep m (min)", "success %", "flight s"])
    comp = Table("aware - agnostic, paired by seed (mean [95 % CI]); goal: more visible and covisible, error no worse",
                 ["world", "visible %", "covisible %", "error change m", "more visible", "more covisible",
                  "error no worse"])
    paper = Table("the paper's Table III for reference (mean over 100 runs)",
                  ["world", "method", "visible", "covisible", "error A m", "error B m"])
    figures: dict[str, Any] = {"time_limit_s": info["time_limit_s"], "k_perc_aware": info["k_perc_aware"]}
    for w in worlds:
        for m in METHODS:
            g = _group(runs, w, m)
            if not g:
                continue
            s = {
                "runs": len(g),
                "visible": mean_ci(agent_values(g, "mean_visible")),
                "covisible": mean_ci(agent_values(g, "mean_covisible")),
                "error_a_m": mean_ci(agent_values(g, "final_error_m", 0)),
                "error_b_m": mean_ci(agent_values(g, "final_error_m", 1)),
                "final_error_m": mean_ci(agent_values(g, "final_error_m")),
                "vio_error_m": mean_ci(agent_values(g, "final_vio_error_m")),
                "est_error_m": mean_ci(agent_values(g, "final_est_error_m")),
                "vio_failures_per_run": mean_ci([sum(a["vio_failures"] for a in r["agents"]) for r in g]),
                "min_separation_m": min(r["min_separation_m"] for r in g),
                "mean_min_separation_m": mean_ci([r["min_separation_m"] for r in g]),
                "below_d_safe_runs": sum(r["min_separation_m"] < r["d_safe_m"] for r in g),
                "contact_runs": sum(r["contact"] for r in g),
                "collided_runs": sum(any(a["collided"] for a in r["agents"]) for r in g),
                "success": proportion_ci(sum(r["success"] for r in g), len(g)),
                "flight_s": mean_ci([r["duration_s"] for r in g]),
                "cpu_s_per_run": mean_ci([r["cpu_s"] for r in g]),
            }
            figures[f"{w}.{m}"] = s
            main.add(w, m, len(g), fmt_ci(s["visible"], 1), fmt_ci(s["covisible"], 1), fmt_ci(s["error_a_m"]),
                     fmt_ci(s["error_b_m"]), fmt_ci(s["vio_error_m"]), fmt_ci(s["vio_failures_per_run"]),
                     s["min_separation_m"], fmt_ci(s["success"], 0, 100.0), fmt_ci(s["flight_s"], 1))
            if (w, m) in PAPER:
                paper.add(w, m, *PAPER[(w, m)])
        a, b = _group(runs, w, "agnostic"), _group(runs, w, "aware")
        seeds = sorted({r["seed"] for r in a} & {r["seed"] for r in b})
        if not seeds:
            continue
        a = [r for r in a if r["seed"] in seeds]
        b = [r for r in b if r["seed"] in seeds]
        dv = paired_ci(agent_values(a, "mean_visible"), agent_values(b, "mean_visible"))
        dc = paired_ci(agent_values(a, "mean_covisible"), agent_values(b, "mean_covisible"))
        de = paired_ci(agent_values(a, "final_error_m"), agent_values(b, "final_error_m"))
        more_v, more_c = _significant(dv) > 0, _significant(dc) > 0
        not_worse = not _significant(de) > 0
        figures[f"{w}.change"] = {"visible": dv, "covisible": dc, "final_error_m": de, "pairs": len(seeds),
                                  "more_visible": more_v, "more_covisible": more_c, "error_no_worse": not_worse}
        comp.add(w, _pct(dv), _pct(dc), fmt_ci(de, 3), _yes(more_v), _yes(more_c), _yes(not_worse))
    report = BenchReport("eval planning", [main, comp, paper], figures)
    report.notes += [
        "visible/covisible are ground truth (landmarks in the camera's view, not occluded; covisible: also in the "
        "other agent's view at the same frame); errors are true final position minus goal",
        "'more': the paired 95 % CI lies above zero; 'no worse': it does not lie above zero",
        f"time limit per run: {info['time_limit_s']} s; success = both reached their goal, no collision, no contact",
    ]
    verdicts = [figures[f"{w}.change"] for w in worlds if f"{w}.change" in figures]
    if verdicts and not all(v["more_visible"] and v["more_covisible"] and v["error_no_worse"] for v in verdicts):
        missed = [w for w in worlds if f"{w}.change" in figures and not (
            figures[f"{w}.change"]["more_visible"] and figures[f"{w}.change"]["more_covisible"]
            and figures[f"{w}.change"]["error_no_worse"])]
        report.notes.append(f"GOAL MISSED in: {', '.join(missed)} (see the change table)")
    return report


def _significant(ci: dict[str, float]) -> int:
    """+1 if the CI lies above zero, -1 below, 0 otherwise (or undefined)."""
    if not (math.isfinite(ci["lo"]) and math.isfinite(ci["hi"])):
        return 0
    return 1 if ci["lo"] > 0 else (-1 if ci["hi"] < 0 else 0)


def _pct(ci: dict[str, float]) -> str:
    """The paired change as a percentage of the agnostic mean, with its interval."""
    rel = ci.get("rel_pct", math.nan)
    if not math.isfinite(rel) or ci["mean"] == 0:
        return "n/a"
    k = rel / ci["mean"]
    lo, hi = ci["lo"] * k, ci["hi"] * k
    return f"{rel:+.1f} [{lo:+.1f}, {hi:+.1f}]" if math.isfinite(lo) else f"{rel:+.1f}"


def _yes(flag: bool) -> str:
    return "yes" if flag else "NO"


def figures(folder, runs: list[dict[str, Any]], worlds: list[str]) -> None:
    from launch_scripts.eval_plots import ci_bars, topview_figure, world_scene

    for w in worlds:
        panels = []
        for m in METHODS:
            traced = [r for r in _group(runs, w, m) if "trace" in r]
            if traced:
                r = traced[0]
                vis = np.mean([a["mean_visible"] for a in r["agents"]])
                cov = np.mean([a["mean_covisible"] for a in r["agents"]])
                panels.append((r["trace"], f"{w}, perception-{m} (seed {r['seed']}): visible {vis:.0f}, "
                                           f"covisible {cov:.0f}, success {'yes' if r['success'] else 'no'}"))
        if panels:
            topview_figure(folder.figure_path(f"topview-{w}"), panels, world_scene(w),
                           suptitle=f"{w}: red/blue seen by one agent, purple covisible; o start, * goal")
    present = [w for w in worlds if any(r["world"] == w for r in runs)]
    if not present:
        return
    for key, label in (("mean_visible", "visible landmarks per step"), ("mean_covisible", "covisible per step"),
                       ("final_error_m", "final position error (m)")):
        series = {m: [mean_ci(agent_values(_group(runs, w, m), key)) for w in present] for m in METHODS}
        ci_bars(folder.figure_path(f"bars-{key}"), present, series, ylabel=label,
                title=f"{label}: mean and 95 % CI")
