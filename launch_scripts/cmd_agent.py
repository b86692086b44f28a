"""``covis agent``: one UAV as one OS process.

    covis agent --id a0 --swarm S --goal 4.5,1.5,1.2 --mavlink udpin:0.0.0.0:14540
                [--waypoints "X,Y,Z;X,Y,Z" [--patrol]] [--target-system 1]
                [--zenoh-connect EP ...] [--zenoh-listen EP ...] [--mode peer|client]
                [--vio-origin x,y,z,yaw] [--vehicle-frame vio|fixed] [--local-origin x,y,z,yaw]
                [--takeoff-altitude-m 1.2] [--run-dir DIR] [--seed N] [--duration-s D]
                [--config FILE] [--set agent.planner.k_perc=0 ...]

It subscribes to its own ``VioEstimate`` and ``DepthImage`` (from ``covis sim`` or any VIO that
publishes the same messages), to its neighbours' maps and trajectories and to their presence;
it takes off when VIO and depth arrive, plans and streams setpoints to the autopilot, lands at
its goal and exits. ``--vio-origin`` is where its VIO frame starts in the world W (x, y, z in m,
yaw in rad; the launcher passes the simulated vehicle's start). ``--vehicle-frame vio`` (the
default) means the autopilot fuses this VIO (PX4 with external vision, and the simulated
vehicles); ``fixed`` means it has its own estimator with its local origin at ``--local-origin``
in W (e.g. PX4 SITL). SIGINT/SIGTERM: land, then exit (a second signal exits at once).

``--waypoints`` lists further goals, flown to in order after ``--goal`` without stopping; the
agent hovers at and lands on the last. ``--patrol`` repeats ``--goal`` and the waypoints for
ever (a mission for long runs); the agent then lands when ``--duration-s`` has passed, or on
SIGINT/SIGTERM. Restarting an agent with the same ``--id`` while its vehicle is in the air is
safe: see :mod:`agent.runtime` for what it does with a vehicle a fail-safe or a pilot holds.

``--config FILE`` holds ``[agent]`` (:class:`agent.agent_config.AgentConfig`: ``[agent.planner]``,
``[agent.behaviour]``, ...), ``[transport]`` and ``[mavlink]``
(:class:`agent.offboard_types.OffboardClientConfig`) tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from pathlib import Path

from launch_scripts.cli_common import (
    add_config_arguments,
    add_transport_arguments,
    parse_floats,
    parse_sets,
    transport_config,
)
from protocol.config import load_config
from protocol.errors import ConfigError
from protocol.keys import validate_ident

SECTIONS = ("agent", "transport", "mavlink")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", required=True, help="agent id (lowercase letters, digits, '_', '-')")
    parser.add_argument("--swarm", default="default", help="swarm name (default: default)")
    parser.add_argument("--goal", required=True, metavar="X,Y,Z", help="goal position in W (m)")
    parser.add_argument("--waypoints", default=None, metavar="X,Y,Z;X,Y,Z",
                        help="further goals after --goal, in order (m, W; ';' between points)")
    parser.add_argument("--patrol", action="store_true",
                        help="repeat --goal and --waypoints until --duration-s (then land)")
    parser.add_argument("--mavlink", default=None, metavar="URL",
                        help="autopilot link, e.g. udpin:0.0.0.0:14540, udpout:host:port, tcp:host:port, /dev/ttyACM0")
    parser.add_argument("--target-system", type=int, default=None, help="autopilot system id (PX4 instance i: i+1)")
    parser.add_argument("--vio-origin", default="0,0,0,0", metavar="X,Y,Z,YAW",
                        help="initial pose of the VIO frame in W (default 0,0,0,0)")
    parser.add_argument("--vehicle-frame", choices=("vio", "fixed"), default=None,
                        help="vio: the autopilot fuses this VIO (default); fixed: its own estimator")
    parser.add_argument("--local-origin", default="0,0,0,0", metavar="X,Y,Z,YAW",
                        help="the autopilot's local origin in W, for --vehicle-frame fixed")
    parser.add_argument("--geofence-m", default=None, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                        help="keep every planned trajectory inside this box of W, m (covis launch: the world's "
                             "bounds); write --geofence-m=-6,... when it starts with a minus")
    parser.add_argument("--takeoff-altitude-m", type=float, default=None, help="climb this high above the start")
    parser.add_argument("--run-dir", default="runs/agent", help="folder for the run record (default runs/agent)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the agent's random generator")
    parser.add_argument("--duration-s", type=float, default=None, help="land after this long at the latest")
    parser.add_argument("--log-level", default="WARNING", help="Python logging level (default WARNING)")
    parser.add_argument("--eval-rx-loss", type=float, default=0.0, metavar="P",
                        help="evaluation only: drop this fraction of the neighbours' maps and plans on receipt")
    add_transport_arguments(parser)
    add_config_arguments(parser, SECTIONS)


def _pose(text: str, flag: str):
    from agent.geometry import make_transform, rot_z

    x, y, z, yaw = parse_floats(text, 4, flag)
    return make_transform(rot_z(yaw), [x, y, z])


def parse_waypoints(text: str | None) -> tuple[tuple[float, float, float], ...]:
    """``"x,y,z;x,y,z"`` as points (a ConfigError names ``--waypoints`` and the bad point)."""
    if text is None:
        return ()
    points = [p for p in (q.strip() for q in text.split(";")) if p]
    if not points:
        raise ConfigError("--waypoints", "expected at least one X,Y,Z point")
    return tuple(parse_floats(p, 3, f"--waypoints[{i}]") for i, p in enumerate(points))


def options(args: argparse.Namespace):
    """The :class:`agent.runtime.AgentOptions` the flags and files describe."""
    from agent.agent_config import AgentConfig, VehicleFrame, with_geofence
    from agent.offboard_types import OffboardClientConfig
    from agent.runtime import AgentOptions

    agent = validate_ident(args.id, "--id")
    swarm = validate_ident(args.swarm, "--swarm")
    sets = parse_sets(args.set, SECTIONS)
    config = load_config(AgentConfig, args.config, section="agent", overrides=sets["agent"])
    if args.vehicle_frame is not None:
        config = dataclasses.replace(config, vehicle_frame=VehicleFrame(args.vehicle_frame))
    if args.geofence_m is not None:
        box = parse_floats(args.geofence_m, 6, "--geofence-m")
        try:  # box_half_spaces checks the bounds; the error names the flag
            config = with_geofence(config, box[:3], box[3:])
        except ConfigError as err:
            raise ConfigError("--geofence-m", f"{err.problem} (XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX)") from None
    mav = load_config(OffboardClientConfig, args.config, section="mavlink", overrides=sets["mavlink"])
    changes = {}
    if args.mavlink is not None:
        changes["url"] = args.mavlink
    if args.target_system is not None:
        changes["target_system"] = args.target_system
    if args.takeoff_altitude_m is not None:
        changes["takeoff_altitude_m"] = args.takeoff_altitude_m
    try:
        mav = dataclasses.replace(mav, **changes)
    except ConfigError as err:
        raise ConfigError(f"--{err.field.replace('_', '-')}", err.problem) from None
    if args.duration_s is not None and not args.duration_s > 0:
        raise ConfigError("--duration-s", "must be positive")
    waypoints = parse_waypoints(args.waypoints)
    if not 0.0 <= args.eval_rx_loss < 1.0:
        raise ConfigError("--eval-rx-loss", "must be in [0, 1)")
    return AgentOptions(
        agent=agent, swarm=swarm, goal_W=parse_floats(args.goal, 3, "--goal"), mavlink=mav,
        transport=transport_config(args, sets["transport"]), config=config, run_dir=Path(args.run_dir),
        seed=args.seed, T_W_V0=_pose(args.vio_origin, "--vio-origin"),
        T_W_L=_pose(args.local_origin, "--local-origin"), max_duration_s=args.duration_s,
        waypoints_W=waypoints, patrol=bool(args.patrol),
        rx_loss=args.eval_rx_loss,
    )


def main(args: argparse.Namespace) -> int:
    from agent.runtime import AgentRuntime

    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    runtime = AgentRuntime(options(args))

    def on_signal(*_):
        if runtime.stop.is_set():  # a second signal: leave now
            raise KeyboardInterrupt
        runtime.stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    print(f"covis agent {runtime.o.agent}: swarm {runtime.o.swarm}, goal {list(runtime.o.goal_W)}, "
          f"mavlink {runtime.o.mavlink.url}, record {runtime.o.run_dir}/{runtime.o.agent}.jsonl", flush=True)
    code = runtime.run()
    print(f"covis agent {runtime.o.agent}: finished ({runtime.core.mode.value})", flush=True)
    return code


if __name__ == "__main__":
    from launch_scripts.cli import main as cli_main

    sys.exit(cli_main(["agent", *sys.argv[1:]]))
