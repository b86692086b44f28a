"""CPU cost of the planner's collision checks (:mod:`agent.collision`) on recorded real calls.

The calls are recorded from two sources: the planning steps of a short batch flight (hallway,
one agent, perception-aware) and planning steps in the room with seven hovering neighbours
(:mod:`launch_scripts.planner_scenes`). Each recorded call is then replayed ``--reps`` times;
a call's cost is the median of its CPU times (``time.process_time``). Printed per function: the
number of calls, the median over calls of that cost, and the total per recorded call set. The
calls are recorded with the numpy code (``agent.collision.USE_KERNELS`` off), so that the inner
functions the kernels bypass are recorded too and the call set is the same with and without
them; the replay uses the kernels unless ``--numpy``.

    PYTHONPATH=. python launch_scripts/bench_collision.py [--reps 15] [--calls 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import agent.collision as col
import agent.planner as planner_mod

_PUBLIC = ("static_free", "inter_agent_clear")  # called from agent.planner
_INNER = ("neighbour_separation", "_view_verdict", "path_samples", "start_ball")  # called inside agent.collision


def _recording(calls: dict, limit: int):
    """Wrap the functions to record their arguments (the first ``limit`` calls of each)."""
    saved = [(col, "USE_KERNELS", col.USE_KERNELS)]
    col.USE_KERNELS = False

    def wrap(mod, name):
        fn = getattr(mod, name)
        saved.append((mod, name, fn))
        box = calls.setdefault(name, [])

        def rec(*args, **kwargs):
            if len(box) < limit:
                box.append((args, kwargs))
            return fn(*args, **kwargs)
        setattr(mod, name, rec)

    for name in _PUBLIC:
        wrap(planner_mod, name)
    for name in _INNER:
        wrap(col, name)
    return saved


def _restore(saved) -> None:
    for mod, name, fn in saved:
        setattr(mod, name, fn)


def _record_flight(calls: dict, limit: int) -> None:
    from launch_scripts.eval_flight import FlightTask, fly
    from launch_scripts.eval_planning import agent_config

    c = agent_config("aware", None, 100)
    saved = _recording(calls, limit)
    try:
        fly(FlightTask("hallway", 0, "aware", c, time_limit_s=8.0, keep_trace=False))
    finally:
        _restore(saved)


def _record_neighbours(calls: dict, limit: int) -> None:
    from agent.planner import plan
    from agent.planner_config import PlannerConfig
    from launch_scripts.planner_scenes import hover_neighbour, room_inputs

    cfg = PlannerConfig()
    base = room_inputs(np.random.default_rng(0), 1000, cfg.camera)
    nbs = tuple(hover_neighbour(f"n{i}", [4.0 + 2 * i, -3.0 + i, 1.5], [6.0 + 2 * i, 3.0 - i, 1.5], 3.0)
                for i in range(7))
    inp = dataclasses.replace(base, neighbours=nbs)
    saved = _recording(calls, limit)
    try:
        for k in range(10):
            plan(inp, cfg, np.random.default_rng(k))
    finally:
        _restore(saved)


def _replay(name: str, recorded, reps: int) -> tuple[float, float]:
    """``(median over calls of the per-call median, sum of per-call medians)`` in ms."""
    fn = getattr(col, name)
    per_call = []
    for args, kwargs in recorded:
        fn(*args, **kwargs)  # caches (lookups, grids) as in flight, where they are reused
        ts = []
        for _ in range(reps):
            t0 = time.process_time()
            fn(*args, **kwargs)
            ts.append(time.process_time() - t0)
        per_call.append(np.median(ts))
    return 1e3 * float(np.median(per_call)), 1e3 * float(np.sum(per_call))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--calls", type=int, default=300, help="recorded calls per function and source")
    ap.add_argument("--numpy", action="store_true", help="replay with the numpy code, not the kernels")
    args = ap.parse_args()
    from agent.agent_config import AgentConfig
    from agent.warmup import warm_up

    warm_up(AgentConfig())
    for label, record in (("flight hallway", _record_flight), ("room, 7 neighbours", _record_neighbours)):
        calls: dict = {}
        record(calls, args.calls)
        col.USE_KERNELS = col.HAVE_NUMBA and not args.numpy
        print(f"== {label}")
        for name in _PUBLIC + _INNER:
            if calls.get(name):
                p50, total = _replay(name, calls[name], args.reps)
                print(f"{name:22s} calls {len(calls[name]):4d}  p50 {p50:8.4f} ms  sum {total:9.2f} ms", flush=True)


if __name__ == "__main__":
    main()
