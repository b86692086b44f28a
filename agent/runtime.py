"""The agent process: :class:`agent.core.AgentCore` wired to Zenoh, MAVLink, clocks and records.

Threads:

* Zenoh's and the transport's threads decode samples and put them into a
  :class:`protocol.inbox.LatestInbox` (latest value per kind and sender). They never wait on
  this process's loops.
* The offboard client's I/O thread streams setpoints at 50 Hz. It samples the core's current
  trajectory through a provider callback at each send; the core swaps its plan as one object,
  so the provider always sees a consistent plan.
* The main thread runs the agent's loops, each on its own clock: communication (10 Hz),
  planning (every 0.1 s), status (1 Hz), and before each of them ingest (the newest of each
  kind from the inbox) and the vehicle phases (take off when VIO and depth arrive, land at the
  goal, end when landed; at least at 20 Hz). A planning
  step that overruns its budget is logged and, as a rule, discarded: the previous trajectory
  continues. A late brake, a late new plan that replaces a trajectory the step found unsafe, and
  the stationary proposals (a turn in place at rest, the hold at the goal) are adopted all the
  same (:meth:`agent.core.AgentCore.commit_late`). So that steps stay within
  the budget on a slow or shared computer, the candidate count follows the steps' durations
  (:mod:`agent.candidate_governor`; recorded per step as ``n_candidates``).

Times are wall-clock nanoseconds (``time.time_ns``), the clock the VIO stamps and every
trajectory use; agents on several machines need synchronised clocks (PTP/NTP), as the paper
assumes. Records go to ``<run_dir>/<agent>.jsonl`` (see :mod:`agent.run_record`); a restarted
agent appends to the same file.

Faults and recovery (the vehicle's owner is whoever PX4 obeys: OFFBOARD means us):

* **The vehicle stops following us** (MAVLink link lost, a fail-safe or a pilot switched mode,
  the client re-requesting OFFBOARD): the core is suspended, so it brakes to a hold and plans
  nothing; the client keeps streaming. When the vehicle is ours again the core holds until the
  vehicle is back at the hold, then plans (:meth:`agent.core.AgentCore.resume`).
* **Starting (or restarting) with the vehicle airborne under another mode** (the previous
  agent process died, the vehicle's offboard-loss fail-safe took it): by default the agent
  does not take a vehicle out of a fail-safe or from a pilot in the air; it waits, reporting
  why, until the vehicle has landed and disarmed, then takes off and flies its mission from
  there. The offboard client's ``reclaim = "always"`` makes it take the vehicle over in the air
  instead (stream, OFFBOARD, track from where it is): for simulation, or a field team that
  wants it and has a pilot ready.
* **The vehicle comes down before the mission ended**: if the landing followed a MAVLink link
  loss the client saw (the fail-safe was this agent's doing: ``reclaim = "after_link_loss"``,
  the default) or ``reclaim = "always"``, the agent takes off again from where it landed and
  carries on, at most ``behaviour.max_relaunches`` times. Otherwise a pilot or another
  fail-safe landed it: the run ends with exit code 4 and the agent does not fly again.
* **Stale inputs** (VIO or depth not arriving: the world server, a router or the VIO stopped):
  the core brakes and holds; planning resumes when they come back. Neighbours that leave or
  time out are forgotten, in the core and in the inbox.
"""

from __future__ import annotations

import collections
import logging
import queue
import random
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.agent_config import AgentConfig
from agent.candidate_governor import CandidateGovernor
from agent.core import AgentCore
from agent.heap import settle_heap
from agent.jit import HAVE_NUMBA
from agent.offboard_client import OffboardClient
from agent.offboard_types import OffboardClientConfig
from agent.run_record import RunRecord
from agent.runtime_vehicle import VehicleSupervision
from agent.warmup import warm_up
from protocol.config import config_to_dict
from protocol.inbox import LatestInbox
from protocol.messages import HealthFlags, MessageKind
from protocol.transport import Transport
from protocol.zenoh_config import TransportConfig

log = logging.getLogger("covis.agent")


@dataclass(frozen=True)
class AgentOptions:
    """Everything one agent process needs besides its :class:`AgentConfig`."""

    agent: str
    swarm: str
    goal_W: tuple[float, float, float]
    mavlink: OffboardClientConfig
    transport: TransportConfig = field(default_factory=TransportConfig)
    config: AgentConfig = field(default_factory=AgentConfig)
    run_dir: Path = Path("runs/agent")
    seed: int = 0
    T_W_V0: np.ndarray | None = None  # where the VIO frame starts in W (default: W itself)
    T_W_L: np.ndarray | None = None  # the autopilot's fixed local frame (VehicleFrame.FIXED)
    max_duration_s: float | None = None
    land_timeout_s: float = 30.0
    waypoints_W: tuple[tuple[float, float, float], ...] = ()  # further goals after goal_W, in order
    patrol: bool = False  # repeat goal_W and the waypoints until max_duration_s
    # Evaluation only (``covis eval latency``): drop this fraction of the neighbours' maps and
    # trajectories on receipt, whole messages above the transport, as a lossy radio link would.
    rx_loss: float = 0.0


class AgentRuntime(VehicleSupervision):
    """One UAV as one OS process (see the module docstring)."""

    def __init__(self, options: AgentOptions):
        self.o = options
        cfg = options.config
        goals = np.array([options.goal_W, *options.waypoints_W], dtype=float)
        self.core = AgentCore(options.agent, goals, cfg, rng=np.random.default_rng(options.seed),
                              T_W_V0=options.T_W_V0, T_W_L=options.T_W_L, cycle_goals=options.patrol)
        # Newest by the senders' stamps, not last to arrive: replayed traffic cannot displace a
        # neighbour's genuine messages before the loops read them (protocol.inbox).
        self.inbox = LatestInbox(clock=time.time_ns, keep_newest=True,
                                 max_future_ns=int(cfg.behaviour.max_clock_skew_s * 1e9))
        self._presence: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()
        self.stop = threading.Event()
        self._land_requested = False
        self._landing_since: float | None = None
        self.record: RunRecord | None = None
        # A planning slot is missed when it passes unserved (the loop was busy for a whole
        # period) or its step overran the budget (the result was discarded).
        self.plan_deadline_misses = 0
        self.governor = CandidateGovernor(cfg.planner.sampling.n_traj, cfg.governor)
        self._next_align = 0.0  # perf_counter time of the next alignment
        # recovery (see the module docstring)
        self.relaunches = 0
        self._link_losses_at_launch = 0  # the client's link-loss count when the vehicle last took off
        self._waiting_since: float | None = None  # waiting for a vehicle in someone else's hands
        self._armed_on_ground_since: float | None = None  # ... that is armed on the ground
        self.loss_counters: collections.Counter[str] = collections.Counter()

    def _lossy(self, kind: MessageKind):
        """An inbox callback that drops ``rx_loss`` of the messages (own generator per kind:
        each subscription calls back from its own thread)."""
        rng = random.Random(f"{self.o.seed}/{kind.value}")
        counter = f"rx_loss_dropped.{kind.value}"

        def put(msg) -> None:
            if rng.random() < self.o.rx_loss:
                self.loss_counters[counter] += 1
                return
            self.inbox.put(msg)

        return put

    # --- the provider runs in the offboard client's thread --------------------------------

    def _provider(self, _client_now_s: float):
        now = time.time_ns()
        return self.core.setpoint(now) or self.core.hold_setpoint(now)

    # --- main loop ---------------------------------------------------------------------------

    def run(self) -> int:
        o, cfg = self.o, self.o.config
        # Let the 50 Hz stream thread in promptly while the planner holds the GIL.
        sys.setswitchinterval(0.001)
        self.record = rec = RunRecord(Path(o.run_dir) / f"{o.agent}.jsonl")
        rec.write("start", agent=o.agent, swarm=o.swarm, goal_W=list(o.goal_W), seed=o.seed,
                  T_W_V0=o.T_W_V0, mavlink_url=o.mavlink.url, config=config_to_dict(cfg), t_ns=time.time_ns())
        code = 1
        warm_s = warm_up(cfg)  # compile kernels before flying, not in step one
        if not HAVE_NUMBA:
            # Every kernel then runs its numpy twin: the same answers, 20 times slower (a lockstep
            # room flight took 158 s of CPU instead of 7.3 s). Seen when a local file shadowed a
            # standard module that numba imports.
            log.warning("%s: numba is not importable: the planner runs its slow numpy path", o.agent)
        # Then keep the start-up heap out of every later collection (a full one stops all threads).
        rec.write("warm_up", duration_s=warm_s, compiled_kernels=HAVE_NUMBA, **settle_heap().as_record())
        with Transport(o.swarm, o.transport, clock=time.time_ns) as transport:
            for kind in (MessageKind.VIO, MessageKind.DEPTH):
                transport.subscribe(kind, self.inbox.put, agent=o.agent)
            for kind in (MessageKind.FEATURES, MessageKind.TRAJECTORY):
                transport.subscribe(kind, self._lossy(kind) if o.rx_loss > 0 else self.inbox.put)
            token = transport.declare_alive(o.agent)
            watch = transport.watch_presence(lambda a: self._presence.put((a, True)),
                                             lambda a: self._presence.put((a, False)))
            client = OffboardClient(o.mavlink, provider=self._provider,
                                    on_event=lambda e: rec.write("vehicle_event", event=e.kind.value, text=e.text,
                                                                 t_ns=time.time_ns()))
            client.start()
            try:
                code = self._loop(transport, client)
            finally:
                client.close()
                watch.close()
                token.undeclare()
                rec.write("end", t_ns=time.time_ns(), code=code, mode=self.core.mode.value,
                          counters=self._counters(transport, client))
                rec.close()
        return code

    def _loop(self, transport: Transport, client: OffboardClient) -> int:
        o, loops = self.o, self.o.config.loops
        t_start = time.monotonic()
        comm_period, plan_period = 1.0 / loops.comm_rate_hz, loops.plan_period_s
        status_period = 1.0 / loops.status_rate_hz
        next_comm = next_plan = next_status = time.monotonic()
        next_plan += plan_period / 2  # plan between communication steps
        while True:
            now_mono = time.monotonic()
            if o.max_duration_s is not None and now_mono - t_start > o.max_duration_s:
                if not self._request_land(client, "max_duration"):
                    return 0  # never flew: nothing to land

            if self.stop.is_set():
                if not self._request_land(client, "stop") or self._landing_timed_out(now_mono):
                    return 0
            self._ingest()
            done = self._vehicle_phases(client)
            if done is not None:
                return done
            if now_mono >= next_comm:
                next_comm = _advance(next_comm, comm_period, now_mono)
                self._communicate(transport)
            if now_mono >= next_plan:
                late_s = now_mono - next_plan
                missed = int(late_s // plan_period)  # whole planning slots that passed unserved
                self.plan_deadline_misses += missed
                next_plan = _advance(next_plan, plan_period, now_mono)
                self._plan(transport, late_s, missed)
            if now_mono >= next_status:
                next_status = _advance(next_status, status_period, now_mono)
                self._status(transport, client)
            wait = min(next_comm, next_plan, next_status) - time.monotonic()
            if wait > 0:
                # Sleep to the next deadline (at most 50 ms: vehicle phases are checked at 20 Hz or
                # more). Arrivals wait in the inbox until then: every loop reads the newest of each
                # kind before using it, and waking for each of a swarm's ~20 messages per agent and
                # second would only cost CPU.
                time.sleep(min(wait, 0.05))

    def _ingest(self) -> None:
        core = self.core
        now = time.time_ns()
        for agent, alive in _drain(self._presence):
            core.on_presence(agent, alive, now)
            if not alive:  # forget it everywhere: a message still in the inbox must not revive it
                self.inbox.discard(agent)
            self.record.write("presence", agent=agent, alive=alive, t_ns=now)
        for entry in self.inbox.take_new(MessageKind.VIO).values():
            core.on_vio(entry.message, entry.received_ns)
        for entry in self.inbox.take_new(MessageKind.DEPTH).values():
            core.on_depth(entry.message, entry.received_ns)
        for agent, entry in self.inbox.take_new(MessageKind.FEATURES).items():
            if agent != self.o.agent:
                core.on_feature_map(entry.message, entry.received_ns)
        for agent, entry in self.inbox.take_new(MessageKind.TRAJECTORY).items():
            if agent != self.o.agent:
                core.on_trajectory(entry.message, entry.received_ns)

    def _communicate(self, transport: Transport) -> None:
        t0, cpu0 = time.perf_counter(), time.thread_time()
        align = t0 >= self._next_align
        now = time.time_ns()
        # Age of the neighbours' maps at the time they are used (latency and loss make them older).
        ages = [(now - m.stamp_ns) * 1e-9 for m in self.core.neighbours.live_maps(now)]
        out = self.core.communicate(now, run_alignment=align)
        if out.feature_map is not None:
            transport.publish(out.feature_map)
        elapsed = time.perf_counter() - t0
        if align and out.alignment is not None:
            # Pace the alignment by its cost: at most align_cpu_share of this agent's time, so a
            # large swarm (many maps to match) cannot starve the planning loop.
            share = self.o.config.loops.align_cpu_share
            self._next_align = t0 + max(1.0 / self.o.config.loops.comm_rate_hz, elapsed / share) - 1e-3
        self.record.write("comm", duration_ms=elapsed * 1e3, cpu_ms=(time.thread_time() - cpu0) * 1e3, map_age_s=ages,
                          **out.record)

    def _plan(self, transport: Transport, late_s: float = 0.0, missed: int = 0) -> None:
        core = self.core
        # Wall time decides the deadline; the thread's CPU time tells how much of it was this
        # step's own work and how much waiting for a core (a shared or overloaded computer).
        t0, cpu0 = time.perf_counter(), time.thread_time()
        now = time.time_ns()
        ages = [(now - p.t_start_ns) * 1e-9 for p in core.neighbours.live_plans(now, count=False)]  # of the plans used
        proposal = core.propose_plan(now, self.governor.count)
        # Check-recheck: the neighbour plans that came in while the step ran, against its choice.
        self._ingest()
        proposal = core.recheck(proposal)
        elapsed, cpu_s = time.perf_counter() - t0, time.thread_time() - cpu0
        budget = self.o.config.loops.plan_budget_s
        overrun = elapsed > budget
        if "n_candidates" in proposal.record:  # a step that planned: its time tells the next count
            self.governor.update(elapsed, budget)
        msg = core.commit_late(proposal, time.time_ns()) if overrun else core.commit(proposal)
        if msg is not None and proposal.decision.value != "skip":
            transport.publish(msg)
        elif (climb := core.takeoff_plan(time.time_ns())) is not None:  # neighbours keep clear of the climb
            transport.publish(climb)
            proposal.record["takeoff_plan"] = True
        if overrun:
            what = "adopted anyway (" + proposal.decision.value + ")" if proposal.record.get("late_commit") \
                else "the previous trajectory continues"
            log.warning("%s: planning step took %.1f ms (budget %.0f ms); %s",
                        self.o.agent, elapsed * 1e3, self.o.config.loops.plan_budget_s * 1e3, what)
        self.plan_deadline_misses += int(overrun)
        self.record.write("plan", duration_ms=elapsed * 1e3, cpu_ms=cpu_s * 1e3, overrun=overrun, late_ms=late_s * 1e3,
                          missed_slots=missed, plan_age_s=ages, **proposal.record)

    def _counters(self, transport: Transport, client: OffboardClient) -> dict[str, int]:
        out = {k: int(v) for k, v in self.core.counters.items()}
        out.update({f"neighbours_{k}": int(v) for k, v in self.core.neighbours.counters.items()})
        out.update({f"transport_{k}": v for k, v in transport.counters().items()})
        out.update({f"inbox_{k}": v for k, v in self.inbox.counts().items()})
        out.update({f"mavlink_{k}": v for k, v in client.counters.as_dict().items()})
        out["relaunches"] = self.relaunches
        out["plan_deadline_misses"] = self.plan_deadline_misses
        out.update(self.loss_counters)
        return out

    def _forget_silent_senders(self) -> None:
        """Drop inbox slots of senders that are neither neighbours nor heard from lately. Each slot
        holds a whole message (a map is up to ~200 kB); ids that come and go (restarts, rogues)
        must not pile them up."""
        known = set(self.core.neighbours.ids()) | {self.o.agent}
        cutoff = time.time_ns() - int(self.o.config.behaviour.neighbour_timeout_s * 1e9)
        for kind in (MessageKind.FEATURES, MessageKind.TRAJECTORY):
            for agent, entry in self.inbox.snapshot(kind).items():
                if agent not in known and entry.received_ns < cutoff:
                    self.inbox.discard(agent)

    def _status(self, transport: Transport, client: OffboardClient) -> None:
        self._forget_silent_senders()
        tel = client.telemetry()
        health = HealthFlags.NONE
        if tel.link_ok:
            health |= HealthFlags.VEHICLE_LINK
        if tel.armed:
            health |= HealthFlags.ARMED
        if tel.mode == "OFFBOARD":
            health |= HealthFlags.OFFBOARD
        status = self.core.status(time.time_ns(), self._counters(transport, client), health)
        transport.publish(status)
        self.record.write("status", t_ns=status.stamp_ns, mode=status.mode.value, health=status.health,
                          p_W=status.p_W, vehicle_phase=client.phase.value, cpu_s=time.process_time(),
                          counters=status.counters)


def _advance(deadline: float, period: float, now: float) -> float:
    """The next deadline of a periodic loop; after a stall, skip the missed ones."""
    deadline += period
    return deadline if deadline > now else now + period


def _drain(q: queue.SimpleQueue) -> list[Any]:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out
