"""The ``covis`` command.

Subcommands live in their own modules and are imported only when used, so ``covis --help``
is instant and one broken subsystem cannot take the whole CLI down. A command module provides
``add_arguments(parser)`` and ``main(args) -> int | None``; a benchmark or evaluation module
provides ``add_arguments(parser)`` and ``run(args) -> BenchReport`` (see ``bench_report``).

Bad input (flags, config files) ends in one ``covis: error: ...`` line and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from protocol.errors import InputError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("launch_scripts.cmd_demo", "fly the two-agent demo swarm in the room world"),
    "launch": ("launch_scripts.cmd_launch", "start a world server and N agent processes"),
    "agent": ("launch_scripts.cmd_agent", "run one UAV agent process"),
    "sim": ("launch_scripts.cmd_sim", "run the simulated world server"),
    "router": ("launch_scripts.cmd_router", "run a Zenoh router for agents on several machines"),
    "certs": ("launch_scripts.cmd_certs", "create a swarm CA and per-agent TLS certificates"),
    "eval": ("", "reproduce and extend the paper's experiments (see `covis eval --help`)"),
    "bench": ("", "performance benchmarks (see `covis bench --help`)"),
}

BENCHES: dict[str, tuple[str, str]] = {
    "protocol": ("launch_scripts.bench_protocol", "codec and Zenoh delivery latency"),
    "planner": ("launch_scripts.bench_planner", "planning-step time vs a reference"),
    "alignment": ("launch_scripts.bench_alignment", "alignment solve vs scipy least_squares"),
    "collision": ("launch_scripts.bench_collision", "collision checks per call: kernels vs numpy"),
    "sim": ("launch_scripts.bench_sim", "camera-frame time of the simulated world"),
    "mavlink": ("launch_scripts.bench_mavlink", "setpoint rate and jitter over MAVLink"),
    "swarm": ("launch_scripts.bench_swarm", "plan-loop rate and deadlines for 2/4/8 agents"),
    "soak": ("launch_scripts.bench_soak", "long run: memory, message errors, deadlines"),
    "fuzz": ("launch_scripts.bench_fuzz", "fuzz the decoder and the MAVLink endpoints"),
}

EVALS: dict[str, tuple[str, str]] = {
    "alignment": ("launch_scripts.eval_alignment", "Table II: inter-agent separation error"),
    "planning": ("launch_scripts.eval_planning", "Table III: perception-aware vs agnostic"),
    "sharing": ("launch_scripts.eval_sharing", "Fig. 5: map sharing in the sparse world"),
    "rewards": ("launch_scripts.eval_rewards", "Fig. 4: reward terms of one planning step"),
    "latency": ("launch_scripts.eval_latency", "the swarm under network delay and loss"),
}


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are a single line on stderr and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _listing(table: dict[str, tuple[str, str]]) -> str:
    width = max(len(k) for k in table)
    return "\n".join(f"  {name:<{width}}  {text}" for name, (_, text) in table.items())


def _load(module_name: str, what: str):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name == module_name:
            raise InputError(what, "is not available in this build") from None
        raise


def _dispatch_group(group: str, table: dict[str, tuple[str, str]], argv: list[str]) -> int:
    parser = OneLineParser(
        prog=f"covis {group}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"{group} names:\n{_listing(table)}",
    )
    parser.add_argument("name", choices=sorted(table), metavar="NAME")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    ns = parser.parse_args(argv)
    module = _load(table[ns.name][0], f"{group} {ns.name}")
    sub = OneLineParser(prog=f"covis {group} {ns.name}", description=table[ns.name][1])
    if group == "bench":
        sub.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    module.add_arguments(sub)
    args = sub.parse_args(ns.rest)
    from launch_scripts.bench_report import emit

    report = module.run(args)
    emit(report, as_json=getattr(args, "json", False))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = OneLineParser(
        prog="covis",
        description="Decentralized, perception-aware trajectory planning for teams of UAVs.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"commands:\n{_listing(COMMANDS)}\n\nRun `covis COMMAND --help` for a command's flags.",
    )
    parser.add_argument("command", choices=list(COMMANDS), metavar="COMMAND", help="see below")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    if not argv:
        parser.print_help()
        return 2
    ns = parser.parse_args(argv)
    try:
        if ns.command in ("bench", "eval"):
            table = BENCHES if ns.command == "bench" else EVALS
            return _dispatch_group(ns.command, table, ns.rest)
        module = _load(COMMANDS[ns.command][0], ns.command)
        sub = OneLineParser(prog=f"covis {ns.command}", description=COMMANDS[ns.command][1])
        module.add_arguments(sub)
        args = sub.parse_args(ns.rest)
        return int(module.main(args) or 0)
    except InputError as err:
        print(f"covis: error: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, PermissionError, IsADirectoryError) as err:
        print(f"covis: error: {err.filename}: {err.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
