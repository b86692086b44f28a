"""``covis sim``: the simulated world server, in real time, as its own process.

    covis sim --world room --agents 2 [--swarm S] [--seed N] [--camera-rate-hz 20]
              [--duration-s D] [--zenoh-listen EP ...] [--zenoh-connect EP ...] [--mode peer|client]
              [--vehicles idle|hover|mavlink] [--config FILE] [--set sim.KEY=VALUE ...]

It publishes each agent's ``VioEstimate`` and ``DepthImage`` at the camera rate and the ground
truth on ``covis/<swarm>/sim/truth``; agents are named ``a0``, ``a1``, ... The vehicles take
their setpoints from ``--vehicles``: ``idle`` (motors off, the default until an autopilot link
drives them), ``hover`` (take off to the start pose and hold it: a self-contained demo and load
test), ``mavlink`` (one simulated PX4-like MAVLink endpoint per vehicle on UDP 14540+i, ground-
station stream to 14550; the simulated autopilot fuses the VIO, like PX4 with external vision:
its local frame is the VIO frame V and drift moves the true vehicle) or ``px4`` (real PX4 SITL
instances fly the vehicles: the world reads vehicle i's pose from the ground-station stream on
UDP 14550, system id i+1, and only renders the perception; PX4 instance i must be spawned at the
world's start i, its local origin there with its axes along W's). It runs until ``--duration-s``
or SIGINT / SIGTERM and prints at exit the achieved camera rate and the step time p50/p99.

``--config FILE`` reads ``[transport]`` (Zenoh), ``[sim]`` (:class:`sim_world.world.SimConfig`) and
``[mavlink]`` (:class:`sim_world.mavlink_endpoint.EndpointConfig`: ports and vehicle behaviour)
tables; ``--set sim.vio.descriptor_confusion=0.1``, ``--set transport.lease_ms=2000`` or
``--set mavlink.offboard_remote_port_base=24540`` override single values. ``--record-dir DIR``
writes every frame's ground truth to ``DIR/sim.jsonl``. Agent i's VIO frame pose ``T_W_V`` is
printed at start (the launcher computes the same from the world file).

Restarts. With ``--record-dir`` the server also checkpoints the world and its simulated
autopilots every ``--snapshot-period-s`` (default 1 s of simulated time) to
``DIR/sim_snapshot.pkl``; ``--resume`` starts from that checkpoint instead of from the world's
starts (:mod:`sim_world.snapshot`), so a world server that died mid-flight can be restarted with
the same command plus ``--resume`` and the agents fly on. Without a checkpoint ``--resume`` says
so and starts fresh: the vehicles stand at their starts again, and agents take off anew.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import numpy as np

from launch_scripts.cli_common import add_config_arguments, add_transport_arguments, parse_sets, transport_config
from protocol.config import load_config
from protocol.errors import ConfigError, InputError
from protocol.keys import validate_ident

DEFAULT_SWARM = "default"
VEHICLE_MODES = ("idle", "hover", "mavlink", "px4")
SECTIONS = ("sim", "transport", "mavlink")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default="room",
                        help="world name (room, hallway, outdoor, sparse, wall) or a TOML file")
    parser.add_argument("--agents", type=int, default=2, help="number of vehicles (default 2)")
    parser.add_argument("--swarm", default=DEFAULT_SWARM, help=f"swarm name (default {DEFAULT_SWARM})")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the run (default 0)")
    parser.add_argument("--camera-rate-hz", type=float, default=None, help="camera frame rate (default 20)")
    parser.add_argument("--control-rate-hz", type=float, default=50.0, help="control loop rate (default 50)")
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: run until "
                                                                       "SIGINT or SIGTERM)")
    parser.add_argument("--vehicles", choices=VEHICLE_MODES, default="idle",
                        help="what commands the vehicles (default idle)")
    add_transport_arguments(parser)
    add_config_arguments(parser, SECTIONS)
    parser.add_argument("--record-dir", metavar="DIR",
                        help="write the ground truth of every frame to DIR/sim.jsonl (for summaries and plots)")
    parser.add_argument("--stats-json", metavar="FILE", help="also write the run's statistics to this JSON file")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the checkpoint in --record-dir (sim_snapshot.pkl), if there is one")
    parser.add_argument("--snapshot-period-s", type=float, default=1.0,
                        help="checkpoint period with --record-dir, in simulated seconds (0: none; default 1)")
    parser.add_argument("--no-zenoh", action="store_true", help=argparse.SUPPRESS)  # tests: run without a session


def configs(args: argparse.Namespace):
    """``(SimConfig, TransportConfig, EndpointConfig-overrides)`` from the config file, --set and the flags."""
    from sim_world.world import SimConfig

    sets = parse_sets(args.set, SECTIONS)
    if args.camera_rate_hz is not None:
        sets["sim"]["camera_rate_hz"] = args.camera_rate_hz
    sim = load_config(SimConfig, args.config, section="sim", overrides=sets["sim"])
    return sim, transport_config(args, sets["transport"]), sets["mavlink"]


def _sources(kind: str, world, args, mavlink_sets):
    """``(setpoint sources, pose sources, hooks, closers)`` for ``--vehicles kind``."""
    from sim_world.server import HoverSource, IdleSource

    idle = [IdleSource() for _ in range(world.n)]
    if kind == "idle":
        return idle, {}, [], []
    if kind == "hover":
        # Staggered take-offs, as a launcher would start them.
        return [HoverSource(world.starts[i], delay_s=1.0 + 0.5 * i) for i in range(world.n)], {}, [], []
    try:
        from agent.mavlink_frames import LocalFrame

        if kind == "mavlink":
            from sim_world.mavlink_endpoint import SimVehicleEndpoint
        else:
            from sim_world.gcs_reader import GroundStationReader
    except ModuleNotFoundError:
        raise InputError("--vehicles", f"{kind} is not available in this build") from None
    if kind == "mavlink":
        # The simulated autopilots fuse their VIO (PX4 with external vision): their local frame
        # is the VIO frame V (identity LocalFrame: the server hands them their state in V).
        from sim_world.mavlink_endpoint import EndpointConfig

        ep_cfg = load_config(EndpointConfig, args.config, section="mavlink", overrides=mavlink_sets)
        endpoints = [SimVehicleEndpoint(i, ep_cfg, frame=LocalFrame()) for i in range(world.n)]
        return endpoints, {}, [], [ep.close for ep in endpoints]
    # PX4 SITL's local origin: where vehicle i boots, on the ground at its start, axes along W's.
    frames = {i + 1: LocalFrame(p_W_origin=tuple(float(v) for v in world.vehicle_state(i).p_W))
              for i in range(world.n)}
    reader = GroundStationReader(frames=frames)
    return idle, {i: reader.pose_source(i + 1) for i in range(world.n)}, [lambda _t: reader.poll()], [reader.close]


def _resume_snapshot(args: argparse.Namespace, world):
    """The checkpoint to continue from with ``--resume`` (None: start fresh)."""
    if not args.resume:
        return None
    from sim_world import snapshot as snapshots

    path = snapshots.snapshot_path(args.record_dir)
    if not path.exists():
        print(f"covis sim: --resume: no checkpoint at {path}; starting fresh", flush=True)
        return None
    return snapshots.load(path, world_name=world.env.name, agents=tuple(world.agents))


def main(args: argparse.Namespace) -> int:
    from sim_world.server import WorldServer
    from sim_world.world import World

    if args.agents < 1:
        raise ConfigError("--agents", "must be at least 1")
    if args.duration_s is not None and not args.duration_s > 0:
        raise ConfigError("--duration-s", "must be positive")
    swarm = validate_ident(args.swarm, "--swarm")
    if args.snapshot_period_s < 0:
        raise ConfigError("--snapshot-period-s", "must be non-negative")
    if args.resume and not args.record_dir:
        raise ConfigError("--resume", "needs --record-dir (where the checkpoint is)")
    sim_cfg, transport_cfg, mavlink_sets = configs(args)
    world = World(args.world, args.agents, seed=args.seed, config=sim_cfg)
    snapshot = _resume_snapshot(args, world)
    if snapshot is not None:
        world = snapshot.world
    sources, pose_sources, hooks, closers = _sources(args.vehicles, world, args, mavlink_sets)
    recorder = None
    if args.record_dir:
        from sim_world import snapshot as snapshots
        from sim_world.truth_record import TruthRecorder

        recorder = TruthRecorder(world, args.record_dir)
        closers.append(recorder.close)
        endpoints = sources if args.vehicles == "mavlink" else []
        if snapshot is not None:
            snapshots.restore(snapshot, endpoints, recorder)
            print(f"covis sim: resumed from {snapshots.snapshot_path(args.record_dir)} at t = {world.t_s:.2f} s",
                  flush=True)
        if args.snapshot_period_s > 0:
            hooks.append(snapshots.Snapshotter(snapshots.snapshot_path(args.record_dir), world, endpoints, recorder,
                                               args.snapshot_period_s))
    print(f"covis sim: world {world.env.name}, {world.n} agents ({', '.join(world.agents)}), swarm {swarm}, "
          f"seed {args.seed}, camera {1.0 / world.frame_period_s:.1f} Hz, vehicles {args.vehicles}", flush=True)
    for i, agent in enumerate(world.agents):
        T = world.initial_T_W_V(i)
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        print(f"covis sim: {agent} T_W_V position {np.round(T[:3, 3], 3).tolist()} yaw {yaw:.4f} rad", flush=True)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        options = {"control_rate_hz": args.control_rate_hz, "pose_sources": pose_sources, "hooks": hooks,
                   "vio_coupled": args.vehicles == "mavlink",
                   "on_frame": None if recorder is None else recorder.on_frame}
        if args.no_zenoh:
            stats = WorldServer(world, None, sources, **options).run(args.duration_s, stop)
        else:
            from protocol.transport import Transport

            with Transport(swarm, transport_cfg) as transport:
                server = WorldServer(world, transport, sources, **options)
                print("covis sim: running" + (f" for {args.duration_s} s" if args.duration_s else
                                              " until SIGINT or SIGTERM"), flush=True)
                stats = server.run(args.duration_s, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for close in closers:
            close()
    print(f"covis sim: {stats.summary()}", flush=True)
    if args.stats_json:
        with open(args.stats_json, "w") as fh:
            json.dump({
                "agents": world.n, "world": world.env.name, "duration_s": stats.duration_s,
                "frame_rate_hz": stats.frame_rate_hz, "target_frame_rate_hz": stats.target_frame_rate_hz,
                "frames": stats.frames, "messages": stats.messages, "late_frames": stats.late_frames,
                "publish_failures": stats.publish_failures, "max_lag_ms": stats.max_lag_s * 1e3,
                "step_p50_ms": stats.percentile_ms(stats.tick_work_s, 50),
                "step_p99_ms": stats.percentile_ms(stats.tick_work_s, 99),
                "frame_step_p50_ms": stats.percentile_ms(stats.frame_tick_work_s, 50),
                "frame_step_p99_ms": stats.percentile_ms(stats.frame_tick_work_s, 99),
                "falling_behind": stats.falling_behind,
            }, fh, indent=2)
    return 0


if __name__ == "__main__":
    from launch_scripts.cli import main as cli_main

    sys.exit(cli_main(["sim", *sys.argv[1:]]))
