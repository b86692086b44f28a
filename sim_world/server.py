"""The real-time world server: the lockstep World on the wall clock, publishing over Zenoh.

:class:`WorldServer` runs a control loop at ``control_rate_hz`` (default 50 Hz, the rate at
which offboard setpoints arrive). Each tick it

1. runs the hooks (e.g. polling a MAVLink ground-station reader),
2. asks each vehicle's :class:`SetpointSource` for its command (a simulated PX4 endpoint, the
   built-in :class:`HoverSource`, or :class:`DirectSource` for in-process control) and each
   :class:`PoseSource` for an externally measured true pose (PX4 SITL),
3. advances the world to the current wall-clock time (so simulated time never drifts from real
   time; after a stall it catches up by at most ``max_catchup_s`` per tick, and the frames in
   between are still produced and stamped with their own times),
4. publishes every camera frame the world produced: each agent's ``VioEstimate`` and
   ``DepthImage`` on ``covis/<swarm>/agent/<id>/{vio,depth}`` and the ground truth on
   ``covis/<swarm>/sim/truth``, stamped ``epoch + t`` with the epoch taken from the wall clock
   (``time.time_ns``) at start, so that agents on the same machine share the time base,
5. sleeps until the next tick's deadline (deadlines are absolute: no accumulated drift).

Before the first tick it compiles (or loads from numba's cache) the world's kernels, so that
the first frames do not pay for that.

:class:`ServerStats` reports the achieved frame rate, the tick work time (p50/p99), how late
ticks started and how many frames were published late (more than one frame period after their
stamp); ``falling_behind`` is true when the loop could not keep real time (under 98 % of the
frame rate, or over 5 % of the frames late). Per-tick timings are kept for the last
``STATS_WINDOW`` ticks (10 minutes at 50 Hz) in preallocated rings, so a server that runs for
days keeps a flat memory footprint.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agent.heap import settle_heap
from protocol.config import require
from sim_world import dynamics_kernel
from sim_world.dynamics import QuadrotorState, Setpoint
from sim_world.world import World, hover_setpoint

STATS_WINDOW = 30_000  # per-tick timings kept (the newest)


class Ring:
    """The newest ``capacity`` floats, preallocated (so its memory never grows); ``np.asarray(ring)``
    gives them oldest first, ``ring[-1]`` the newest."""

    def __init__(self, capacity: int = STATS_WINDOW):
        self._buf = np.full(int(capacity), np.nan)  # written now: its pages count from the start
        self._n = 0

    def append(self, value: float) -> None:
        self._buf[self._n % len(self._buf)] = value
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, len(self._buf))

    def __getitem__(self, k: int) -> float:
        n = len(self)
        if not -n <= k < n:
            raise IndexError(k)
        return float(self._buf[(self._n - n + k % n) % len(self._buf)])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        n, cap = len(self), len(self._buf)
        start = (self._n - n) % cap
        out = np.concatenate([self._buf[start:start + n], self._buf[:max(0, start + n - cap)]])
        return out if dtype is None else out.astype(dtype)


@dataclass(frozen=True)
class Command:
    """One vehicle's command for the next control step (same fields as the PX4 endpoint's)."""

    setpoint: Setpoint | None
    armed: bool


class SetpointSource(Protocol):
    """Commands one vehicle. Called once per control tick with the vehicle's true state."""

    def step(self, now_s: float, state: QuadrotorState, on_ground: bool) -> Command: ...


class PoseSource(Protocol):
    """Supplies one vehicle's true pose from outside (e.g. PX4 SITL over MAVLink)."""

    def true_state(self, now_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """``(T_W_B (4, 4), v_W (3,))`` now, or None while nothing is known."""
        ...


class Publisher(Protocol):
    def publish(self, msg) -> object: ...


class IdleSource:
    """Motors off: the vehicle stays on the ground."""

    def step(self, now_s: float, state: QuadrotorState, on_ground: bool) -> Command:
        return Command(None, False)


class HoverSource:
    """Arms after ``delay_s`` and holds a pose (by default its start, i.e. a takeoff to it)."""

    def __init__(self, start_xyzyaw, delay_s: float = 0.0):
        self._setpoint = hover_setpoint(np.asarray(start_xyzyaw, dtype=float))
        self._delay_s = delay_s

    def step(self, now_s: float, state: QuadrotorState, on_ground: bool) -> Command:
        if now_s < self._delay_s:
            return Command(None, False)
        return Command(self._setpoint, True)


class DirectSource:
    """The direct Python API: any thread calls :meth:`set`; the loop picks up the latest command."""

    def __init__(self, setpoint: Setpoint | None = None, armed: bool = False):
        self._lock = threading.Lock()
        self._cmd = Command(setpoint, armed)

    def set(self, setpoint: Setpoint | None, armed: bool) -> None:
        with self._lock:
            self._cmd = Command(setpoint, bool(armed))

    def step(self, now_s: float, state: QuadrotorState, on_ground: bool) -> Command:
        with self._lock:
            return self._cmd


@dataclass
class ServerStats:
    """What a run achieved. Rates in Hz, times in ms."""

    duration_s: float = 0.0
    ticks: int = 0
    frames: int = 0
    messages: int = 0
    publish_failures: int = 0
    late_frames: int = 0
    target_frame_rate_hz: float = 0.0
    tick_work_s: Ring = field(default_factory=Ring)
    frame_tick_work_s: Ring = field(default_factory=Ring)  # the ticks that produced a frame
    tick_lateness_s: Ring = field(default_factory=Ring)
    max_lag_s: float = 0.0
    first_publish_s: float | None = None
    last_publish_s: float | None = None

    @property
    def frame_rate_hz(self) -> float:
        """Frames per second between the first and the last frame published."""
        if self.frames < 2 or self.last_publish_s is None or self.last_publish_s <= self.first_publish_s:
            return 0.0
        return (self.frames - 1) / (self.last_publish_s - self.first_publish_s)

    def percentile_ms(self, values, q: float) -> float:
        return float(np.percentile(np.asarray(values) * 1e3, q)) if len(values) else float("nan")

    @property
    def falling_behind(self) -> bool:
        """Sustained failure to keep real time: under 98 % of the target frame rate, or over 5 % of
        the frames published more than one frame period after their stamp. (A single late frame,
        e.g. when the machine is busy for a moment, is counted but is not falling behind.)"""
        return bool(self.frame_rate_hz < 0.98 * self.target_frame_rate_hz or
                    self.late_frames > 0.05 * max(self.frames, 1))

    def summary(self) -> str:
        return (f"achieved {self.frame_rate_hz:.2f} Hz camera rate (target {self.target_frame_rate_hz:.1f}) "
                f"over {self.duration_s:.1f} s: {self.frames} frames, {self.messages} messages, "
                f"{self.late_frames} late, {self.publish_failures} not sent; "
                f"step time p50 {self.percentile_ms(self.tick_work_s, 50):.2f} ms, "
                f"p99 {self.percentile_ms(self.tick_work_s, 99):.2f} ms (ticks with a frame: "
                f"p50 {self.percentile_ms(self.frame_tick_work_s, 50):.2f} ms, "
                f"p99 {self.percentile_ms(self.frame_tick_work_s, 99):.2f} ms); "
                f"tick start lateness p99 {self.percentile_ms(self.tick_lateness_s, 99):.2f} ms; "
                f"max lag {self.max_lag_s * 1e3:.1f} ms" + ("; FELL BEHIND" if self.falling_behind else ""))


class WorldServer:
    """Runs a :class:`~sim_world.world.World` in real time (see the module docstring)."""

    def __init__(self, world: World, publisher: Publisher | None, sources: Sequence[SetpointSource], *,
                 control_rate_hz: float = 50.0, pose_sources: dict[int, PoseSource] | None = None,
                 hooks: Sequence[Callable[[float], None]] = (), max_catchup_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 on_frame: Callable[[object], None] | None = None, vio_coupled: bool = False):
        require(len(sources) == world.n, "sources", f"one setpoint source per vehicle ({world.n})")
        require(control_rate_hz > 0, "control_rate_hz", "must be positive")
        self.world = world
        self.publisher = publisher
        self.sources = list(sources)
        self.pose_sources = dict(pose_sources or {})
        self.hooks = list(hooks)
        self.period_s = 1.0 / control_rate_hz
        self.max_catchup_s = max_catchup_s
        self._clock = clock
        self._sleep = sleep
        self._on_frame = on_frame
        # True: sources are autopilots fusing the VIO (World.command_vio): they get the VIO
        # estimate in V as their state and command in V, so drift moves the true vehicle.
        self.vio_coupled = vio_coupled
        self.stats = ServerStats(target_frame_rate_hz=1.0 / world.frame_period_s)

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> ServerStats:
        """Run until ``duration_s`` of simulated (= wall) time or until ``stop`` is set."""
        stop = stop or threading.Event()
        w, st = self.world, self.stats
        dynamics_kernel.warm_up()  # compile or load the kernels now, not in the first ticks
        settle_heap()  # and keep the start-up heap out of later collections (agent.heap)
        t0 = self._clock()
        w.epoch_ns = time.time_ns() - w.t_ns
        sim_start = w.t_s
        k = 0
        while not stop.is_set():
            deadline = t0 + k * self.period_s
            now = self._clock()
            if now < deadline:
                self._sleep(deadline - now)
                now = self._clock()
            st.tick_lateness_s.append(max(0.0, now - deadline))
            elapsed = now - t0
            if duration_s is not None and elapsed >= duration_s:
                break
            started = now
            sim_now = w.t_s
            for hook in self.hooks:
                hook(sim_now)
            for i, src in enumerate(self.sources):
                if self.vio_coupled:  # the autopilot sees, and commands in, its VIO frame
                    cmd = src.step(sim_now, w.estimated_state(i), w.on_ground(i))
                    w.command_vio(i, cmd.setpoint, cmd.armed)
                else:
                    cmd = src.step(sim_now, w.vehicle_state(i), w.on_ground(i))
                    w.command(i, cmd.setpoint, cmd.armed)
            for i, ps in self.pose_sources.items():
                got = ps.true_state(sim_now)
                if got is not None:
                    w.set_true_state(i, *got)
            # Advance to the wall clock, catching up by at most max_catchup_s after a stall.
            target = sim_start + elapsed
            lag = target - w.t_s
            st.max_lag_s = max(st.max_lag_s, lag - self.period_s)
            frames = w.step(min(max(lag, 0.0), self.max_catchup_s))
            for f in frames:
                self._publish(f)
            st.tick_work_s.append(self._clock() - started)
            if frames:
                st.frame_tick_work_s.append(st.tick_work_s[-1])
            st.ticks += 1
            k += 1
            # After a long stall, restart the schedule instead of bursting through missed ticks.
            if self._clock() - (t0 + k * self.period_s) > self.max_catchup_s:
                behind = self._clock() - t0
                k = int(behind / self.period_s) + 1
        st.duration_s = self._clock() - t0
        return st

    def _publish(self, frame) -> None:
        st = self.stats
        st.frames += 1
        now = self._clock()
        if st.first_publish_s is None:
            st.first_publish_s = now
        st.last_publish_s = now
        if self._on_frame is not None:
            self._on_frame(frame)
        if self.publisher is not None:
            for msg in (*frame.vio, *frame.depth, self.world.ground_truth(frame)):
                outcome = self.publisher.publish(msg)
                st.messages += 1
                if getattr(outcome, "value", "sent") != "sent":
                    st.publish_failures += 1
        if time.time_ns() - frame.stamp_ns > self.world.frame_period_s * 1e9:
            st.late_frames += 1
