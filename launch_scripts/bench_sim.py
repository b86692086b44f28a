"""``covis bench sim``: the time of one camera frame of the simulated world.

A camera frame is everything the world does at 20 Hz: visibility of every landmark for every
camera (frustum, range, occlusion by ray casting), depth images (64 x 48 by default), the VIO
update (drift, health, covariance) and every agent's ``VioEstimate`` and ``DepthImage``
message (local feature map with stereo noise and descriptors). Measured for 2, 8 and 16
vehicles (``--quick``: 2 and 8) in a world with 5,000 landmarks (``--world``, default room),
the vehicles at the world's starts moving slowly forward.

Baselines in the same run: the same frame computed vehicle by vehicle (the batched ray casts
and VIO called once per vehicle: what batching over vehicles buys), and, for visibility, the
naive test (one landmark, one ray at a time) on a subset of the vehicles, extrapolated per
vehicle. Target: 16 vehicles in real time at 20 Hz on one core, i.e. a frame in at most 50 ms;
``--cpu N`` pins the process to core N (Linux) for that measurement.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from agent.geometry import make_transform, rot_z
from launch_scripts.bench_report import BenchReport, Table, summarize_ms
from sim_world.visibility import visible_landmarks, visible_landmarks_naive
from sim_world.world import SimConfig, World

REALTIME_BUDGET_MS = 50.0  # one frame at 20 Hz


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="2 and 8 vehicles, few repeats (a CI-sized run)")
    parser.add_argument("--world", default="room", help="world to measure in (default room)")
    parser.add_argument("--landmarks", type=int, default=5000, help="landmark count (default 5000)")
    parser.add_argument("--repeats", type=int, default=None, help="frames per measurement (default 40, quick 5)")
    parser.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU core first")


def _poses(world: World, k: int) -> np.ndarray:
    """Vehicle poses at frame k: at the starts, facing the goals, drifting forward 5 cm a frame."""
    s, g = world.starts, world.goals
    heading = np.arctan2(g[:, 1] - s[:, 1], g[:, 0] - s[:, 0])
    p = s[:, :3] + 0.05 * (k % 20) * np.column_stack([np.cos(heading), np.sin(heading), np.zeros(len(s))])
    return make_transform(rot_z(heading), p)


def _frame_batched(world: World, k: int) -> None:
    T = _poses(world, k)
    for i in range(world.n):
        world.set_true_state(i, T[i], np.zeros(3))
    world.capture()


def _frame_per_vehicle(worlds: list[World], k: int) -> None:
    """The same frame, one single-vehicle world per vehicle (same landmarks and scene)."""
    for i, w in enumerate(worlds):
        w.set_true_state(0, _poses(worlds[0].bench_full, k)[i], np.zeros(3))
        w.capture()


def _time(fn, repeats: int, warmup: int = 2) -> list[float]:
    for k in range(warmup):
        fn(k)
    out = []
    for k in range(repeats):
        t0 = time.perf_counter()
        fn(warmup + k)
        out.append(time.perf_counter() - t0)
    return out


def run(args: argparse.Namespace) -> BenchReport:
    if args.cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})
    sizes = (2, 8) if args.quick else (2, 8, 16)
    repeats = args.repeats or (5 if args.quick else 40)
    cfg = SimConfig(landmark_count=args.landmarks, start_airborne=True)
    report = BenchReport("sim")
    table = Table(f"camera frame, {args.world}, {args.landmarks} landmarks, {repeats} frames each",
                  ["vehicles", "frame p50 ms", "frame p95 ms", "visibility ms", "depth ms", "VIO+messages ms",
                   "per-vehicle loop p50 ms", "speedup", "realtime budget used"])
    naive_table = Table("visibility: vectorised vs naive (one landmark, one ray at a time)",
                        ["vehicles", "vectorised ms", "naive ms", "speedup", "same result"])
    figures: dict = {"world": args.world, "landmarks": args.landmarks, "repeats": repeats,
                     "budget_ms": REALTIME_BUDGET_MS, "sizes": {}}
    env = None
    for n in sizes:
        world = World(env or args.world, n, seed=0, config=cfg)
        env = world.env
        frame = summarize_ms(_time(lambda k, w=world: _frame_batched(w, k), repeats))
        # Components on the same poses.
        T_W_C = _poses(world, 0) @ cfg.camera.T_B_C
        vis_ms = summarize_ms(_time(lambda k, w=world, T=T_W_C: visible_landmarks(
            w.env.scene, cfg.camera, T, w.env.landmarks.positions_W), repeats))["p50_ms"]
        depth_ms = summarize_ms(_time(lambda k, w=world, T=T_W_C: w.depth.render(w.env.scene, T), repeats))["p50_ms"]
        singles = [World(env, 1, seed=i, config=cfg) for i in range(n)]
        singles[0].bench_full = world  # the poses come from the n-vehicle world's starts
        loop = summarize_ms(_time(lambda k, ws=singles: _frame_per_vehicle(ws, k), max(3, repeats // 2)))
        vio_ms = max(frame["p50_ms"] - vis_ms - depth_ms, 0.0)
        speedup = loop["p50_ms"] / frame["p50_ms"]
        budget = frame["p50_ms"] / REALTIME_BUDGET_MS
        table.add(n, frame["p50_ms"], frame["p95_ms"], vis_ms, depth_ms, vio_ms, loop["p50_ms"], speedup, budget)
        figures["sizes"][str(n)] = {
            "frame_p50_ms": frame["p50_ms"], "frame_p95_ms": frame["p95_ms"], "frame_p99_ms": frame["p99_ms"],
            "visibility_p50_ms": vis_ms, "depth_p50_ms": depth_ms, "vio_messages_p50_ms": vio_ms,
            "per_vehicle_loop_p50_ms": loop["p50_ms"], "speedup_ratio": speedup, "budget_ratio": budget,
            "visible_per_vehicle_mean": float(world.last_frame.truth.n_tracked.mean()),
            "features_per_message_mean": float(np.mean([m.feature_count for m in world.last_frame.vio])),
        }
        # Naive visibility on at most two vehicles (it is slow), scaled per vehicle.
        m = min(n, 2)
        pts = world.env.landmarks.positions_W
        t0 = time.perf_counter()
        naive = visible_landmarks_naive(world.env.scene, cfg.camera, T_W_C[:m], pts)
        naive_ms = (time.perf_counter() - t0) * 1e3 * n / m
        fast = visible_landmarks(world.env.scene, cfg.camera, T_W_C, pts).visible[:m]
        naive_table.add(n, vis_ms, naive_ms, naive_ms / vis_ms, bool(np.array_equal(naive, fast)))
        figures["sizes"][str(n)].update({"naive_visibility_ms": naive_ms, "naive_speedup_ratio": naive_ms / vis_ms,
                                         "naive_equal": bool(np.array_equal(naive, fast))})
    report.tables += [table, naive_table]
    big = str(max(sizes))
    figures["realtime_target_met"] = figures["sizes"][big]["frame_p50_ms"] <= REALTIME_BUDGET_MS
    report.figures = figures
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    report.notes.append(f"target: {big} vehicles within {REALTIME_BUDGET_MS:.0f} ms per frame (20 Hz real time) "
                        f"-> {'met' if figures['realtime_target_met'] else 'NOT met'} at p50; "
                        f"process CPUs {sorted(cpus) if cpus else 'unknown'} (pin with --cpu N or taskset)")
    report.notes.append("'per-vehicle loop' computes the same frame one vehicle at a time; 'naive' tests one "
                        "landmark with one ray per call (measured on up to 2 vehicles, scaled per vehicle)")
    return report
