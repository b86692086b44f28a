"""One evaluated swarm flight in lockstep, and the figures of merit the evaluations report.

:func:`fly` runs :func:`launch_scripts.lockstep.run_lockstep` for a :class:`FlightTask` (world,
seed, the agents' configuration, a time limit) and reduces the result to a small dictionary
(picklable, JSON-ready) so that hundreds of runs can go through the process pool. What each
figure means (all ground truth from the simulated world; agents never see it):

* ``mean_visible`` / ``mean_covisible`` (per agent): landmarks in the agent's camera view
  (frustum, range, not occluded), and in its view *and* another agent's at the same frame,
  averaged over the agent's planning steps while it flies (mode ``flying``: from the start to
  reaching its goal; hovering at the goal is not counted, so a fast agent is not credited with
  the view of its goal).
* ``final_error_m``: true position at the end of the run minus the goal. A run ends when every
  agent has reached its goal by its own estimate and hovered there for
  ``hover_before_land_s`` (or crashed, or the time limit passed), so this is where the agent
  actually settled.
* ``final_vio_error_m``: the raw VIO estimate's position error at the last frame (drift, without
  the alignment's correction); ``final_est_error_m``: the agent's corrected estimate in W
  (what it believes) minus truth.
* ``vio_failures``: entries into the failed state (too few features tracked for too long).
* ``collided``: hit an obstacle (the world's collision check); ``min_separation_m``: closest
  true approach of any two vehicles at any control step; ``contact``: closer than two vehicle
  radii (a mid-air collision).
* ``reached_goal``: the agent's own decision (its corrected estimate within
  ``goal_tolerance_m``) within the time limit; ``success`` (per run): every agent reached its
  goal, none collided or touched another, all within the time limit.
* ``blind_s``: time with fewer than the VIO's ``min_features`` landmarks in view;
  ``region_s``: time with the true position inside ``FlightTask.region_xy`` (e.g. the sparse
  world's featureless half).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.agent_config import AgentConfig
from launch_scripts.lockstep import LockstepConfig, RunResult, run_lockstep
from protocol.messages import AgentMode
from sim_world.world import SimConfig

_REACHED = (AgentMode.HOVER.value, AgentMode.LANDING.value, AgentMode.LANDED.value)


@dataclass(frozen=True)
class FlightTask:
    """One lockstep flight to evaluate. ``label``: the method or setting (for grouping);
    ``region_xy``: ``((x_min, y_min), (x_max, y_max))`` whose occupancy time is reported;
    ``keep_trace``: also return the trajectories and who saw which landmark (for figures)."""

    world: str
    seed: int
    label: str
    agent: AgentConfig = field(default_factory=AgentConfig)
    sim: SimConfig = field(default_factory=lambda: SimConfig(start_airborne=True))
    time_limit_s: float = 60.0
    n_agents: int = 2
    region_xy: tuple[tuple[float, float], tuple[float, float]] | None = None
    keep_trace: bool = False


def fly(task: FlightTask) -> dict[str, Any]:
    """Run the flight and return its figures (see the module docstring)."""
    cpu0, wall0 = time.process_time(), time.perf_counter()
    cfg = LockstepConfig(world=task.world, n_agents=task.n_agents, seed=task.seed, duration_s=task.time_limit_s,
                         agent=task.agent, sim=task.sim, stop_when_done=True)
    result = run_lockstep(cfg)
    out = flight_metrics(result, task)
    out.update(world=task.world, seed=task.seed, label=task.label, cpu_s=time.process_time() - cpu0,
               wall_s=time.perf_counter() - wall0)
    if task.keep_trace:
        out["trace"] = flight_trace(result)
    return out


def flying_mask(result: RunResult) -> np.ndarray:
    """``(n_steps, n)`` bool: agent i was flying freely (not yet at its goal) at planning step k."""
    n = len(result.agents)
    k = len(result.steps)
    mask = np.zeros((k, n), dtype=bool)
    for i in range(n):
        recs = result.plan_records[i][:k]
        mask[:len(recs), i] = [r.get("mode") == AgentMode.FLYING.value for r in recs]
    return mask


def flight_metrics(result: RunResult, task: FlightTask) -> dict[str, Any]:
    """The per-run figures of merit (see the module docstring)."""
    n = len(result.agents)
    world = result.world
    vis = np.array([s.visible for s in result.steps]).reshape(-1, n)
    cov = np.array([s.covisible for s in result.steps]).reshape(-1, n, n)
    fly_mask = flying_mask(result)
    frames = result.frames_truth
    p_frames = np.array([f.T_W_B[:, :3, 3] for f in frames])  # (F, n, 3)
    counts = np.array([f.visible.sum(axis=1) for f in frames])  # (F, n)
    dt_frame = world.frame_period_s
    min_features = world.config.vio.min_features
    T_true_end = np.array([world.vehicle_state(i).p_W for i in range(n)])
    last = frames[-1]
    radius = world.config.vehicle_radius_m
    agents = []
    for i, a in enumerate(result.agents):
        core = result.cores[i]
        m = fly_mask[:, i]
        partners = cov[:, i, :].sum(axis=1)
        est = core.estimate(world.stamp_ns)
        t_goal = result.t_mode_s(i, AgentMode.HOVER)
        in_region = np.zeros(len(frames), dtype=bool)
        if task.region_xy is not None:
            (x0, y0), (x1, y1) = task.region_xy
            p = p_frames[:, i]
            in_region = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
        agents.append({
            "agent": a,
            "reached_goal": core.mode.value in _REACHED,
            "t_goal_s": t_goal,
            "final_error_m": float(np.linalg.norm(T_true_end[i] - result.goals[i])),
            "final_vio_error_m": float(np.linalg.norm(last.T_W_B_est[i][:3, 3] - last.T_W_B[i][:3, 3])),
            "final_est_error_m": float(np.linalg.norm(est[0] - T_true_end[i])) if est is not None else float("nan"),
            "mean_visible": float(vis[m, i].mean()) if m.any() else float("nan"),
            "mean_covisible": float(partners[m].mean()) if m.any() and n > 1 else float("nan"),
            "flying_steps": int(m.sum()),
            "vio_failures": int(world.drift.failures[i]),
            "collided": bool(world.collided[i]),
            "blind_s": float((counts[:, i] < min_features).sum() * dt_frame),
            "region_s": float(in_region.sum() * dt_frame),
            "path_length_m": float(np.linalg.norm(np.diff(p_frames[:, i], axis=0), axis=1).sum()),
            "brakes": int(core.counters.get("brakes", 0)),
            "recovery_turns": int(core.counters.get("recovery_turns", 0)),
        })
    contact = result.min_separation_m < 2.0 * radius
    success = all(x["reached_goal"] and not x["collided"] for x in agents) and not contact
    return {"agents": agents, "duration_s": result.duration_s, "min_separation_m": result.min_separation_m,
            "contact": bool(contact), "success": bool(success), "d_safe_m": task.agent.planner.safety.d_safe_m}


def flight_trace(result: RunResult, stride_frames: int = 2) -> dict[str, Any]:
    """What a top-view figure needs: true positions ``(T, n, 3)`` every ``stride_frames`` frames,
    landmarks, and per landmark a bitmask of the agents that saw it and whether two saw it at
    the same frame."""
    frames = result.frames_truth
    vis = np.array([f.visible for f in frames])  # (F, n, L)
    n = vis.shape[1]
    bits = np.zeros(vis.shape[2], dtype=np.int64)
    for i in range(n):
        bits |= vis[:, i, :].any(axis=0).astype(np.int64) << i
    coseen = (vis.sum(axis=1) >= 2).any(axis=0)
    return {"p_W": np.array([f.T_W_B[:, :3, 3] for f in frames[::stride_frames]]),
            "landmarks_W": result.world.env.landmarks.positions_W.copy(), "seen_by": bits, "coseen": coseen,
            "starts": result.world.starts.copy(), "goals": result.goals.copy(), "agents": list(result.agents)}


def agent_values(runs: list[dict[str, Any]], key: str, agent: int | None = None) -> list[float]:
    """One value per run: agent ``agent``'s ``key``, or (``agent=None``) the mean over the agents."""
    out = []
    for r in runs:
        vals = [a[key] for a in r["agents"]] if agent is None else [r["agents"][agent][key]]
        vals = [float(v) for v in vals if v is not None and np.isfinite(v)]
        out.append(float(np.mean(vals)) if vals else float("nan"))
    return out
