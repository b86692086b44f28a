"""``covis bench planner``: planning-step time against a straightforward reference.

The paper's setting: 100 candidates x 10 poses, one neighbour, in a room whose walls and floor
carry ``--features`` map points (1,000 / 5,000 / 20,000 by default; most are out of view from
any pose). For each map size it times the full planning step (:func:`agent.planner.plan`,
compiled kernel with culling) and, in the same run, the same rewards computed the plain way
(:func:`agent.rewards.reference_information`: one pose at a time over all features, numpy, no
culling), and reports p50/p95 per step, per candidate, and their ratio. It also prints the
kernel's cold-start (JIT compile or cache load) time and checks that both paths agree.

Run it on one core for the acceptance figures: ``taskset -c 1 covis bench planner``.

The scenes come from :mod:`launch_scripts.planner_scenes` (shared with the planner's tests).
"""

from __future__ import annotations

import time

import numpy as np

from agent.information_kernel import HAVE_NUMBA, warm_up
from agent.planner import plan
from agent.planner_config import PlannerConfig
from launch_scripts.bench_report import BenchReport, Table, summarize_ms
from launch_scripts.planner_scenes import room_inputs


def add_arguments(parser) -> None:
    parser.add_argument("--features", type=int, nargs="+", default=[1000, 5000, 20000], help="map sizes")
    parser.add_argument("--repeats", type=int, default=50, help="timed planning steps per map size")
    parser.add_argument("--reference-repeats", type=int, default=3, help="timed reference evaluations per size")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="a small CI-sized run (structure only)")


def run(args) -> BenchReport:
    from agent.attitude import sample_poses
    from agent.planner import _neighbour_views
    from agent.rewards import CameraViews, pose_times, reference_information

    if args.quick:
        args.features, args.repeats, args.reference_repeats = [500, 2000], 3, 1
    config = PlannerConfig()
    cold_s = warm_up()
    report = BenchReport("planner")
    table = Table("planning step, 100 candidates x 10 poses, 1 neighbour",
                  ["features", "p50 ms", "p95 ms", "per candidate us", "reference p50 ms", "speed-up x",
                   "visible/pose", "max |dLambda|/|Lambda|"])
    figures = {"kernel": "numba" if HAVE_NUMBA else "numpy", "cold_start_s": cold_s, "sizes": {}}
    for n_feat in args.features:
        rng = np.random.default_rng(args.seed)
        inputs = room_inputs(rng, n_feat, config.camera)
        plan(inputs, config, np.random.default_rng(0))  # warm caches
        times = []
        for i in range(args.repeats):
            t0 = time.perf_counter()
            result = plan(inputs, config, np.random.default_rng(i))
            times.append(time.perf_counter() - t0)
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
        from agent.rewards import information_matrices

        lam, vis, _ = information_matrices(views, inputs.points_W, config.camera, config.perception,
                                           _neighbour_views(inputs, config, t))
        err = float(np.abs(lam - lam_ref).max() / max(np.abs(lam_ref).max(), 1e-300))
        s, r = summarize_ms(times), summarize_ms(ref_times)
        per_cand_us = s["p50_ms"] * 1e3 / cands.n
        table.add(n_feat, s["p50_ms"], s["p95_ms"], per_cand_us, r["p50_ms"], r["p50_ms"] / s["p50_ms"],
                  float(vis_ref.mean()), err)
        figures["sizes"][str(n_feat)] = {
            "p50_ms": s["p50_ms"], "p95_ms": s["p95_ms"], "per_candidate_p50_us": per_cand_us,
            "reference_p50_ms": r["p50_ms"], "speedup_ratio": r["p50_ms"] / s["p50_ms"],
            "visible_per_pose_mean": float(vis_ref.mean()), "counts_equal": bool(np.array_equal(vis, vis_ref)),
            "max_relative_lambda_difference": err, "status": result.status.value,
        }
    report.tables.append(table)
    report.figures = figures
    report.notes.append(f"kernel: {figures['kernel']}, cold start (compile or cache load) {cold_s:.2f} s")
    report.notes.append("the reference recomputes only the rewards (poses + information), not the whole step")
    return report
