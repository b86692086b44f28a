"""``covis eval alignment``: the paper's Table II, inter-agent separation error under injected drift.

Protocol. Two agents hover 0.6 m apart along x for 30 s (the ``room`` world, at
``(-0.3, -3, 1.2)`` and ``(0.3, -3, 1.2)``, both facing the textured south wall 2 m away, as the
paper's two UAVs faced their scene). They hold their positions through the agents' own logic:
the goal is the start and the goal tolerance is generous, so each agent is at its goal from
the first planning step and hovers there (``hover_before_land_s`` longer than the run); the
communication step still runs every 0.1 s, exchanging maps, aligning, and updating the
persistent correction exactly as in flight. At ``t_inject`` (2 s, after the first alignments)
agent ``a1``'s VIO estimate jumps by ``-D`` along one axis (:meth:`sim_world.world.World.inject_drift`,
a fault its covariance does not know about). Its vehicle flies on that VIO (as a PX4 fusing
it would), so it physically moves by ``+D`` while its estimate stays at the hold point: away
from ``a0`` along x, towards the room along y, up along z.

Separation. ``d(t) = |s1(t) - s2(t)|``: true from the world; estimated from each agent's
*corrected* estimate in W, ``T_W_V @ T_V_B`` through its persistent correction (what the agent
believes and what its planner uses for the other's position); the error is
``d_est(t) - d_true(t)`` sampled at every planning step (10 Hz). RMSE over the 30 s after the
injection, so the transient until the correction has absorbed the drift is included. Without
alignment (``share_maps = false``: no maps exchanged, nothing corrected) the error stays at
the drift's effect on the distance (``D`` along x, ``sqrt(0.36 + D^2) - 0.6`` across it). The
relative-vector error ``|(s1 - s2)_est - (s1 - s2)_true|`` and each agent's absolute error are
reported too: alignment can only fix the *relative* frame (a common shift of both agents is
unobservable from their maps), and the drift is split between the two corrections by their
priors, so each agent keeps about half of it as an absolute error.

Tables: Table II (X, Y, Z at D = 0.5 m, with/without alignment, reduction %), the drift-size
sweep (0.1 - 2 m along x), and the matching-outlier sweep (``SimConfig.vio.descriptor_confusion``:
the fraction of each map reported with another landmark's descriptor). Goal: >= 90 % reduction
on every axis (the paper: 58 - 65 %).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.agent_config import AgentConfig
from launch_scripts.bench_report import BenchReport, Table
from launch_scripts.eval_common import (
    Progress,
    add_common_arguments,
    fmt_ci,
    mean_ci,
    open_run_folder,
    run_tasks,
    runs_of,
    workers_of,
)
from launch_scripts.lockstep import LockstepConfig, run_lockstep
from protocol.errors import ConfigError
from sim_world.world import SimConfig, World

AXES = {"X": 0, "Y": 1, "Z": 2}
HOVER_STARTS = ((-0.3, -3.0, 1.2, -math.pi / 2), (0.3, -3.0, 1.2, -math.pi / 2))
DRIFTED = 1  # the agent whose estimate is displaced
PAPER = {"X": (0.510, 0.212, 58.3), "Y": (0.165, 0.058, 65.0), "Z": (0.219, 0.082, 62.7)}
RECOVERED_M = 0.05  # separation error below which the drift counts as absorbed


@dataclass(frozen=True)
class HoverTask:
    axis: str
    drift_m: float
    outliers: float
    aligned: bool
    seed: int
    window_s: float = 30.0
    t_inject_s: float = 2.0

    @property
    def key(self) -> tuple:
        return (self.axis, self.drift_m, self.outliers, self.aligned)


def hover_config(aligned: bool) -> AgentConfig:
    base = AgentConfig()
    behaviour = dataclasses.replace(base.behaviour, share_maps=aligned, goal_tolerance_m=1.0,
                                    hover_before_land_s=1e6)
    return dataclasses.replace(base, behaviour=behaviour)


def hover_run(task: HoverTask) -> dict[str, Any]:
    """One hover: the separation error series and its figures (module docstring)."""
    cpu0 = time.process_time()
    starts = np.array(HOVER_STARTS)
    sim = SimConfig(start_airborne=True, vio=dataclasses.replace(SimConfig().vio, descriptor_confusion=task.outliers))
    cfg = LockstepConfig(world="room", n_agents=2, seed=task.seed, duration_s=task.t_inject_s + task.window_s + 1e-3,
                         agent=hover_config(task.aligned), sim=sim, stop_when_done=False)

    world = World("room", 2, task.seed, sim, starts=starts, goals=starts[:, :3])
    offset = np.zeros(3)
    offset[AXES[task.axis]] = -task.drift_m
    world.inject_drift(DRIFTED, offset, at_s=task.t_inject_s)
    result = run_lockstep(cfg, world=world)
    t = np.array([s.t_s for s in result.steps])
    p_true = np.array([s.p_true for s in result.steps])
    p_est = np.array([s.p_est for s in result.steps])
    rel_true = p_true[:, 1] - p_true[:, 0]
    rel_est = p_est[:, 1] - p_est[:, 0]
    err = np.linalg.norm(rel_est, axis=1) - np.linalg.norm(rel_true, axis=1)
    vec_err = np.linalg.norm(rel_est - rel_true, axis=1)
    abs_err = np.linalg.norm(p_est - p_true, axis=2)
    win = t >= task.t_inject_s
    last = t >= task.t_inject_s + task.window_s - 20.0
    rec = next((float(t[k] - task.t_inject_s) for k in np.flatnonzero(win)
                if np.all(np.abs(err[k:]) < RECOVERED_M)), math.nan)
    aligned_steps = sum(r.get("status") == "aligned" for r in result.comm_records[DRIFTED])
    return {
        **dataclasses.asdict(task),
        "rmse_m": _rmse(err[win]), "rmse_vector_m": _rmse(vec_err[win]),
        "rmse_last20_m": _rmse(err[last]),
        "abs_error_end_m": abs_err[-1].tolist(),
        "true_separation_end_m": float(np.linalg.norm(rel_true[-1])),
        "recovery_s": rec, "alignments": int(aligned_steps), "comm_steps": len(result.comm_records[DRIFTED]),
        "series": {"t_s": t[::2].round(3).tolist(), "error_m": err[::2].round(4).tolist()},
        "cpu_s": time.process_time() - cpu0,
    }


def _rmse(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, runs=5, runs_help="seeds per setting")
    parser.add_argument("--window-s", type=float, default=None, help="hover after the injection (default 30 s)")
    parser.add_argument("--drifts-m", type=float, nargs="+", default=[0.1, 0.25, 0.5, 1.0, 2.0],
                        help="drift sizes of the sweep along x (m)")
    parser.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.5],
                        help="matching-outlier fractions of the sweep (descriptor_confusion)")


def make_tasks(args: argparse.Namespace) -> list[HoverTask]:
    n = runs_of(args, quick_runs=1)
    window = args.window_s if args.window_s is not None else (8.0 if args.quick else 30.0)
    if not window > 0:
        raise ConfigError("--window-s", "must be positive")
    if any(not 0 < d <= 2.5 for d in args.drifts_m):
        raise ConfigError("--drifts-m", "each drift must be in (0, 2.5] m (the gate accepts up to 3 m)")
    if any(not 0 <= o < 1 for o in args.outliers):
        raise ConfigError("--outliers", "each fraction must be in [0, 1)")
    t_inject = 1.0 if args.quick else 2.0
    keys: list[tuple] = []
    axes = ("X",) if args.quick else tuple(AXES)
    for axis in axes:  # Table II
        keys += [(axis, 0.5, 0.0, aligned) for aligned in (False, True)]
    if not args.quick:
        keys += [("X", d, 0.0, a) for d in args.drifts_m for a in (False, True)]
        keys += [("X", 0.5, o, True) for o in args.outliers]
    unique = list(dict.fromkeys(keys))
    return [HoverTask(*k, seed=args.seed + s, window_s=window, t_inject_s=t_inject) for k in unique for s in range(n)]


def run(args: argparse.Namespace) -> BenchReport:
    tasks = make_tasks(args)
    folder = open_run_folder("alignment", args)
    outcomes = run_tasks(hover_run, tasks, workers=workers_of(args), progress=Progress("eval alignment", len(tasks)))
    runs = [o.value for o in outcomes if o.ok]
    folder.save_raw(runs)
    failures = [{"task": dataclasses.asdict(t), "error": o.error} for t, o in zip(tasks, outcomes, strict=True)
                if not o.ok]
    report = summarize(runs, args)
    if failures:
        report.notes.append(f"{len(failures)} runs failed to execute and are excluded (results.json 'failures')")
    figures(folder, runs)
    config = {"hover_starts": HOVER_STARTS, "drifted_agent": DRIFTED, "window_s": tasks[0].window_s,
              "t_inject_s": tasks[0].t_inject_s, "runs_per_setting": runs_of(args, 1), "world": "room",
              "recovered_below_m": RECOVERED_M}
    folder.write(report, config=config, runs=runs, seed=args.seed, publish=args.publish, extra={"failures": failures})
    report.notes.append(f"run folder: {folder.path}")
    return report


def _select(runs, axis, drift, outliers, aligned):
    key = (axis, drift, outliers, aligned)
    return [r for r in runs if (r["axis"], r["drift_m"], r["outliers"], r["aligned"]) == key]


def _reduction(old: list[dict], new: list[dict]) -> float:
    a = np.mean([r["rmse_m"] for r in old]) if old else math.nan
    b = np.mean([r["rmse_m"] for r in new]) if new else math.nan
    return float(100.0 * (1.0 - b / a)) if a > 0 else math.nan


def summarize(runs: list[dict[str, Any]], args: argparse.Namespace) -> BenchReport:
    figs: dict[str, Any] = {}
    t2 = Table("Table II: RMSE of d(t) = |s1 - s2| (estimated vs true) over the hover after a 0.5 m drift (mean "
               "[95 % CI] over seeds)",
               ["axis", "runs", "RMSE old m", "RMSE new m", "reduction %", "goal >= 90 %", "paper old/new/%",
                "vector RMSE new m", "last 20 s new m", "recovery s"])
    for axis in AXES:
        old, new = _select(runs, axis, 0.5, 0.0, False), _select(runs, axis, 0.5, 0.0, True)
        if not (old and new):
            continue
        red = _reduction(old, new)
        s = {"rmse_old_m": mean_ci([r["rmse_m"] for r in old]), "rmse_new_m": mean_ci([r["rmse_m"] for r in new]),
             "reduction_pct": red, "vector_rmse_new_m": mean_ci([r["rmse_vector_m"] for r in new]),
             "rmse_last20_new_m": mean_ci([r["rmse_last20_m"] for r in new]),
             "recovery_s": mean_ci([r["recovery_s"] for r in new]),
             "abs_error_end_m": mean_ci([float(np.mean(r["abs_error_end_m"])) for r in new]),
             "goal_met": bool(red >= 90.0)}
        figs[f"table2.{axis}"] = s
        p = PAPER[axis]
        t2.add(axis, len(new), fmt_ci(s["rmse_old_m"], 3), fmt_ci(s["rmse_new_m"], 3), red,
               "yes" if s["goal_met"] else "NO", f"{p[0]:.3f} / {p[1]:.3f} / {p[2]:.1f}",
               fmt_ci(s["vector_rmse_new_m"], 3), fmt_ci(s["rmse_last20_new_m"], 3), fmt_ci(s["recovery_s"], 1))
    tables = [t2]
    sweep = Table("drift-size sweep along x (no outliers)", ["drift m", "RMSE old m", "RMSE new m", "reduction %",
                                                             "recovery s", "alignments/steps"])
    for d in sorted({r["drift_m"] for r in runs if r["axis"] == "X" and r["outliers"] == 0.0}):
        old, new = _select(runs, "X", d, 0.0, False), _select(runs, "X", d, 0.0, True)
        if not (old and new):
            continue
        red = _reduction(old, new)
        figs[f"drift.{d:g}"] = {"rmse_old_m": mean_ci([r["rmse_m"] for r in old]),
                                "rmse_new_m": mean_ci([r["rmse_m"] for r in new]), "reduction_pct": red,
                                "recovery_s": mean_ci([r["recovery_s"] for r in new])}
        sweep.add(d, fmt_ci(figs[f"drift.{d:g}"]["rmse_old_m"], 3), fmt_ci(figs[f"drift.{d:g}"]["rmse_new_m"], 3), red,
                  fmt_ci(figs[f"drift.{d:g}"]["recovery_s"], 1), _aligned_share(new))
    if len(sweep.rows) > 1:
        tables.append(sweep)
    outl = Table("matching-outlier sweep (0.5 m drift along x, with alignment)",
                 ["outlier fraction", "RMSE new m", "reduction %", "recovery s", "alignments/steps"])
    old = _select(runs, "X", 0.5, 0.0, False)
    for o in sorted({r["outliers"] for r in runs if r["aligned"] and r["axis"] == "X" and r["drift_m"] == 0.5}):
        new = _select(runs, "X", 0.5, o, True)
        red = _reduction(old, new)
        figs[f"outliers.{o:g}"] = {"rmse_new_m": mean_ci([r["rmse_m"] for r in new]), "reduction_pct": red,
                                   "recovery_s": mean_ci([r["recovery_s"] for r in new])}
        outl.add(o, fmt_ci(figs[f"outliers.{o:g}"]["rmse_new_m"], 3), red,
                 fmt_ci(figs[f"outliers.{o:g}"]["recovery_s"], 1), _aligned_share(new))
    if len(outl.rows) > 1:
        tables.append(outl)
    report = BenchReport("eval alignment", tables, figs)
    report.notes += [
        "estimated separation: from each agent's corrected estimate in W (VIO through its persistent correction); "
        "RMSE over the whole window after the injection, transient included",
        f"recovery: time after the injection from which |d_est - d_true| stays below {RECOVERED_M} m",
        "alignment fixes the relative frame only: each agent keeps about half the drift as an absolute error "
        "(figures 'abs_error_end_m')",
    ]
    missed = [a for a in AXES if f"table2.{a}" in figs and not figs[f"table2.{a}"]["goal_met"]]
    if missed:
        report.notes.append(f"GOAL MISSED (>= 90 % reduction) on: {', '.join(missed)}")
    return report


def _aligned_share(runs: list[dict]) -> str:
    a = sum(r["alignments"] for r in runs)
    s = sum(r["comm_steps"] for r in runs)
    return f"{a}/{s}"


def figures(folder, runs: list[dict[str, Any]]) -> None:
    from launch_scripts.topview import _matplotlib

    plt = _matplotlib()
    present = [a for a in AXES if _select(runs, a, 0.5, 0.0, True)]
    if present:
        fig, axes = plt.subplots(1, len(present), figsize=(4.2 * len(present), 3.2), dpi=110, squeeze=False)
        for ax, axis in zip(axes[0], present, strict=True):
            for aligned, c in ((False, "tab:red"), (True, "tab:blue")):
                for k, r in enumerate(_select(runs, axis, 0.5, 0.0, aligned)):
                    s = r["series"]
                    ax.plot(s["t_s"], s["error_m"], c=c, lw=0.9, alpha=0.7,
                            label=("with alignment" if aligned else "without") if k == 0 else None)
            ax.axhline(0.0, c="0.5", lw=0.6)
            ax.set_title(f"0.5 m drift along {axis}", fontsize=9)
            ax.set_xlabel("t (s)")
            ax.set_ylabel("d_est - d_true (m)")
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(folder.figure_path("separation-error"))
        plt.close(fig)
    sweep = sorted({r["drift_m"] for r in runs if r["axis"] == "X" and r["outliers"] == 0.0})
    if len(sweep) > 1:
        fig, ax = plt.subplots(figsize=(4.6, 3.2), dpi=110)
        for aligned, c, lab in ((False, "tab:red", "without alignment"), (True, "tab:blue", "with alignment")):
            m = [np.mean([r["rmse_m"] for r in _select(runs, "X", d, 0.0, aligned)] or [math.nan]) for d in sweep]
            ax.plot(sweep, m, "o-", c=c, label=lab)
        ax.set_xlabel("drift along x (m)")
        ax.set_ylabel("RMSE of d(t) (m)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(folder.figure_path("drift-sweep"))
        plt.close(fig)
