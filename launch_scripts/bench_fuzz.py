"""``covis bench fuzz``: hostile input for the wire decoder and the config loaders.

    covis bench fuzz [--inputs 1000000] [--config-inputs 20000] [--target decoder|config|all]
                     [--seed 1] [--differential-every 10] [--quick] [--json]

Targets (``TARGETS``):

* ``decoder``: ``--inputs`` byte strings from :func:`protocol.fuzzing.fuzz_inputs` (random
  bytes, byte- and msgpack-level mutations of valid encodings of every kind, crafted hostile
  msgpack) through :func:`protocol.codec.decode`. A crash is any exception other than a
  :class:`~protocol.errors.ProtocolError`, a ProtocolError from the decoder's last-resort
  wrapper (an internal error), or a decoded message that does not survive another round
  trip. Every ``--differential-every``-th input is also decoded by the reference path
  (``full_validation=True``); a different outcome counts as a crash too. Baseline: the same
  inputs through ``msgpack.unpackb`` alone.
* ``config``: ``--config-inputs`` TOML documents per config class
  (:func:`protocol.config_fuzzing.config_fuzz_inputs`, from each class's defaults) through
  :func:`protocol.config.loads_config`: only a config or a ConfigError may come out, and a
  loaded config must survive ``config_to_dict`` / ``config_from_dict``. Baseline: the same
  texts through ``tomllib.loads`` alone.
* ``mavlink``: ``--mavlink-inputs`` datagrams per end of the offboard link (the simulated
  vehicle and the agent's client) from :class:`agent.mavlink_fuzz.MavlinkFuzzer`, with a few
  genuine ones mixed in; see :mod:`launch_scripts.fuzz_mavlink` for what counts as a crash.
  Baseline: the same datagrams through the MAVLink framing alone.

The report gives inputs per second, outcomes per error class, the crashes (must be 0) and
the first crashing inputs (seed and index, so they can be reproduced).
"""

from __future__ import annotations

import argparse
import collections
import importlib
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from launch_scripts.bench_report import BenchReport, Table
from protocol.codec import decode, encode
from protocol.config import config_from_dict, config_to_dict, loads_config
from protocol.config_fuzzing import config_fuzz_inputs
from protocol.errors import ConfigError, ProtocolError
from protocol.fuzzing import fuzz_inputs, seed_corpus

DEFAULT_INPUTS = 1_000_000
DEFAULT_CONFIG_INPUTS = 20_000
DEFAULT_MAVLINK_INPUTS = 100_000
MAX_SAMPLES = 5  # crashing inputs kept for the report

# The real config classes users write: (module, class).
CONFIG_CLASSES = (
    ("protocol.zenoh_config", "TransportConfig"),
    ("protocol.codec", "DecodeLimits"),
    ("agent.agent_config", "AgentConfig"),
    ("sim_world.world", "SimConfig"),
    ("sim_world.mavlink_endpoint", "EndpointConfig"),
)


@dataclass
class FuzzResult:
    """What one target made of its inputs."""

    target: str
    inputs: int = 0
    elapsed_s: float = 0.0
    baseline_s: float = 0.0
    outcomes: collections.Counter = field(default_factory=collections.Counter)
    crashes: int = 0
    samples: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def crash(self, text: str) -> None:
        self.crashes += 1
        if len(self.samples) < MAX_SAMPLES:
            self.samples.append(text[:300])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="a few thousand inputs (for tests)")
    parser.add_argument("--inputs", type=int, default=DEFAULT_INPUTS,
                        help=f"decoder inputs (default {DEFAULT_INPUTS:,})")
    parser.add_argument("--config-inputs", type=int, default=DEFAULT_CONFIG_INPUTS,
                        help=f"TOML documents per config class (default {DEFAULT_CONFIG_INPUTS:,})")
    parser.add_argument("--mavlink-inputs", type=int, default=DEFAULT_MAVLINK_INPUTS,
                        help=f"datagrams per MAVLink end (default {DEFAULT_MAVLINK_INPUTS:,})")
    parser.add_argument("--target", choices=(*TARGETS, "all"), default="all", help="what to fuzz (default all)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the input generators (default 1)")
    parser.add_argument("--differential-every", type=int, default=10, metavar="K",
                        help="decode every K-th input by the reference path too (0: never; default 10)")


# --- the decoder --------------------------------------------------------------------------


def fuzz_decoder(n: int, seed: int, differential_every: int) -> FuzzResult:
    rng = np.random.default_rng(seed)
    corpus = seed_corpus(rng, per_kind=4, max_features=40)
    result = FuzzResult("decoder")
    chunk = 20_000  # generate, then time the decoder alone over the chunk
    index = 0
    while index < n:
        batch = list(fuzz_inputs(rng, min(chunk, n - index), corpus))
        t0 = time.perf_counter()
        outcomes = [_decode_outcome(data) for data in batch]
        result.elapsed_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        for data in batch:
            try:
                msgpack.unpackb(data, raw=False, strict_map_key=False)
            except Exception:  # the baseline only parses; it refuses most inputs
                pass
        result.baseline_s += time.perf_counter() - t0
        for i, (data, (label, value)) in enumerate(zip(batch, outcomes, strict=True)):
            where = f"seed {seed} input {index + i}: {data[:48].hex()}"
            _judge_decode(result, label, value, data, where)
            if differential_every and (index + i) % differential_every == 0:
                result.extra["differential_checked"] = result.extra.get("differential_checked", 0) + 1
                if _decode_outcome(data, full=True)[:1] != (label,) or not _same(value, _decode_outcome(data, True)):
                    result.crash(f"fast and reference paths differ ({where})")
        index += len(batch)
    result.inputs = index
    return result


def _decode_outcome(data: bytes, full: bool = False) -> tuple[str, Any]:
    try:
        return "valid", decode(data, full_validation=full)
    except ProtocolError as err:
        return type(err).__name__, err
    except Exception as err:  # the contract says this never happens
        return "crash", err


def _judge_decode(result: FuzzResult, label: str, value: Any, data: bytes, where: str) -> None:
    result.outcomes[label] += 1
    if label == "crash":
        result.crash(f"{type(value).__name__}: {value} ({where})")
    elif label == "valid":
        try:
            if decode(encode(value)) != value:
                result.crash(f"round trip changed the message ({where})")
        except Exception as err:
            result.crash(f"round trip raised {type(err).__name__}: {err} ({where})")
    elif "internal decoder error" in value.problem:
        result.crash(f"{value} ({where})")


def _same(a: Any, b: tuple[str, Any]) -> bool:
    if b[0] == "valid":
        return a == b[1]
    return str(a) == str(b[1])


# --- the config loaders ---------------------------------------------------------------------


def fuzz_configs(n_per_class: int, seed: int) -> FuzzResult:
    result = FuzzResult("config")
    rng = np.random.default_rng(seed)
    classes = []
    for module, name in CONFIG_CLASSES:
        try:
            classes.append(getattr(importlib.import_module(module), name))
        except (ImportError, AttributeError) as err:  # a subsystem missing from this build
            result.extra.setdefault("skipped", []).append(f"{module}.{name}: {err}")
    for cls in classes:
        base = config_to_dict(cls())
        texts = list(config_fuzz_inputs(rng, base, n_per_class))
        t0 = time.perf_counter()
        outcomes = [_load_outcome(cls, text) for text in texts]
        result.elapsed_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        for text in texts:
            try:
                tomllib.loads(text)
            except tomllib.TOMLDecodeError:
                pass
        result.baseline_s += time.perf_counter() - t0
        for i, (text, (label, value)) in enumerate(zip(texts, outcomes, strict=True)):
            result.outcomes[label] += 1
            where = f"{cls.__name__}, seed {seed} input {i}: {text[:60]!r}"
            if label == "crash":
                result.crash(f"{type(value).__name__}: {value} ({where})")
            elif label == "valid":
                try:
                    if config_from_dict(cls, config_to_dict(value)) != value:
                        result.crash(f"round trip changed the config ({where})")
                except Exception as err:
                    result.crash(f"round trip raised {type(err).__name__}: {err} ({where})")
        result.inputs += len(texts)
    result.extra["classes"] = [c.__name__ for c in classes]
    return result


def _load_outcome(cls: type, text: str) -> tuple[str, Any]:
    try:
        return "valid", loads_config(cls, text, source="fuzz.toml")
    except ConfigError as err:
        return "ConfigError", err
    except Exception as err:
        return "crash", err


# --- report ---------------------------------------------------------------------------------

TARGETS: dict[str, Callable[[argparse.Namespace], FuzzResult]] = {
    "decoder": lambda a: fuzz_decoder(a.inputs, a.seed, a.differential_every),
    "config": lambda a: fuzz_configs(a.config_inputs, a.seed),
    "mavlink": lambda a: _fuzz_mavlink(a),
}


def _fuzz_mavlink(args: argparse.Namespace) -> FuzzResult:
    from launch_scripts.fuzz_mavlink import fuzz_mavlink

    result = FuzzResult("mavlink")
    fuzz_mavlink(min(args.mavlink_inputs, 2000) if args.quick else args.mavlink_inputs, args.seed, result)
    return result


def run(args: argparse.Namespace) -> BenchReport:
    if args.quick:
        args.inputs, args.config_inputs = min(args.inputs, 3000), min(args.config_inputs, 200)
    for flag, value in (("--inputs", args.inputs), ("--config-inputs", args.config_inputs),
                        ("--mavlink-inputs", args.mavlink_inputs)):
        if value < 1:
            raise ConfigError(flag, f"must be at least 1, got {value}")
    if args.differential_every < 0:
        raise ConfigError("--differential-every", "must be >= 0")
    targets = list(TARGETS) if args.target == "all" else [args.target]
    report = BenchReport("fuzz")
    summary = Table("Fuzzing: hostile inputs, one process", ["target", "inputs", "inputs/s", "baseline inputs/s",
                                                            "time vs baseline", "valid", "rejected", "crashes"])
    outcomes = Table("Outcomes per error class", ["target", "outcome", "count", "share"])
    for name in targets:
        r = TARGETS[name](args)
        rate = r.inputs / r.elapsed_s if r.elapsed_s else float("nan")
        base_rate = r.inputs / r.baseline_s if r.baseline_s else float("nan")
        valid = r.outcomes.get("valid", 0)
        rejected = r.inputs - valid - r.outcomes.get("crash", 0)
        summary.add(name, r.inputs, rate, base_rate, r.elapsed_s / r.baseline_s if r.baseline_s else float("nan"),
                    valid, rejected, r.crashes)
        for label, count in sorted(r.outcomes.items(), key=lambda kv: -kv[1]):
            outcomes.add(name, label, count, count / r.inputs)
        report.figures[name] = {"inputs": r.inputs, "rate_per_s": rate, "baseline_rate_per_s": base_rate,
                                "time_vs_baseline_ratio": r.elapsed_s / r.baseline_s if r.baseline_s else None,
                                "elapsed_s": r.elapsed_s, "outcomes": dict(r.outcomes), "crashes": r.crashes,
                                "crash_samples": r.samples, **r.extra}
        for sample in r.samples:
            report.notes.append(f"CRASH in {name}: {sample}")
    report.tables += [summary, outcomes]
    report.figures["crashes"] = sum(report.figures[t]["crashes"] for t in targets)
    report.figures["seed"] = args.seed
    report.notes.append("baselines: msgpack.unpackb (decoder), tomllib.loads (config) and MAVLink framing alone "
                        "(mavlink) over the same inputs; generation time is not counted")
    if "decoder" in targets:
        report.notes.append(f"decoder: every {args.differential_every or 'no'}-th input also decoded by the reference "
                            "path (full_validation=True); a different outcome is a crash")
    return report
