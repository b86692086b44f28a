"""``covis bench planner``: planning-step time against a straightforward reference, and where it goes.

The paper's setting: 100 candidates x 10 poses, one neighbour, in a 30 m room whose walls and
floor carry ``--features`` map points (1,000 / 5,000 / 20,000 by default; most are out of view
from any pose), the agent flying at 1 m/s. For each map size it times the full planning step
(:func:`agent.planner.plan`: compiled kernel with culling, lazy checks) and, in the same run, the
same rewards computed the plain way (:func:`agent.rewards.reference_information`: one pose at a
time over all features, numpy, no culling), and reports p50/p95 per step, per candidate, and
their ratio. A second table splits the step into its stages (each timed alone, so they need
not add up exactly to the step): candidate sampling, pose and camera sampling, the neighbour's
views, the information kernel (with its grid), log det, and the checks. It also prints the
kernel's cold-start (JIT compile or cache load) time and checks that both paths agree.

Every timed step gets a fresh depth view, as in flight (its lookup table is built per image).

Run it on one core for the acceptance figures: ``taskset -c 1 covis bench planner``.

The scenes come from :mod:`launch_scripts.planner_scenes` (shared with the planner's tests).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from agent.information_kernel import HAVE_NUMBA, warm_up
from agent.planner import plan
from agent.planner_config import PlannerConfig
from launch_scripts.bench_report import BenchReport, Table, summarize_ms
from launch_scripts.planner_scenes import room_inputs

STAGES = ("sampling", "poses", "neighbour_views", "information", "log_det", "checks")


def add_arguments(parser) -> None:
    parser.add_argument("--features", type=int, nargs="+", default=[1000, 5000, 20000], help="map sizes")
    parser.add_argument("--repeats", type=int, default=50, help="timed planning steps per map size")
    parser.add_argument("--reference-repeats", type=int, default=3, help="timed reference evaluations per size")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="a small CI-sized run (structure only)")


def _fresh(inputs):
    """The same inputs with a new depth view object (no lookup table cached from an earlier step)."""
    d = inputs.depth
    depth = type(d)(d.depth_m, d.fx_px, d.fy_px, d.cx_px, d.cy_px, d.T_W_C, d.max_range_m)
    return replace(inputs, depth=depth)


def _timed(fn, repeats: int) -> float:
    """p50 (ms) of ``fn()``."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return summarize_ms(out)["p50_ms"]


def stage_times(inputs, config: PlannerConfig, repeats: int) -> dict[str, float]:
    """p50 (ms) of each stage of one planning step on the same candidate set (see the module docstring)."""
    from agent.attitude import sample_poses
    from agent.candidates import sample_candidates
    from agent.feasibility import GRAVITY_W
    from agent.planner import _first_passing, score_trajectories
    from agent.planner_checks import _Checks
    from agent.planner_scoring import _neighbour_views
    from agent.rewards import CameraViews, information_matrices, log_det_information, pose_times

    up = -GRAVITY_W / np.linalg.norm(GRAVITY_W)

    def sampling():
        return sample_candidates(inputs.p0_W, inputs.v0_W, inputs.a0_W, inputs.T_W_B, config.camera, config.sampling,
                                 np.random.default_rng(0), limits=config.limits, up_W=up)

    cands = sampling()
    t = pose_times(cands, config.perception.n_poses)

    def poses():
        return CameraViews.from_poses(sample_poses(cands, t, config.yaw_policy, inputs.yaw0_rad,
                                                   config.min_yaw_speed_mps), config.camera.T_B_C)

    views = poses()
    nb_views = _neighbour_views(inputs, config, t)
    lam = information_matrices(views, inputs.points_W, config.camera, config.perception, nb_views)[0]
    order = score_trajectories(cands, inputs, config).ranking()

    def checks():
        _first_passing(_Checks(cands, _fresh(inputs), config), order, config.first_check_chunk)

    fns = {
        "sampling": sampling, "poses": poses, "neighbour_views": lambda: _neighbour_views(inputs, config, t),
        "information": lambda: information_matrices(views, inputs.points_W, config.camera, config.perception,
                                                    nb_views),
        "log_det": lambda: log_det_information(lam, config.perception.epsilon), "checks": checks,
    }
    return {name: _timed(fns[name], repeats) for name in STAGES}


def run(args) -> BenchReport:
    from agent.attitude import sample_poses
    from agent.planner_scoring import _neighbour_views
    from agent.rewards import CameraViews, information_matrices, pose_times, reference_information

    if args.quick:
        args.features, args.repeats, args.reference_repeats = [500, 2000], 3, 1
    config = PlannerConfig()
    cold_s = warm_up()
    report = BenchReport("planner")
    table = Table("planning step, 100 candidates x 10 poses, 1 neighbour",
                  ["features", "p50 ms", "p95 ms", "per candidate us", "reference p50 ms", "speed-up x",
                   "visible/pose", "checked/step", "max |dLambda|/|Lambda|"])
    stages = Table("where the step's time goes (p50 ms per stage)", ["features", *STAGES])
    figures = {"kernel": "numba" if HAVE_NUMBA else "numpy", "cold_start_s": cold_s, "sizes": {}}
    for n_feat in args.features:
        rng = np.random.default_rng(args.seed)
        inputs = room_inputs(rng, n_feat, config.camera)
        plan(_fresh(inputs), config, np.random.default_rng(0))  # warm caches
        times, evaluated = [], []
        for i in range(args.repeats):
            step_inputs = _fresh(inputs)
            t0 = time.perf_counter()
            result = plan(step_inputs, config, np.random.default_rng(i))
            times.append(time.perf_counter() - t0)
            evaluated.append(result.counters["evaluated"])
        # Reference: the same rewards, computed the straightforward way, on the last candidate set.
        cands = result.candidates
        t = pose_times(cands, config.perception.n_poses)
        ref_times = []
        for _ in range(args.reference_repeats):
            t0 = time.perf_counter()
            poses = sample_poses(cands, t, config.yaw_policy, inputs.yaw0_rad, config.min_yaw_speed_mps)
            views = CameraViews.from_poses(poses, config.camera.T_B_C)
            lam_ref, vis_ref, _ = reference_information(views, inputs.points_W, config.camera, config.perception,
                                                        _neighbour_views(inputs, config, t))
            ref_times.append(time.perf_counter() - t0)
        lam, vis, _ = information_matrices(views, inputs.points_W, config.camera, config.perception,
                                           _neighbour_views(inputs, config, t))
        err = float(np.abs(lam - lam_ref).max() / max(np.abs(lam_ref).max(), 1e-300))
        s, r = summarize_ms(times), summarize_ms(ref_times)
        per_cand_us = s["p50_ms"] * 1e3 / cands.n
        stage = stage_times(inputs, config, max(args.repeats // 2, 2))
        table.add(n_feat, s["p50_ms"], s["p95_ms"], per_cand_us, r["p50_ms"], r["p50_ms"] / s["p50_ms"],
                  float(vis_ref.mean()), float(np.mean(evaluated)), err)
        stages.add(n_feat, *(stage[k] for k in STAGES))
        figures["sizes"][str(n_feat)] = {
            "p50_ms": s["p50_ms"], "p95_ms": s["p95_ms"], "per_candidate_p50_us": per_cand_us,
            "reference_p50_ms": r["p50_ms"], "speedup_ratio": r["p50_ms"] / s["p50_ms"],
            "visible_per_pose_mean": float(vis_ref.mean()), "counts_equal": bool(np.array_equal(vis, vis_ref)),
            "max_relative_lambda_difference": err, "status": result.status.value,
            "checked_candidates_mean": float(np.mean(evaluated)),
            "stages_p50_ms": {f"{k}_ms": v for k, v in stage.items()},
        }
    report.tables += [table, stages]
    report.figures = figures
    report.notes.append(f"kernel: {figures['kernel']}, cold start (compile or cache load) {cold_s:.2f} s")
    report.notes.append("the reference recomputes only the rewards (poses + information), not the whole step")
    report.notes.append("stages are timed alone on one candidate set; checks: the lazy Algorithm 1 (first chunks)")
    return report
