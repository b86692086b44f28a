"""``covis launch``: a world server and N agent processes, each its own OS process.

    covis launch --world room --agents N [--swarm S] [--duration-s 120] [--seed 0] [--px4]
                 [--run-dir DIR] [--config FILE] [--set agent.planner.k_perc=0 ...]

It starts ``covis sim`` (simulated PX4-like vehicles that fly on their VIO, one MAVLink
endpoint each) and one ``covis agent`` per vehicle with its goal, VIO origin and autopilot link
from the world, on free loopback ports (Zenoh TCP, MAVLink UDP), so several launches can run
side by side. It waits until every agent has landed (or exited) or ``--duration-s`` passes,
then stops everything in order (agents first, so they land, then the world), leaving no
orphan process even if the launcher itself is killed. Ctrl-C or SIGTERM stop the run the same
way. It prints a summary per agent and writes it, the records and a top-view plot into the
run folder.

``--secure`` runs the swarm as across machines, secured: it creates a swarm CA and member
certificates in the run folder (``covis certs``), starts a ``covis router`` with mutual TLS and
access control, and makes the world and every agent a TLS client of it.

``--px4`` attaches the agents to external PX4 SITL instances instead (instance i: offboard
link on UDP 14540+i, system id i+1, spawned at the world's start i) and makes the world read
their poses from the ground-station stream on UDP 14550.
"""

from __future__ import annotations

import argparse
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from launch_scripts.bench_report import emit
from launch_scripts.cli_common import parse_sets
from protocol.errors import ConfigError
from protocol.keys import validate_ident

# Agents run at a lower scheduling priority than the world server (and than PX4 SITL with
# --px4): the simulated physics and sensors must keep real time, so when one machine cannot
# serve everything it is the agents that fall behind (and record their missed deadlines), not
# the world. At equal priority, 8 agents on 2 cores starved the world server: in three 600 s
# soaks its frames fell up to 60-190 s behind the wall clock, so the agents flew on stale VIO
# and the soak did not measure a real-time flight. At niceness 5 it still fell behind in 3 of
# 3 runs of `covis bench swarm --agents 8` (maximum lag 1.2-4.4 s, 800-1,400 messages not sent),
# and the vehicles jumped with it (tracking error p95 0.75-1.04 m, two grazed a tree); at 10
# its maximum lag was 45-68 ms in 4 of 4 runs, no message unsent (one run still had 6 % of its
# frames late, over the 5 % that the server calls falling behind), tracking p95 0.41-0.54 m, at
# about the same planning rates. Positive niceness needs no privileges.
AGENT_NICENESS = 10
_WARM_UP_TIMEOUT_S = 300.0  # the launcher's wait for agent.warmup (see run)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default="room", help="world name (room, hallway, outdoor, sparse, wall)")
    parser.add_argument("--agents", type=int, default=2, help="number of agents (default 2)")
    parser.add_argument("--swarm", default=None, help="swarm name (default: one made up for this run)")
    parser.add_argument("--duration-s", type=float, default=120.0, help="stop after this long (default 120)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the world and of the agents (default 0)")
    parser.add_argument("--px4", action="store_true", help="fly external PX4 SITL instances (14540+i, 14550)")
    parser.add_argument("--secure", action="store_true",
                        help="mutual TLS and access control: certificates in the run folder, a covis router, "
                             "every process a client of it")
    parser.add_argument("--run-dir", default=None, help="run folder (default runs/<world>-<time>)")
    parser.add_argument("--config", metavar="FILE", help="covis TOML passed to every agent ([agent], [transport])")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override passed to the agents (agent.*, transport.*) or the world (sim.*)")
    parser.add_argument("--quiet", action="store_true", help="print only the summary")


@dataclass(frozen=True)
class Plan:
    """Everything the launcher decided before starting processes."""

    run_dir: Path
    swarm: str
    zenoh_endpoint: str
    mavlink_base: int
    sim_argv: list[str]
    agent_argv: dict[str, list[str]]
    router_argv: list[str] | None = None


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_base(n: int, tries: int = 200) -> int:
    """A base port such that UDP ports base..base+n-1 on 127.0.0.1 were all free a moment ago."""
    rng = np.random.default_rng()
    for _ in range(tries):
        base = int(rng.integers(20000, 60000 - n))
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError("no free range of UDP ports on 127.0.0.1")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "launch_scripts.cli", *args]


def make_plan(args: argparse.Namespace) -> Plan:
    from sim_world.world import SimConfig, World

    if args.agents < 1:
        raise ConfigError("--agents", "must be at least 1")
    if not args.duration_s > 0:
        raise ConfigError("--duration-s", "must be positive")
    sets = parse_sets(args.set, ("agent", "transport", "sim", "mavlink"))
    _validate_configs(args.config, sets)  # refuse a bad file or --set before starting any process
    made_up = f"run-{int(time.time()) % 100000:05d}-{np.random.default_rng().integers(1000)}"
    swarm = validate_ident(args.swarm or made_up, "--swarm")
    # A world given as a file (``--world path/to/mine.toml``) names the run folder by its stem.
    label = Path(args.world).stem if str(args.world).endswith(".toml") else args.world
    run_dir = Path(args.run_dir or f"runs/{label}-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    # The placements the world server will use (same world file, same seed).
    world = World(args.world, args.agents, seed=args.seed, config=SimConfig(render_depth=False))
    secure = getattr(args, "secure", False)
    zenoh = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_tcp_port()}"
    base = 14540 if args.px4 else free_udp_base(args.agents)
    common_sets = [f"{k}" for k in args.set if not k.startswith(("sim.", "mavlink."))]
    router_argv, links = None, {}
    if secure:
        certs = _issue_certificates(run_dir / "certs", swarm, list(world.agents))
        router_argv = _cli("router", "--listen", zenoh, *_tls(certs, "router"),
                           "--access-control", str(certs / "access_control.json5"))
        links = {name: ["--mode", "client", "--zenoh-connect", zenoh, *_tls(certs, name)]
                 for name in ("world", *world.agents)}
    sim_link = links.get("world", ["--zenoh-listen", zenoh])
    sim_argv = _cli("sim", "--world", args.world, "--agents", str(args.agents), "--swarm", swarm,
                    "--seed", str(args.seed), *sim_link, "--record-dir", str(run_dir),
                    "--vehicles", "px4" if args.px4 else "mavlink", "--duration-s", str(args.duration_s + 30))
    if not args.px4:
        sim_argv += ["--set", f"mavlink.offboard_remote_port_base={base}",
                     "--set", "mavlink.offboard_local_port_base=0", "--set", "mavlink.gcs_enabled=false"]
    for k, v in sets["sim"].items():
        sim_argv += ["--set", f"sim.{k}={v}"]
    for k, v in sets["mavlink"].items():
        sim_argv += ["--set", f"mavlink.{k}={v}"]
    agent_argv = {}
    # Every agent is fenced to the world's bounds (agent.agent_config.with_geofence).
    fence = ",".join(f"{v:.4f}" for v in (*world.env.spec.bounds_min_m, *world.env.spec.bounds_max_m))
    for i, a in enumerate(world.agents):
        T = world.initial_T_W_V(i)
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        start_z = float(world.starts[i][2])
        argv = _cli("agent", "--id", a, "--swarm", swarm, "--goal", ",".join(f"{g:.4f}" for g in world.goals[i]),
                    "--mavlink", f"udpin:127.0.0.1:{base + i}" if not args.px4 else f"udpin:0.0.0.0:{base + i}",
                    "--target-system", str(i + 1), *links.get(a, ["--zenoh-connect", zenoh,
                                                                   "--zenoh-listen", "tcp/127.0.0.1:0"]),
                    f"--vio-origin={T[0, 3]:.4f},{T[1, 3]:.4f},{T[2, 3]:.4f},{yaw:.6f}",
                    "--takeoff-altitude-m", f"{max(start_z - T[2, 3], 0.5):.3f}",
                    "--run-dir", str(run_dir), "--seed", str(args.seed * 1000 + i),
                    "--duration-s", str(args.duration_s), f"--geofence-m={fence}")
        if args.px4:
            argv += ["--vehicle-frame", "fixed", f"--local-origin={T[0, 3]:.4f},{T[1, 3]:.4f},{T[2, 3]:.4f},0"]
        if args.config:
            argv += ["--config", args.config]
        for item in common_sets:
            argv += ["--set", item]
        agent_argv[a] = argv
    return Plan(run_dir, swarm, zenoh, base, sim_argv, agent_argv, router_argv)


def _issue_certificates(out: Path, swarm: str, agents: list[str]) -> Path:
    """A swarm CA, member certificates and the router's access control, via ``covis certs``."""
    from launch_scripts.cli import main as cli_main

    code = cli_main(["certs", "--swarm", swarm, "--ids", ",".join(agents), "--out", str(out), "--force"])
    if code != 0:
        raise ConfigError("--secure", f"could not create certificates in {out}")
    return out


def _tls(certs: Path, name: str) -> list[str]:
    return ["--tls-ca", str(certs / "ca.pem"), "--tls-cert", str(certs / f"{name}.pem"),
            "--tls-key", str(certs / f"{name}.key")]


def _validate_configs(path: str | None, sets: dict[str, dict[str, str]]) -> None:
    """Load every config the children will load, so a bad one fails here, in one line."""
    from agent.agent_config import AgentConfig
    from protocol.config import load_config
    from protocol.zenoh_config import TransportConfig
    from sim_world.mavlink_endpoint import EndpointConfig
    from sim_world.world import SimConfig

    load_config(AgentConfig, path, section="agent", overrides=sets["agent"])
    load_config(TransportConfig, path, section="transport", overrides=sets["transport"])
    load_config(SimConfig, None, overrides=sets["sim"])
    load_config(EndpointConfig, None, overrides=sets["mavlink"])


def _wait_for_line(path: Path, text: str, timeout_s: float, proc) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


def run(plan: Plan, duration_s: float, *, quiet: bool = False, on_started=None, on_tick=None) -> dict:
    """Start the world and the agents, wait, stop them, and return the run's summary.

    ``on_started(group)`` runs once every process is started, ``on_tick(group, elapsed_s)`` every
    0.2 s while waiting (tests inject faults there).
    """
    from launch_scripts.process_group import ProcessGroup
    from launch_scripts.run_summary import summarize, write_outputs

    stop = {"flag": False}

    def on_signal(*_):
        stop["flag"] = True

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    group = ProcessGroup(plan.run_dir / "logs")
    say = (lambda *_: None) if quiet else (lambda msg: print(f"covis launch: {msg}", flush=True))
    try:
        if plan.router_argv is not None:
            router = group.start("router", plan.router_argv)
            if not _wait_for_line(group.children["router"].log_path, "covis router: running", 30.0, router.process):
                raise RuntimeError(f"the router did not start; see {group.children['router'].log_path}")
        # Fill numba's kernel cache in one process while the world starts, so that the agents
        # load the kernels instead of each compiling them (agent.warmup.main).
        primer = group.start("warmup", [sys.executable, "-m", "agent.warmup"])
        sim = group.start("sim", plan.sim_argv)
        if not _wait_for_line(group.children["sim"].log_path, "covis sim: running", 60.0, sim.process):
            raise RuntimeError(f"the world server did not start; see {group.children['sim'].log_path}")
        # Bounded: a warm-up that hangs must not hold the launch (the agents then compile for
        # themselves; a cold one took 17 s alone, 44 s beside the world server's start).
        give_up = time.monotonic() + _WARM_UP_TIMEOUT_S
        while primer.returncode() is None and not stop["flag"] and time.monotonic() < give_up:
            time.sleep(0.1)
        if primer.returncode() is None and not stop["flag"]:  # (on a stop signal the finally below ends it)
            group.stop(["warmup"], grace_s=1.0)
            say(f"the kernel warm-up did not finish; the agents compile for themselves (see {primer.log_path})")
        elif primer.returncode() != 0:  # the agents then compile for themselves
            say(f"the kernel warm-up failed (exit code {primer.returncode()}); see {primer.log_path}")
        say(f"world running (swarm {plan.swarm}, zenoh {plan.zenoh_endpoint}); starting {len(plan.agent_argv)} agents")
        for name, argv in plan.agent_argv.items():
            group.start(name, argv, niceness=AGENT_NICENESS)
        if on_started is not None:
            on_started(group)
        t0 = time.monotonic()
        agents = list(plan.agent_argv)
        while not stop["flag"] and time.monotonic() - t0 < duration_s + 20.0:
            if all(group.children[a].returncode() is not None for a in agents):
                break
            if group.children["sim"].returncode() is not None:
                say("the world server stopped")
                break
            if on_tick is not None:
                on_tick(group, time.monotonic() - t0)
            time.sleep(0.2)
        say("stopping" + (" (signal)" if stop["flag"] else ""))
        group.stop(agents, grace_s=20.0)  # agents land first
        group.stop(["sim"], grace_s=10.0)
        if plan.router_argv is not None:
            group.stop(["router"], grace_s=5.0)
    finally:
        group.stop(grace_s=5.0)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    summary = summarize(plan.run_dir)
    summary["exit_codes"] = {n: c.returncode() for n, c in group.children.items()}
    plot = write_outputs(plan.run_dir, summary)
    summary["topview_png"] = None if plot is None else str(plot)
    return summary


def main(args: argparse.Namespace) -> int:
    from launch_scripts.bench_report import BenchReport
    from launch_scripts.run_summary import summary_table

    plan = make_plan(args)
    summary = run(plan, args.duration_s, quiet=args.quiet)
    emit(BenchReport("launch", [summary_table(summary)]), as_json=False)
    print(f"covis launch: run folder {plan.run_dir}" +
          (f", top view {summary['topview_png']}" if summary.get("topview_png") else ""), flush=True)
    return 0 if all(a["reached_goal"] for a in summary["agents"]) else 1
