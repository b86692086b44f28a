"""``covis bench alignment``: the joint solve against scipy, ``align()`` end to end, matching, JIT cost.

1. **Joint solve** (1 cm feature noise): 2 agents sharing 200 landmarks, 4 agents in a ring
   sharing 100 with each neighbour, 8 agents in a ring likewise; each at a steady-state drift
   (what a persistent correction leaves for one 0.1 s step: 2 cm, 0.2 deg) and at a large
   initial drift (0.5 m, 3 deg). Our solver (compiled kernels) beside its numpy reference path
   and an independent ``scipy.optimize.least_squares`` solve of the same problem (same
   residuals, whitened, finite-difference Jacobian with the sparsity pattern), the ratios and
   the largest difference of the solutions.
2. **Swarm** ``align()`` end to end (matching, RANSAC, gate, tracks, solve, union map) on
   :func:`make_swarm_scene` maps of 300 features (2, 4 and 8 agents, most pairs not
   covisible): the default pipeline (spatial gate, compiled kernels) beside the ungated numpy
   pipeline it replaces (the in-run baseline) and the ungated compiled one, with the ratio and
   the largest difference of the corrections.
3. ``align()`` on the solve cases' scenes; descriptor matching of 1,000 x 1,000 features
   (numpy, compiled kernel) beside ``scipy.spatial.distance.cdist`` (Hamming) on unpacked bits.
4. JIT cold start: :func:`agent.alignment.warm_up` in this process (usually numba's on-disk
   cache) and, unless ``--quick``, in a fresh process with an empty cache (the real compile).

Run under ``taskset -c 1`` for one-core figures.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from scipy.spatial.distance import cdist

from agent.alignment import align, warm_up
from agent.alignment_jit import HAVE_NUMBA, Backend
from agent.alignment_solver import RobustLoss, SolverConfig, solve_alignment
from agent.alignment_types import AlignmentConfig
from agent.descriptors import flip_bits, random_descriptors
from agent.matching import MatchingConfig, match_descriptors
from agent.spatial_matching import SpatialGateConfig, match_gated
from launch_scripts.alignment_scenes import Scene, make_scene, make_swarm_scene, scipy_solve
from launch_scripts.bench_report import BenchReport, Table, summarize_ms

__all__ = ["CASES", "REGIMES", "SWARMS", "Scene", "add_arguments", "make_scene", "make_swarm_scene", "run",
           "scipy_solve"]

CASES = (("2 agents x 200", 2, "all", 200), ("4 agents ring x 100", 4, "ring", 100),
         ("8 agents ring x 100", 8, "ring", 100))
REGIMES = (("steady", 0.02, np.deg2rad(0.2)), ("initial", 0.5, np.deg2rad(3.0)))
SWARMS = (2, 4, 8)  # agents, 300 features each
SWARM_FEATURES = 300
UNGATED_NUMPY = AlignmentConfig(spatial_gate=SpatialGateConfig(enabled=False), backend=Backend.NUMPY)
UNGATED_COMPILED = AlignmentConfig(spatial_gate=SpatialGateConfig(enabled=False))


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true", help="few repeats, no fresh-process JIT compile (CI-sized)")
    parser.add_argument("--repeats", type=int, default=50, help="timed repeats of our solve per case")
    parser.add_argument("--seed", type=int, default=7)


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _max_xi_difference(a, b) -> float:
    return float(max((np.abs(x.xi - y.xi).max() for x, y in zip(a.agents, b.agents, strict=True)), default=0.0))


def _solve_table(rng, repeats: int, scipy_repeats: int, figures: dict) -> tuple[Table, list]:
    solver_cfg = SolverConfig(loss=RobustLoss.NONE)
    table = Table("joint solve: compiled kernels vs the numpy path and scipy.optimize.least_squares "
                  "(same problem, 1 cm noise)",
                  ["case", "drift", "ours p50 ms", "iterations", "numpy p50 ms", "vs numpy x", "scipy ms",
                   "scipy nfev", "vs scipy x", "max |dxi|", "max |dp| m"])
    scenes = []
    for name, N, layout, n_shared in CASES:
        for regime, drift_m, drift_yaw in REGIMES:
            scene = make_scene(rng, N, layout=layout, n_shared=n_shared, n_private=50, drift_m=drift_m,
                               drift_yaw_rad=drift_yaw)
            scenes.append((name, N, layout, n_shared, regime, scene))
            res = solve_alignment(scene.problem, solver_cfg)
            ours = summarize_ms(_time(lambda s=scene: solve_alignment(s.problem, solver_cfg), repeats))
            ref = summarize_ms(_time(lambda s=scene: solve_alignment(s.problem, solver_cfg, backend=Backend.NUMPY),
                                     max(1, repeats // 5)))
            sp_times, sp = [], None
            for _ in range(scipy_repeats):
                sp = scipy_solve(scene.problem)
                sp_times.append(sp[2]["time_s"])
            sp_ms = float(np.median(sp_times) * 1e3)
            dxi = float(np.abs(sp[0] - res.xi).max())
            dp = float(np.abs(sp[1] - res.landmarks_W).max())
            ratio, vs_numpy = sp_ms / ours["p50_ms"], ref["p50_ms"] / ours["p50_ms"]
            table.add(name, regime, ours["p50_ms"], res.iterations, ref["p50_ms"], vs_numpy, sp_ms, sp[2]["nfev"],
                      ratio, dxi, dp)
            figures["solve"][f"{N}x{n_shared}_{layout}_{regime}"] = {
                "ours_p50_ms": ours["p50_ms"], "ours_p95_ms": ours["p95_ms"], "iterations": res.iterations,
                "numpy_p50_ms": ref["p50_ms"], "vs_numpy_ratio": vs_numpy, "scipy_ms": sp_ms,
                "scipy_nfev": sp[2]["nfev"], "speedup_ratio": ratio, "max_dxi": dxi, "max_dp_m": dp}
    return table, scenes


def _swarm_table(rng, repeats: int, figures: dict) -> Table:
    table = Table(f"align() end to end, swarm maps of {SWARM_FEATURES} features: gated + compiled vs the ungated "
                  "numpy pipeline (baseline)",
                  ["agents", "drift", "ours p50 ms", "ours p95 ms", "ungated compiled ms", "baseline p50 ms",
                   "vs baseline x", "covisible pairs", "candidates %", "fused", "max |dxi| vs baseline"])
    for N in SWARMS:
        for regime, drift_m, drift_yaw in REGIMES:
            scene = make_swarm_scene(rng, N, features=SWARM_FEATURES, drift_m=drift_m, drift_yaw_rad=drift_yaw)
            out = align(scene.maps)
            base = align(scene.maps, UNGATED_NUMPY)
            ours = summarize_ms(_time(lambda s=scene: align(s.maps), repeats))
            plain = summarize_ms(_time(lambda s=scene: align(s.maps, UNGATED_COMPILED), max(1, repeats // 2)))
            old = summarize_ms(_time(lambda s=scene: align(s.maps, UNGATED_NUMPY), max(1, repeats // 5)))
            accepted = sum(e.status.value == "accepted" for e in out.edges)
            cand = 100.0 * sum(e.n_candidates for e in out.edges) / max(1, len(out.edges) * SWARM_FEATURES**2)
            ratio = old["p50_ms"] / ours["p50_ms"]
            dxi = _max_xi_difference(out, base)
            table.add(N, regime, ours["p50_ms"], ours["p95_ms"], plain["p50_ms"], old["p50_ms"], ratio,
                      f"{accepted}/{len(out.edges)}", cand, out.n_fused, dxi)
            figures["swarm"][f"{N}x{SWARM_FEATURES}_{regime}"] = {
                "ours_p50_ms": ours["p50_ms"], "ours_p95_ms": ours["p95_ms"],
                "ungated_compiled_p50_ms": plain["p50_ms"], "baseline_p50_ms": old["p50_ms"],
                "vs_baseline_ratio": ratio, "accepted_edges": accepted,
                "pairs": len(out.edges), "candidate_percent": cand, "fused": out.n_fused,
                "iterations": out.solver.iterations, "max_dxi_vs_baseline": dxi}
    return table


def _matching_table(rng, quick: bool, repeats: int, figures: dict) -> Table:
    base = random_descriptors(1000, rng)
    da, db = flip_bits(base, 12, rng), flip_bits(base[rng.permutation(1000)], 12, rng)
    p = np.zeros((1000, 3))
    mcfg = MatchingConfig()
    ours_m = summarize_ms(_time(lambda: match_descriptors(da, db, mcfg), max(3, repeats // 5)))
    kernel = summarize_ms(_time(lambda: match_gated(da, p, db, p, None, mcfg), max(3, repeats // 5)))
    ua, ub = np.unpackbits(da, axis=1).astype(bool), np.unpackbits(db, axis=1).astype(bool)

    def baseline():
        d = cdist(ua, ub, metric="hamming")
        return d.argmin(axis=1)

    base_m = summarize_ms(_time(baseline, 3 if not quick else 1))
    n_matches = len(match_descriptors(da, db, mcfg))
    table = Table("descriptor matching, 1000 x 1000 (256-bit), no spatial gate", ["method", "p50 ms", "matches"])
    table.add("match_descriptors, numpy (mutual NN + ratio + max distance)", ours_m["p50_ms"], n_matches)
    table.add("compiled kernel (same rules)", kernel["p50_ms"], len(match_gated(da, p, db, p, None, mcfg)[0]))
    table.add("baseline: cdist(hamming) + argmin only", base_m["p50_ms"], "")
    figures["matching_1000x1000"] = {"ours_p50_ms": ours_m["p50_ms"], "kernel_p50_ms": kernel["p50_ms"],
                                     "cdist_p50_ms": base_m["p50_ms"],
                                     "speedup_ratio": base_m["p50_ms"] / ours_m["p50_ms"],
                                     "kernel_speedup_ratio": base_m["p50_ms"] / kernel["p50_ms"], "matches": n_matches}
    return table


def _fresh_compile_s() -> float:
    """``warm_up()`` in a new process with an empty numba cache: the real JIT compile time."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        code = "from agent.alignment import warm_up; print(warm_up())"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        return float(out.stdout.strip().splitlines()[-1])


def run(args) -> BenchReport:
    repeats = 2 if args.quick else max(1, args.repeats)
    rng = np.random.default_rng(args.seed)
    report = BenchReport("alignment")
    figures: dict = {"solve": {}, "swarm": {}, "align": {}}
    jit_s = warm_up()  # before any timing: the first call would otherwise include it
    fresh_s = None if args.quick or not HAVE_NUMBA else _fresh_compile_s()

    solve, scenes = _solve_table(rng, repeats, 1 if args.quick else 3, figures)
    swarm = _swarm_table(rng, max(2, repeats // 2), figures)
    full = Table("align() end to end on the solve cases (gated + compiled)",
                 ["case", "drift", "p50 ms", "baseline p50 ms", "vs baseline x", "edges", "fused"])
    for name, N, layout, n_shared, regime, scene in scenes:
        out = align(scene.maps)
        t_full = summarize_ms(_time(lambda s=scene: align(s.maps), max(1, repeats // 5)))
        t_base = summarize_ms(_time(lambda s=scene: align(s.maps, UNGATED_NUMPY), max(1, repeats // 10)))
        n_edges = sum(e.status.value == "accepted" for e in out.edges)
        ratio = t_base["p50_ms"] / t_full["p50_ms"]
        full.add(name, regime, t_full["p50_ms"], t_base["p50_ms"], ratio, n_edges, out.n_fused)
        figures["align"][f"{N}x{n_shared}_{layout}_{regime}"] = {
            "p50_ms": t_full["p50_ms"], "baseline_p50_ms": t_base["p50_ms"], "vs_baseline_ratio": ratio,
            "accepted_edges": n_edges, "fused": out.n_fused}
    match = _matching_table(rng, args.quick, repeats, figures)
    jit = Table("JIT cold start (numba)", ["what", "s"])
    jit.add("warm_up() in this process (numba's on-disk cache if present)", jit_s)
    jit.add("warm_up() in a fresh process, empty cache (compile)", float("nan") if fresh_s is None else fresh_s)
    figures["jit"] = {"warm_up_s": jit_s, "fresh_compile_s": fresh_s, "numba": HAVE_NUMBA}
    report.tables += [solve, swarm, full, match, jit]
    report.figures = figures
    report.notes.append("times are wall clock on a shared 2-core machine; run under `taskset -c 1` for one core")
    report.notes.append("'steady' drift is what remains per 0.1 s step once the persistent correction holds; "
                        "'initial' is a first alignment after 0.5 m / 3 deg of drift (more GN iterations)")
    report.notes.append("baseline = the ungated numpy pipeline (spatial_gate.enabled=false, backend=numpy): "
                        "the code before the spatial gate and the kernels")
    return report
