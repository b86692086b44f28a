"""Warm-up: run the planner and the alignment once on synthetic inputs before flying.

The compiled kernels (numba) are built or loaded from their on-disk cache on first use, which
takes from a fraction of a second to seconds. An agent pays that before take-off, not in its
first planning step (which would overrun its budget). The synthetic scene is a textured wall
ahead of the vehicle; a private generator is used, so the agent's own random stream is untouched.
"""

from __future__ import annotations

import time

import numpy as np

from agent.agent_config import AgentConfig
from agent.alignment import align
from agent.alignment_types import AgentMapInput
from agent.collision import DepthView
from agent.descriptors import random_descriptors
from agent.geometry import make_transform
from agent.planner import PlannerInputs, plan


def warm_up(config: AgentConfig) -> float:
    """Run one planning step, one two-agent alignment and a codec round trip, and compile every
    alignment and wire-check kernel; returns the seconds it took."""
    from agent import alignment, collision_kernel, obstacle_memory_kernel, point_grid
    from protocol import array_checks

    t0 = time.perf_counter()
    alignment.warm_up()
    array_checks.warm_up()
    obstacle_memory_kernel.warm_up()
    point_grid.warm_up()
    collision_kernel.warm_up()
    rng = np.random.default_rng(12345)
    n = 400
    wall = np.column_stack([np.full(n, 5.0), rng.uniform(-3, 3, n), rng.uniform(0.2, 3.0, n)])
    cam = config.planner.camera.scaled(64, 48)
    T_W_B = make_transform(np.eye(3), [0.0, 0.0, 1.5])
    # Twice: with writable arrays, and read-only ones as decoded messages deliver them (zero-copy
    # views), which numba compiles as another type.
    for writable in (True, False):
        image, points = np.full((48, 64), 10.0, np.float32), wall.copy()
        image.flags.writeable = points.flags.writeable = writable
        depth = DepthView(image, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, T_W_B @ config.planner.camera.T_B_C)
        inputs = PlannerInputs(p0_W=[0, 0, 1.5], v0_W=[0, 0, 0], a0_W=[0, 0, 0], yaw0_rad=0.0, T_W_B=T_W_B,
                               goal_W=[4.0, 1.0, 1.5], points_W=points, depth=depth)
        plan(inputs, config.planner, rng)
    desc = random_descriptors(n, rng)
    p_B = wall - [0.0, 0.0, 1.5]
    cov = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
    maps = [AgentMapInput(a, make_transform(np.eye(3), [dx, 0.0, 1.5]), np.eye(6) * 1e-2, desc, p_B - [dx, 0, 0], cov)
            for a, dx in (("warm-a", 0.0), ("warm-b", 0.05))]
    align(maps, config.alignment)
    return time.perf_counter() - t0


def main() -> int:
    """``python -m agent.warmup``: compile every kernel once, into numba's on-disk cache.

    ``covis launch`` runs it before it starts the agents. On a fresh clone the cache is empty,
    and N agents that each compile the same kernels at once (about 19 s of CPU each) kept 8
    agents on 2 cores in their warm-up for over 90 s; one compile, then N loads from the cache
    (about 0.3 s each), does not."""
    print(f"covis warm-up: {warm_up(AgentConfig()):.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
