"""A real-time host for simulated PX4 vehicles: dynamics and MAVLink endpoints in one thread.

What the world server does for its vehicles, without the world: tests, benchmarks and trying a
client (MAVSDK, QGroundControl, the agent's offboard client) against simulated PX4 vehicles.
"""

from __future__ import annotations

import select
import threading
import time
from collections.abc import Callable

import numpy as np

from agent.mavlink_frames import LocalFrame
from protocol.config import require
from sim_world.dynamics import QuadrotorFleet, QuadrotorParams, QuadrotorState
from sim_world.mavlink_endpoint import EndpointConfig, LinkAddresses, SimVehicleEndpoint


class SimPx4Runner:
    """A real-time host for simulated PX4 vehicles: dynamics and endpoints in one thread.

    What a world server does for its vehicles, without the world: for tests, benchmarks and
    trying a client against simulated vehicles. Vehicle ``i`` starts resting at ``starts_W[i]``
    (x, y in W; z is put on the ground), its local NED origin there.
    """

    def __init__(self, starts_W, config: EndpointConfig | None = None, *,
                 addresses: list[LinkAddresses] | None = None, quad_params=None, rate_hz: float = 100.0,
                 clock: Callable[[], float] | None = None):
        require(rate_hz >= 20, "rate_hz", "must be at least 20 Hz")
        self._clock = clock or time.monotonic
        self.config = config or EndpointConfig()
        params = quad_params or QuadrotorParams()
        starts = [np.asarray(s, dtype=float).reshape(-1) for s in starts_W]
        states = [QuadrotorState.at_rest([s[0], s[1], params.landing_gear_height_m]) for s in starts]
        self.fleet = QuadrotorFleet(params, states)
        t0 = self._clock()
        self.endpoints = [
            SimVehicleEndpoint(i, self.config, frame=LocalFrame(tuple(self.fleet.p[i])), start_s=t0,
                               addresses=None if addresses is None else addresses[i])
            for i in range(len(states))
        ]
        self.period_s = 1.0 / rate_hz
        self.lock = threading.Lock()
        self.steps = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-px4", daemon=True)
        self._last = t0

    def __enter__(self) -> SimPx4Runner:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        for ep in self.endpoints:
            ep.close()

    def states(self) -> list[QuadrotorState]:
        with self.lock:
            return [self.fleet.state(i) for i in range(self.fleet.n)]

    def _run(self) -> None:
        fds = [fd for ep in self.endpoints for fd in ep.fileno_list()]
        next_t = self._clock()
        while not self._stop.is_set():
            now = self._clock()
            with self.lock:
                commands = [ep.step(now, self.fleet.state(i), bool(self.fleet.on_ground[i]))
                            for i, ep in enumerate(self.endpoints)]
                dt = min(max(now - self._last, 0.0), 0.05)
                self._last = now
                self.fleet.step(dt, [c.setpoint for c in commands], [c.armed for c in commands])
                self.steps += 1
            next_t = max(next_t + self.period_s, now)
            # Wait for the next tick, answering requests as they arrive rather than a tick late.
            while not self._stop.is_set():
                remaining = next_t - self._clock()
                if remaining <= 0:
                    break
                ready, _, _ = select.select(fds, [], [], remaining)
                if ready:
                    with self.lock:
                        t = self._clock()
                        for ep in self.endpoints:
                            ep.poll(t)
