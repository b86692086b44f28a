"""``covis eval rewards``: the paper's Fig. 4, the reward terms of one planning step.

The ``wall`` world (a floor and a textured wall to the north; agent ``a0``'s goal lies to the
south-east, so goal progress and feature visibility pull apart). Both agents fly in lockstep
from their starts until ``--at-s`` (default 0.55 s: maps exchanged and aligned, the neighbour's
plan received). At the planning step at that time, agent ``a0``'s own core plans once more
with ``--candidates`` (500) candidates and every check on every candidate
(``CheckStrategy.ALL``), on a copy of the core (so the flight is not disturbed): the very
code that flies (:meth:`agent.core.AgentCore.propose_plan` -> :func:`agent.planner.plan`:
the candidate sampling in the camera's view, ``score_trajectories``, the checks), only with
more candidates so the reward landscape is visible.

Drawn: every candidate's path coloured by its perception reward ``R_perc`` and, beside it, by
its goal progress ``R_goal``; the best feasible candidate of each term alone; the planner's
choice (Algorithm 1 on ``k_goal R_goal + k_perc_eff R_perc`` with the progress floor); the
neighbour's shared trajectory (purple); and a scatter of the two terms. The table gives the
three selected candidates' terms and visible / covisible counts per pose.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import time
from typing import Any

import numpy as np

from agent.planner_config import CheckStrategy
from agent.primitives import MinJerkTrajectory
from launch_scripts.bench_report import BenchReport, Table
from launch_scripts.eval_common import add_common_arguments, open_run_folder
from launch_scripts.lockstep import LockstepConfig, run_lockstep
from protocol.errors import ConfigError
from sim_world.world import SimConfig

STUDIED = 0  # the agent whose planning step is shown


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, runs=1, runs_help="one planning step is studied; --runs is ignored")
    parser.add_argument("--candidates", type=int, default=500, help="candidates of the studied step (default 500)")
    parser.add_argument("--at-s", type=float, default=0.55, help="time of the studied planning step (default 0.55 s)")
    parser.add_argument("--world", default="wall", help="world (default wall, the paper's Fig. 4 setting)")


def study_step(world: str, seed: int, at_s: float, candidates: int) -> dict[str, Any]:
    """Fly to ``at_s`` and plan agent ``a0``'s step there with ``candidates`` candidates."""
    captured: dict[str, Any] = {}

    def on_tick(w, cores, t_s):
        if "proposal" in captured or t_s + 1e-9 < at_s:
            return
        core = copy.deepcopy(cores[STUDIED])
        p = core.config.planner
        core.config = dataclasses.replace(core.config, planner=dataclasses.replace(
            p, checks=CheckStrategy.ALL, sampling=dataclasses.replace(p.sampling, n_traj=candidates)))
        now = w.stamp_ns
        t0 = time.perf_counter()
        captured["proposal"] = core.propose_plan(now)
        captured["plan_ms"] = (time.perf_counter() - t0) * 1e3
        captured["t_s"] = t_s
        captured["neighbours"] = core.neighbours.live_plans(now, count=False)
        captured["now_ns"] = now
        captured["config"] = core.config.planner

    cfg = LockstepConfig(world=world, n_agents=2, seed=seed, duration_s=at_s + 0.1, stop_when_done=False,
                         sim=SimConfig(start_airborne=True))
    result = run_lockstep(cfg, on_tick=on_tick)
    if "proposal" not in captured or captured["proposal"].result is None:
        raise RuntimeError(f"agent a0 did not plan at {at_s} s (mode {result.cores[STUDIED].mode.value})")
    captured["result"] = result
    return captured


def select(res, cfg) -> dict[str, int]:
    """Indices of the planner's choice and of the best feasible candidate of each term alone and of
    the plain weighted sum (without the progress floor)."""
    ok = feasible(res)
    s = res.scores
    out = {"chosen": int(res.index)}
    if ok.any():
        idx = np.flatnonzero(ok)
        out["best_perception"] = int(idx[np.argmax(s.r_perc[idx])])
        out["best_progress"] = int(idx[np.argmax(s.r_goal[idx])])
        out["best_weighted_sum"] = int(idx[np.argmax(s.total[idx])])
    return out


def feasible(res) -> np.ndarray:
    from agent.feasibility import InputFeasibility
    from agent.planner import CheckOutcome

    p = int(CheckOutcome.PASS)
    return ((res.dynamic == int(InputFeasibility.FEASIBLE)) & (res.position == p) & (res.static == p)
            & (res.inter_agent == p))


def run(args: argparse.Namespace) -> BenchReport:
    if args.candidates < 2:
        raise ConfigError("--candidates", "must be at least 2")
    if not args.at_s > 0:
        raise ConfigError("--at-s", "must be positive")
    folder = open_run_folder("rewards", args)
    cap = study_step(args.world, args.seed, args.at_s, args.candidates)
    res, cfg = cap["proposal"].result, cap["config"]
    picks = select(res, cfg)
    s = res.scores
    ok = feasible(res)
    table = Table(f"one planning step of a0 in '{args.world}' at t = {cap['t_s']:.2f} s: {res.candidates.n} candidates "
                  f"({int(ok.sum())} feasible), k_perc_eff = {s.perception_weight:.4f}",
                  ["candidate", "index", "R_goal m/s", "R_perc nats", "total", "visible/pose", "covisible/pose",
                   "duration s", "end point (m)"])
    figs: dict[str, Any] = {"candidates": int(res.candidates.n), "feasible": int(ok.sum()),
                            "perception_weight": float(s.perception_weight), "k_goal": cfg.k_goal,
                            "t_s": cap["t_s"], "plan_ms": cap["plan_ms"], "status": res.status.value,
                            "counters": res.counters}
    end = res.candidates.final_state()[0]
    for name, k in picks.items():
        if k < 0:
            continue
        row = {"index": k, "r_goal_mps": float(s.r_goal[k]), "r_perc_nats": float(s.r_perc[k]),
               "total": float(s.total[k]), "visible_per_pose": float(s.visible[k].mean()),
               "covisible_per_pose": float(s.covisible[k].mean()), "duration_s": float(res.candidates.duration_s[k]),
               "end_W_m": end[k].round(2).tolist()}
        figs[name] = row
        table.add(name.replace("_", " "), k, row["r_goal_mps"], row["r_perc_nats"], row["total"],
                  row["visible_per_pose"], row["covisible_per_pose"], row["duration_s"], str(row["end_W_m"]))
    report = BenchReport("eval rewards", [table], figs)
    report.notes += [
        "best perception / progress / weighted sum: the best feasible candidate of that term alone; "
        "chosen: Algorithm 1 with the progress floor (candidates within the floor first, then by total)",
        "visible / covisible: the planner's own counts at the candidate's sampled poses (map points in the frustum; "
        "covisible: also in the neighbour's predicted view)",
    ]
    figure(folder.figure_path("rewards"), cap, picks, args.world)
    runs = [{"r_goal_mps": s.r_goal.tolist(), "r_perc_nats": s.r_perc.tolist(), "total": s.total.tolist(),
             "feasible": ok.tolist(), "eligible": None if s.eligible is None else s.eligible.tolist()}]
    folder.write(report, config={"world": args.world, "at_s": args.at_s, "candidates": args.candidates,
                                 "agent": "a0"}, runs=runs, seed=args.seed, publish=args.publish)
    report.notes.append(f"run folder: {folder.path}")
    return report


def figure(path, cap: dict[str, Any], picks: dict[str, int], world: str) -> None:
    from launch_scripts.eval_plots import _save, world_scene
    from launch_scripts.topview import _matplotlib, draw_obstacles

    plt = _matplotlib()
    res = cap["proposal"].result
    s = res.scores
    ok = feasible(res)
    trajs = res.candidates
    T = trajs.duration_s
    tt = T[:, None] * np.linspace(0.0, 1.0, 24)[None, :]
    paths = trajs.position(tt)  # (n, 24, 3)
    lm = cap["result"].world.env.landmarks.positions_W
    scene = world_scene(world)
    goal = cap["result"].goals[STUDIED]
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2), dpi=110)
    styles = {"best_perception": ("tab:green", "best perception"), "best_progress": ("tab:orange", "best progress"),
              "chosen": ("black", "chosen (weighted sum, progress floor)")}
    for ax, values, label, cmap in ((axes[0], s.r_perc, "R_perc (nats)", "viridis"),
                                    (axes[1], s.r_goal, "R_goal (m/s)", "plasma")):
        if scene is not None:
            draw_obstacles(ax, scene)
        near = (np.abs(lm[:, 0] - paths[:, 0, 0].mean()) < 14) & (np.abs(lm[:, 1] - paths[:, 0, 1].mean()) < 10)
        ax.scatter(lm[near, 0], lm[near, 1], s=1.5, c="0.6", lw=0, zorder=1)
        lo, hi = float(np.min(values[ok])) if ok.any() else 0.0, float(np.max(values[ok])) if ok.any() else 1.0
        norm = plt.Normalize(lo, hi)
        cm = plt.get_cmap(cmap)
        for k in np.flatnonzero(~ok):
            ax.plot(paths[k, :, 0], paths[k, :, 1], c="0.85", lw=0.5, zorder=2)
        for k in np.flatnonzero(ok)[np.argsort(values[ok])]:
            ax.plot(paths[k, :, 0], paths[k, :, 1], c=cm(norm(values[k])), lw=0.7, alpha=0.8, zorder=3)
        for name, (c, lab) in styles.items():
            k = picks.get(name, -1)
            if k >= 0:
                ax.plot(paths[k, :, 0], paths[k, :, 1], c=c, lw=2.6, zorder=5, label=lab)
        for msg in cap["neighbours"]:
            nb = MinJerkTrajectory.from_plan_message(msg)
            q = nb.position(np.linspace(0.0, float(nb.duration_s[0]), 40))[0]
            ax.plot(q[:, 0], q[:, 1], c="purple", lw=2.2, zorder=4, label=f"neighbour {msg.agent}'s plan")
        ax.plot(*paths[0, 0, :2], "o", c="k", mfc="white", ms=7, zorder=6)
        ax.plot(*goal[:2], "*", c="k", ms=13, zorder=6, label="goal")
        sm = plt.cm.ScalarMappable(norm=norm, cmap=cm)
        fig.colorbar(sm, ax=ax, shrink=0.8, label=label)
        ax.set_aspect("equal")
        x0, y0 = paths[:, :, 0].min() - 1.0, min(paths[:, :, 1].min(), goal[1]) - 1.0
        x1, y1 = max(paths[:, :, 0].max(), goal[0]) + 1.0, max(paths[:, :, 1].max(), 4.5) + 0.5
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"candidates coloured by {label} (grey: infeasible)", fontsize=9)
    axes[0].legend(loc="lower left", fontsize=7)
    ax = axes[2]
    ax.scatter(s.r_goal[~ok], s.r_perc[~ok], s=8, facecolors="none", edgecolors="0.6", label="infeasible")
    ax.scatter(s.r_goal[ok], s.r_perc[ok], s=8, c="tab:blue", label="feasible")
    for name, (c, lab) in styles.items():
        k = picks.get(name, -1)
        if k >= 0:
            ax.scatter([s.r_goal[k]], [s.r_perc[k]], s=70, c=c, marker="D", zorder=5, label=lab)
    w = float(s.perception_weight)
    k = picks["chosen"]
    if k >= 0 and w > 0 and math.isfinite(w):
        x = np.linspace(float(s.r_goal.min()), float(s.r_goal.max()), 10)
        ax.plot(x, (float(s.total[k]) - cap["config"].k_goal * x) / w, "k--", lw=0.8, label="equal total")
        ax.set_ylim(float(np.min(s.r_perc)) - 2.0, float(np.max(s.r_perc)) + 2.0)
    ax.set_xlabel("R_goal (m/s)")
    ax.set_ylabel("R_perc (nats)")
    ax.set_title("the two terms of every candidate", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle(f"{world}: one planning step of a0 at t = {cap['t_s']:.2f} s, {res.candidates.n} candidates",
                 fontsize=10)
    fig.tight_layout()
    _save(fig, path)
