"""Warm-up: run the planner and the alignment once on synthetic inputs before flying.

The compiled kernels (numba) are built or loaded from their on-disk cache on first use, which
takes from a fraction of a second to seconds. An agent pays that before take-off, not in its
first planning step (which would overrun its budget). The synthetic scene is a textured wall
ahead of the vehicle; a private generator is used, so the agent's own random stream is untouched.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from agent.agent_config import AgentConfig
    from agent.alignment_types import AlignmentConfig
    from agent.planner_config import PlannerConfig

# The compiling modules are imported inside the parts, not here: importing the protocol's
# messages compiles the wire kernels (about 9 s cold), which the parent of the parallel warm-up
# must leave to one of its children.


def warm_up(config: AgentConfig) -> float:
    """Run one planning step, one two-agent alignment and a codec round trip, and compile every
    alignment and wire-check kernel; returns the seconds it took."""
    return warm_up_planner(config.planner) + warm_up_alignment(config.alignment)


def warm_up_planner(config: PlannerConfig | None = None) -> float:
    """The planner's and the wire checks' kernels (one planning step): about half of a cold
    compile. ``None``: the default planner configuration."""
    from agent import collision_kernel, obstacle_memory_kernel, point_grid
    from agent.collision import DepthView
    from agent.geometry import make_transform
    from agent.planner import PlannerInputs, plan
    from agent.planner_config import PlannerConfig
    from protocol import array_checks

    config = PlannerConfig() if config is None else config

    t0 = time.perf_counter()
    array_checks.warm_up()
    obstacle_memory_kernel.warm_up()
    point_grid.warm_up()
    collision_kernel.warm_up()
    rng = np.random.default_rng(12345)
    wall = _wall(rng)
    cam = config.camera.scaled(64, 48)
    T_W_B = make_transform(np.eye(3), [0.0, 0.0, 1.5])
    # Twice: with writable arrays, and read-only ones as decoded messages deliver them (zero-copy
    # views), which numba compiles as another type.
    for writable in (True, False):
        image, points = np.full((48, 64), 10.0, np.float32), wall.copy()
        image.flags.writeable = points.flags.writeable = writable
        depth = DepthView(image, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, T_W_B @ config.camera.T_B_C)
        inputs = PlannerInputs(p0_W=[0, 0, 1.5], v0_W=[0, 0, 0], a0_W=[0, 0, 0], yaw0_rad=0.0, T_W_B=T_W_B,
                               goal_W=[4.0, 1.0, 1.5], points_W=points, depth=depth)
        plan(inputs, config, rng)
    return time.perf_counter() - t0


def warm_up_alignment(config: AlignmentConfig | None = None) -> float:
    """The alignment's kernels (one two-agent alignment): the other half of a cold compile.
    ``None``: the default alignment configuration."""
    from agent import alignment
    from agent.alignment import align
    from agent.alignment_types import AgentMapInput, AlignmentConfig
    from agent.descriptors import random_descriptors
    from agent.geometry import make_transform

    config = AlignmentConfig() if config is None else config

    t0 = time.perf_counter()
    alignment.warm_up()
    rng = np.random.default_rng(12346)
    wall = _wall(rng)
    desc = random_descriptors(len(wall), rng)
    p_B = wall - [0.0, 0.0, 1.5]
    cov = np.tile(np.eye(3) * 1e-4, (len(wall), 1, 1))
    maps = [AgentMapInput(a, make_transform(np.eye(3), [dx, 0.0, 1.5]), np.eye(6) * 1e-2, desc, p_B - [dx, 0, 0], cov)
            for a, dx in (("warm-a", 0.0), ("warm-b", 0.05))]
    align(maps, config)
    return time.perf_counter() - t0


def _wall(rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """A textured wall 5 m ahead of a vehicle at 1.5 m: ``(n, 3)`` points in W."""
    return np.column_stack([np.full(n, 5.0), rng.uniform(-3, 3, n), rng.uniform(0.2, 3.0, n)])


def warm_up_in_parallel(parts: Sequence[Callable[[], object]], jobs: int) -> None:
    """Run each warm-up part in its own fresh process, ``jobs`` at a time, and wait for all.

    numba compiles a kernel in the process that first calls it and writes it to its on-disk
    cache; the alignment's kernels and the planner's share none, so two processes compile them
    in about half the time of one (a cold compile is about 45 s on one core). Parts are module-level
    callables (spawned processes import them); a part that fails raises here."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=multiprocessing.get_context("spawn")) as pool:
        for future in [pool.submit(part) for part in parts]:
            future.result()


def agent_parts() -> list[Callable[[], object]]:
    """The agent's warm-up with its default configuration as independent parts, the longest first
    (for :func:`warm_up_in_parallel`)."""
    return [warm_up_alignment, warm_up_planner]


def main() -> int:
    """``python -m agent.warmup``: compile every kernel once, into numba's on-disk cache.

    ``covis launch`` runs it before it starts the agents. On a fresh clone the cache is empty,
    and N agents that each compile the same kernels at once (about 19 s of CPU each) kept 8
    agents on 2 cores in their warm-up for over 90 s; one compile, then N loads from the cache
    (about 0.3 s each), does not. With two or more cores the two halves compile side by side."""
    t0 = time.perf_counter()
    warm_up_in_parallel(agent_parts(), jobs=min(2, os.cpu_count() or 1))
    print(f"covis warm-up: {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
