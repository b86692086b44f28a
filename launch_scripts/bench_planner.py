"""``covis bench planner``: planning-step time against a straightforward reference.

The paper's setting: 100 candidates x 10 poses, one neighbour, in a room whose walls and floor
carry ``--features`` map points (1,000 / 5,000 / 20,000 by default; most are out of view from
any pose). For each map size it times the full planning step (:func:`agent.planner.plan`,
compiled kernel with culling) and, in the same run, the same rewards computed the plain way
(:func:`agent.rewards.reference_information`: one pose at a time over all features, numpy, no
culling), and reports p50/p95 per step, per candidate, and their ratio. It also prints the
kernel's cold-start (JIT compile or cache load) time and checks that both paths agree.

Run it on one core for the acceptance figures: ``taskset -c 1 covis bench planner``.

The scene helpers here (rooms, a floor-and-wall scene, a ray-cast depth image) are shared by
the planner's tests.
"""

from __future__ import annotations

import time

import numpy as np

from agent.camera import CameraConfig
from agent.collision import DepthView
from agent.geometry import make_transform, rot_z
from agent.information_kernel import HAVE_NUMBA, warm_up
from agent.planner import Neighbour, PlannerInputs, plan
from agent.planner_config import PlannerConfig
from agent.primitives import MinJerkTrajectory
from launch_scripts.bench_report import BenchReport, Table, summarize_ms

DEPTH_SIZE_PX = (64, 48)


def render_depth(planes, boxes, T_W_C: np.ndarray, camera: CameraConfig, max_range_m: float = 10.0) -> DepthView:
    """Ray-cast depth (along z_C) of infinite planes ``(point, normal)`` and boxes ``(lo, hi)``."""
    cam = camera.scaled(*DEPTH_SIZE_PX)
    u = np.arange(cam.width_px) + 0.5
    v = np.arange(cam.height_px) + 0.5
    uu, vv = np.meshgrid(u, v)
    d_C = np.stack([(uu - cam.cx_px) / cam.fx_px, (vv - cam.cy_px) / cam.fy_px, np.ones_like(uu)], axis=-1)
    d_W = d_C @ T_W_C[:3, :3].T  # lambda * d_W reaches depth lambda
    o = T_W_C[:3, 3]
    depth = np.full(uu.shape, max_range_m)
    for point, normal in planes:
        n = np.asarray(normal, float)
        den = d_W @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (np.dot(np.asarray(point, float) - o, n)) / den
        depth = np.where((lam > 0) & np.isfinite(lam), np.minimum(depth, lam), depth)
    for lo, hi in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (np.asarray(lo, float) - o) / d_W
            t2 = (np.asarray(hi, float) - o) / d_W
        tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (tmax >= np.maximum(tmin, 0.0))
        depth = np.where(hit, np.minimum(depth, np.maximum(tmin, 0.0)), depth)
    return DepthView(depth.astype(np.float32), cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, T_W_C, max_range_m)


def room_map(rng: np.random.Generator, n: int, half_size_m: float = 15.0, height_m: float = 5.0) -> np.ndarray:
    """``n`` points uniform over the four walls and the floor of a square room centred at the origin."""
    L, H = half_size_m, height_m
    area = np.array([2 * L * H] * 4 + [4 * L * L])
    face = rng.choice(5, size=n, p=area / area.sum())
    a, b, c = rng.uniform(-L, L, n), rng.uniform(0.0, H, n), rng.uniform(-L, L, n)
    x = np.select([face == 0, face == 1], [np.full(n, L), np.full(n, -L)], a)
    y = np.select([face <= 1, face == 2, face == 3], [a, np.full(n, L), np.full(n, -L)], c)
    z = np.where(face == 4, 0.0, b)
    return np.stack([x, y, z], axis=1)


def wall_scene(rng: np.random.Generator, n: int = 1500, wall_y_m: float = 4.0):
    """The paper's Fig. 4 setting: a floor (z = 0, no features) and a textured wall at y = wall_y_m."""
    pts = np.stack([rng.uniform(-5.0, 25.0, n), np.full(n, wall_y_m), rng.uniform(0.0, 4.0, n)], axis=1)
    planes = [((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ((0.0, wall_y_m, 0.0), (0.0, -1.0, 0.0))]
    return pts, planes


def hover_neighbour(agent: str, start_W, end_W, duration_s: float = 2.0, start_rel_s: float = -0.2) -> Neighbour:
    traj = MinJerkTrajectory.from_boundary(start_W, [0, 0, 0], [0, 0, 0], [end_W], duration_s,
                                           vf=[[0, 0, 0]], af=[[0, 0, 0]])
    return Neighbour(agent, traj, start_rel_s)


def room_inputs(rng: np.random.Generator, n_features: int, camera: CameraConfig) -> PlannerInputs:
    """A planning step in the middle of a 30 m room: start at 1.5 m height, flying +x at 1 m/s."""
    p0 = np.array([0.0, 0.0, 1.5])
    T_W_B = make_transform(rot_z(0.0), p0)
    depth = render_depth([((0, 0, 0), (0, 0, 1))], [], T_W_B @ camera.T_B_C, camera)
    nb = hover_neighbour("nb", [2.0, 3.0, 1.5], [5.0, 3.0, 1.5])
    return PlannerInputs(p0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0, T_W_B, [20.0, 0.0, 1.5],
                         room_map(rng, n_features), depth, (nb,))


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
