"""``covis bench collision``: CPU per call of the planner's collision checks, kernels vs numpy.

The calls to :mod:`agent.collision` are recorded from two scenes: the planning steps of a short
lockstep batch flight in the hallway (two agents, perception-aware; each is the other's
neighbour) and planning steps in the room with seven hovering neighbours
(:mod:`launch_scripts.planner_scenes`). Recorded are the functions the planner calls
(``static_free``, ``inter_agent_clear``) and the ones they call inside the module
(``neighbour_separation``, ``_view_verdict``, ``path_samples``, ``start_ball``), the first
``--calls`` of each. Recording runs the numpy code (``agent.collision.USE_KERNELS`` off), so
that the inner functions the kernels bypass are recorded too and the call set is the same for
both paths.

Each recorded call is then replayed with the compiled kernels (:mod:`agent.collision_kernel`)
and with the numpy code, the exact reference and fallback, in the same run: first once each
(warming the per-view caches, as in flight, and comparing the two results, which must be
identical: booleans, counts and distances bit for bit), then ``--reps`` times each, the two
paths alternating. A call's cost is the median of its CPU times (``time.process_time``).
Reported per scene and function: the number of calls, the median over calls of that cost on
each path, their ratio (numpy / kernels), the sums over the call set, and whether every
replayed call gave equal results. ``start_ball`` has no kernel (the same code runs both ways;
its ratio shows the noise of the measurement).

Run under ``taskset -c 1`` for one-core figures.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

import agent.collision as col
import agent.planner_checks as planner_mod
from launch_scripts.bench_report import BenchReport, Table
from protocol.errors import ConfigError

PUBLIC = ("static_free", "inter_agent_clear")  # called from agent.planner_checks
INNER = ("neighbour_separation", "_view_verdict", "path_samples", "start_ball")  # called inside agent.collision
FUNCTIONS = PUBLIC + INNER
NO_KERNEL = ("start_ball",)
SCENES = (("flight_hallway", "flight hallway, 2 agents"), ("room_7_neighbours", "room, 7 neighbours"))


def add_arguments(parser) -> None:
    parser.add_argument("--calls", type=int, default=300, help="recorded calls per function and scene")
    parser.add_argument("--reps", type=int, default=15, help="timed replays of each call on each path")
    parser.add_argument("--flight-s", type=float, default=8.0, help="simulated time of the recorded hallway flight")
    parser.add_argument("--room-steps", type=int, default=10, help="recorded planning steps in the room")
    parser.add_argument("--quick", action="store_true", help="few calls and repetitions, a short flight (CI-sized)")


def _recording(calls: dict, limit: int):
    """Wrap the functions to record their arguments (the first ``limit`` calls of each), numpy code on."""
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

    for name in PUBLIC:
        wrap(planner_mod, name)
    for name in INNER:
        wrap(col, name)
    return saved


def _restore(saved) -> None:
    for mod, name, fn in reversed(saved):
        setattr(mod, name, fn)


def record_flight(calls: dict, limit: int, flight_s: float) -> None:
    from launch_scripts.eval_flight import FlightTask, fly
    from launch_scripts.eval_planning import agent_config

    c = agent_config("aware", None, 100)
    saved = _recording(calls, limit)
    try:
        fly(FlightTask("hallway", 0, "aware", c, time_limit_s=flight_s, keep_trace=False))
    finally:
        _restore(saved)


def record_room(calls: dict, limit: int, steps: int) -> None:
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
        for k in range(steps):
            plan(inp, cfg, np.random.default_rng(k))
    finally:
        _restore(saved)


def same_result(a, b) -> bool:
    """Exactly equal results (arrays or tuples of arrays; NaN equal to NaN)."""
    a, b = (a, b) if isinstance(a, tuple) else ((a,), (b,))
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape or x.dtype.kind != y.dtype.kind:
            return False
        if not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
            return False
    return True


def _cpu(fn, args, kwargs) -> float:
    t0 = time.process_time()
    fn(*args, **kwargs)
    return time.process_time() - t0


def replay(name: str, recorded, reps: int, kernels: bool) -> dict:
    """Replay the calls on both paths; per-call medians (s) and the number of calls whose results differ."""
    fn = getattr(col, name)
    kernel_s, numpy_s, mismatched = [], [], 0
    saved = col.USE_KERNELS
    try:
        for args, kwargs in recorded:
            col.USE_KERNELS = kernels
            got = fn(*args, **kwargs)  # also warms the caches (lookups, grids), reused in flight too
            col.USE_KERNELS = False
            want = fn(*args, **kwargs)
            mismatched += not same_result(got, want)
            tk, tn = [], []
            for _ in range(reps):
                col.USE_KERNELS = kernels
                tk.append(_cpu(fn, args, kwargs))
                col.USE_KERNELS = False
                tn.append(_cpu(fn, args, kwargs))
            kernel_s.append(np.median(tk))
            numpy_s.append(np.median(tn))
    finally:
        col.USE_KERNELS = saved
    return {"kernel_s": np.asarray(kernel_s), "numpy_s": np.asarray(numpy_s), "mismatched": mismatched}


def run(args) -> BenchReport:
    from agent.agent_config import AgentConfig
    from agent.warmup import warm_up

    if args.quick:
        args.calls, args.reps, args.flight_s, args.room_steps = 8, 3, 1.5, 2
    for flag, value in (("--calls", args.calls), ("--reps", args.reps), ("--room-steps", args.room_steps)):
        if value < 1:
            raise ConfigError(flag, f"must be at least 1, got {value}")
    if not args.flight_s > 0:
        raise ConfigError("--flight-s", f"must be positive, got {args.flight_s}")
    kernels = bool(col.HAVE_NUMBA)
    warm_s = warm_up(AgentConfig())
    recorders = {"flight_hallway": lambda c: record_flight(c, args.calls, args.flight_s),
                 "room_7_neighbours": lambda c: record_room(c, args.calls, args.room_steps)}
    table = Table("collision checks, CPU per recorded call: compiled kernels vs the numpy reference (same run)",
                  ["scene", "function", "calls", "kernels p50 ms", "numpy p50 ms", "numpy/kernels x",
                   "kernels sum ms", "numpy sum ms", "equal results"])
    figures: dict = {"kernel": "numba" if kernels else "numpy", "warm_up_s": warm_s, "calls_limit": args.calls,
                     "reps": args.reps, "scenes": {}}
    all_equal = True
    for key, label in SCENES:
        calls: dict = {}
        recorders[key](calls)
        scene = figures["scenes"][key] = {}
        for name in FUNCTIONS:
            recorded = calls.get(name) or []
            if not recorded:
                continue
            r = replay(name, recorded, args.reps, kernels)
            k_p50, n_p50 = 1e3 * float(np.median(r["kernel_s"])), 1e3 * float(np.median(r["numpy_s"]))
            k_sum, n_sum = 1e3 * float(r["kernel_s"].sum()), 1e3 * float(r["numpy_s"].sum())
            ratio = n_p50 / k_p50 if k_p50 > 0 else float("nan")
            equal = r["mismatched"] == 0
            all_equal &= equal
            table.add(label, name, len(recorded), k_p50, n_p50, ratio, k_sum, n_sum,
                      "yes" if equal else f"NO ({r['mismatched']} calls differ)")
            scene[name] = {"calls": len(recorded), "p50_ms": k_p50, "numpy_p50_ms": n_p50, "speedup_ratio": ratio,
                           "sum_ms": k_sum, "numpy_sum_ms": n_sum, "results_equal": equal,
                           "mismatched_calls": r["mismatched"], "has_kernel": name not in NO_KERNEL}
    figures["results_equal"] = all_equal
    report = BenchReport("collision", tables=[table], figures=figures)
    if kernels:
        report.notes.append(f"kernels: numba (warm-up, compile or cache load, {warm_s:.2f} s)")
    else:
        report.notes.append("numba is not installed: both columns run the numpy code")
    report.notes.append("calls recorded with the numpy code; each replayed once per path to compare results, "
                        f"then {args.reps} times per path, alternating; p50 over calls of each call's median CPU time")
    report.notes.append("start_ball has no kernel: the same code both ways (its ratio is the measurement's noise)")
    report.notes.append("every replayed call gave identical results on both paths" if all_equal
                        else "SOME CALLS GAVE DIFFERENT RESULTS on the two paths (see 'equal results')")
    return report
