"""``covis demo``: the README's main command, a two-agent flight in the ``room`` world.

It is ``covis launch --world room --agents 2`` with the defaults: a world server and two agent
processes over Zenoh on loopback, each flying a simulated PX4-like vehicle through MAVLink,
around the room's central block to the far side (about a minute). It ends with the summary
table and the path of the top-view plot; everything is in ``runs/demo-<time>/``.
"""

from __future__ import annotations

import argparse
import time

from launch_scripts import cmd_launch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default="room", help="world (default room)")
    parser.add_argument("--agents", type=int, default=2, help="number of agents (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--duration-s", type=float, default=120.0, help="give up after this long (default 120)")
    parser.add_argument("--run-dir", default=None, help="run folder (default runs/demo-<time>)")


def main(args: argparse.Namespace) -> int:
    launch_args = argparse.Namespace(
        world=args.world, agents=args.agents, swarm=None, duration_s=args.duration_s, seed=args.seed, px4=False,
        run_dir=args.run_dir or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}", config=None, set=[], quiet=False,
        secure=False,
    )
    print(f"covis demo: {args.agents} agents in the {args.world} world; each agent, the world server and their "
          "MAVLink links are separate processes talking over Zenoh and UDP on this machine", flush=True)
    return cmd_launch.main(launch_args)
