"""Lockstep swarm: the agents' own decision logic against the simulated world, in one process.

This is the deterministic batch mode of the evaluations. Each agent is the same
:class:`agent.core.AgentCore` that ``covis agent`` runs; only the shell differs: instead of
Zenoh, messages go through an in-process mailbox (optionally delayed by ``latency_s``), and
instead of MAVLink the setpoints go straight to the simulated vehicle, which flies on its VIO
estimate as a PX4 fusing that VIO would (:meth:`sim_world.world.World.command_vio`).
Planning takes no simulated time (the process runtime measures and enforces the real budget).

Clocks, all on simulated time: the world at its physics rate with camera frames at 20 Hz, the
setpoint loop at ``control_rate_hz``, communication and planning at the agent's configured
rates. Vehicles start hovering at their start positions (no take-off). A run ends at
``duration_s`` or, with ``stop_when_done``, when every agent has either reached its goal and
hovered there (``LANDING``) or crashed (a crashed vehicle lies on the ground: nothing more
happens to it, so the evaluation does not pay for simulating it).

Besides the per-plan-step truth, a run records each agent's mode changes (``mode_log``: when it
started flying, reached its goal, asked to land) and the closest approach of any two vehicles
at every control step (``min_separation_m``, true positions), which the evaluations use for
safety (the frames' separation is only sampled at the camera rate).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.agent_config import AgentConfig, with_geofence
from agent.core import AgentCore
from agent.geometry import row_norm
from protocol.config import require
from protocol.messages import AgentMode, FeatureMap, TrajectoryPlan
from sim_world.dynamics import Setpoint
from sim_world.world import Frame, SimConfig, World


@dataclass(frozen=True)
class LockstepConfig:
    """A batch run. ``agent`` applies to every agent unless ``agents`` gives one per agent."""

    world: str = "room"
    n_agents: int = 2
    seed: int = 0
    duration_s: float = 60.0
    control_rate_hz: float = 50.0
    latency_s: float = 0.0
    agent: AgentConfig = field(default_factory=AgentConfig)
    sim: SimConfig = field(default_factory=lambda: SimConfig(start_airborne=True))
    stop_when_done: bool = True

    def __post_init__(self) -> None:
        require(self.n_agents >= 1, "n_agents", "must be at least 1")
        require(self.duration_s > 0, "duration_s", "must be positive")
        require(self.control_rate_hz > 0, "control_rate_hz", "must be positive")
        require(self.latency_s >= 0, "latency_s", "must be non-negative")


@dataclass
class StepTruth:
    """Ground truth at one planning instant: per agent visible counts and pairwise covisible counts."""

    t_s: float
    visible: np.ndarray  # (n,)
    covisible: np.ndarray  # (n, n), diagonal zero
    p_true: np.ndarray  # (n, 3)
    p_est: np.ndarray  # (n, 3) the agents' own corrected estimates
    min_separation_m: float


@dataclass
class RunResult:
    config: LockstepConfig
    agents: tuple[str, ...]
    goals: np.ndarray
    steps: list[StepTruth]
    plan_records: list[list[dict[str, Any]]]
    comm_records: list[list[dict[str, Any]]]
    frames_truth: list[Any]
    world: World
    cores: list[AgentCore]
    duration_s: float
    mode_log: list[list[tuple[float, str]]] = field(default_factory=list)  # per agent: (t_s, mode) changes
    min_separation_m: float = float("inf")  # closest true approach over all control steps

    def t_mode_s(self, i: int, mode: AgentMode) -> float | None:
        """When agent ``i`` first entered ``mode`` (simulated seconds), or None."""
        return next((t for t, m in self.mode_log[i] if m == mode.value), None) if self.mode_log else None

    @property
    def final_true_positions(self) -> np.ndarray:
        return self.world._true_poses()[0][:, :3, 3]

    def summary(self) -> list[dict[str, Any]]:
        """Per agent: goal reached, final errors, mean counts, failures, separation, collision."""
        n = len(self.agents)
        vis = np.array([s.visible for s in self.steps]) if self.steps else np.zeros((0, n))
        cov = np.array([s.covisible for s in self.steps]) if self.steps else np.zeros((0, n, n))
        T_true = self.world._true_poses()[0]
        last = self.frames_truth[-1] if self.frames_truth else None
        min_sep = min((s.min_separation_m for s in self.steps), default=float("inf"))
        out = []
        for i, a in enumerate(self.agents):
            core = self.cores[i]
            vio_err = float(np.linalg.norm(last.T_W_B_est[i][:3, 3] - last.T_W_B[i][:3, 3])) if last else float("nan")
            covis = cov[:, i, :].sum(axis=1) if n > 1 else np.zeros(len(vis))
            out.append({
                "agent": a,
                "reached_goal": core.mode in (AgentMode.HOVER, AgentMode.LANDING, AgentMode.LANDED),
                "final_error_m": float(np.linalg.norm(T_true[i][:3, 3] - self.goals[i])),
                "final_vio_error_m": vio_err,
                "mean_visible": float(vis[:, i].mean()) if len(vis) else float("nan"),
                "mean_covisible": float(covis.mean()) if len(vis) else float("nan"),
                "vio_failures": int(self.world.drift.failures[i]),
                "collided": bool(self.world.collided[i]),
                "min_separation_m": min_sep,
                "correction_m": float(np.linalg.norm(core.correction.T_W_V[:3, 3]
                                                     - self.world.initial_T_W_V(i)[:3, 3])),
            })
        return out


class _Mailbox:
    """Messages in flight between agents, delivered in send order after ``latency_s``."""

    def __init__(self, latency_ns: int):
        self.latency_ns = latency_ns
        self._heap: list[tuple[int, int, Any]] = []
        self._count = 0

    def send(self, now_ns: int, msg: Any) -> None:
        heapq.heappush(self._heap, (now_ns + self.latency_ns, self._count, msg))
        self._count += 1

    def due(self, now_ns: int) -> list[Any]:
        out = []
        while self._heap and self._heap[0][0] <= now_ns:
            out.append(heapq.heappop(self._heap)[2])
        return out


def _setpoint(sp) -> Setpoint:
    return Setpoint(p_W=np.asarray(sp.p_W), v_W=None if sp.v_W is None else np.asarray(sp.v_W),
                    a_W=None if sp.a_W is None else np.asarray(sp.a_W), yaw_rad=sp.yaw_rad)


def run_lockstep(config: LockstepConfig, *, agent_configs: list[AgentConfig] | None = None,
                 starts=None, goals=None, world: World | None = None,
                 on_tick: Callable[[World, list[AgentCore], float], None] | None = None) -> RunResult:
    """Run one batch flight and return everything an evaluation needs."""
    n = config.n_agents
    world = world or World(config.world, n, config.seed, config.sim, starts=starts, goals=goals)
    goals_W = world.goals
    # Fenced to the world's bounds, as covis launch fences the agent processes.
    spec = world.env.spec
    cfgs = [with_geofence(c, spec.bounds_min_m, spec.bounds_max_m) for c in (agent_configs or [config.agent] * n)]
    cores = [AgentCore(a, goals_W[i], cfgs[i], rng=np.random.default_rng([config.seed, i, 7919]),
                       T_W_V0=world.initial_T_W_V(i)) for i, a in enumerate(world.agents)]
    mail = _Mailbox(round(config.latency_s * 1e9))
    dt_ns = round(1e9 / config.control_rate_hz)
    comm_ns = round(1e9 / cfgs[0].loops.comm_rate_hz)
    plan_ns = round(cfgs[0].loops.plan_period_s * 1e9)
    steps: list[StepTruth] = []
    plan_records: list[list[dict]] = [[] for _ in range(n)]
    comm_records: list[list[dict]] = [[] for _ in range(n)]
    frames_truth = []
    latest: Frame | None = world.capture()
    _deliver_frame(latest, cores, world.stamp_ns)
    frames_truth.append(latest.truth)
    for core in cores:
        core.takeoff_started()
        core.airborne(world.stamp_ns)
    next_comm, next_plan = 0, plan_ns // 2  # plan half a period after communicating
    end_ns = round(config.duration_s * 1e9)
    mode_log: list[list[tuple[float, str]]] = [[(world.t_s, c.mode.value)] for c in cores]
    min_sep = _min_separation(world)
    while world.t_ns < end_ns:
        for frame in world.step(dt_ns * 1e-9):
            _deliver_frame(frame, cores, frame.stamp_ns)
            frames_truth.append(frame.truth)
            latest = frame
        now = world.stamp_ns
        for msg in mail.due(now):
            for core in cores:
                if isinstance(msg, FeatureMap):
                    core.on_feature_map(msg, now)
                elif isinstance(msg, TrajectoryPlan):
                    core.on_trajectory(msg, now)
        if world.t_ns >= next_comm:
            next_comm += comm_ns
            for i, core in enumerate(cores):
                out = core.communicate(now)
                comm_records[i].append(out.record)
                if out.feature_map is not None:
                    mail.send(now, out.feature_map)
        if world.t_ns >= next_plan:
            next_plan += plan_ns
            for i, core in enumerate(cores):
                prop = core.recheck(core.propose_plan(now))  # a no-op here: mail arrives between steps
                plan_records[i].append(prop.record)
                msg = core.commit(prop)
                if msg is not None:
                    mail.send(now, msg)
            steps.append(_step_truth(world, latest, cores, now))
        for i, core in enumerate(cores):
            sp = core.setpoint(now) or core.hold_setpoint(now)
            if sp is not None:
                world.command_vio(i, _setpoint(sp), armed=True)
            if core.mode.value != mode_log[i][-1][1]:
                mode_log[i].append((world.t_s, core.mode.value))
        min_sep = min(min_sep, _min_separation(world))
        if on_tick is not None:
            on_tick(world, cores, world.t_s)
        if config.stop_when_done and all(c.mode in (AgentMode.LANDING, AgentMode.LANDED) or world.crashed[i]
                                         for i, c in enumerate(cores)):
            break
    return RunResult(config, world.agents, goals_W, steps, plan_records, comm_records, frames_truth, world, cores,
                     world.t_s, mode_log, min_sep)


def _min_separation(world: World) -> float:
    """Closest distance between any two vehicles now (true positions; inf for one vehicle)."""
    if world.n < 2:
        return float("inf")
    p = world.fleet.p
    d = row_norm(p[:, None, :] - p[None, :, :], axis=2)
    return float(d[np.triu_indices(world.n, 1)].min())


def _deliver_frame(frame: Frame, cores: list[AgentCore], now_ns: int) -> None:
    for i, core in enumerate(cores):
        core.on_vio(frame.vio[i], now_ns)
        if frame.depth:
            core.on_depth(frame.depth[i], now_ns)


def _step_truth(world: World, frame: Frame, cores: list[AgentCore], now_ns: int) -> StepTruth:
    vis = frame.truth.visible  # (n, n_landmarks) bool
    n = len(cores)
    counts = vis.sum(axis=1)
    covis = (vis[:, None, :] & vis[None, :, :]).sum(axis=2) if n > 1 else np.zeros((1, 1), dtype=int)
    np.fill_diagonal(covis, 0)
    p_est = np.array([c.estimate(now_ns)[0] for c in cores])
    return StepTruth(world.t_s, counts, covis, frame.truth.T_W_B[:, :3, 3].copy(), p_est,
                     frame.truth.min_separation_m)
