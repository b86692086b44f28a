"""``covis bench fuzz --quick`` and the config fuzzer's building blocks."""

from __future__ import annotations

import argparse
import json
import tomllib

import numpy as np
import pytest

from launch_scripts import bench_fuzz
from launch_scripts.bench_report import emit
from protocol.config import config_to_dict, loads_config
from protocol.config_fuzzing import config_fuzz_inputs, mutate_table, toml_dumps
from protocol.errors import ConfigError
from protocol.zenoh_config import TransportConfig


def quick_args(*extra):
    parser = argparse.ArgumentParser()
    bench_fuzz.add_arguments(parser)
    return parser.parse_args(["--quick", *extra])


def test_quick_run_reports_every_target_without_crashes(capsys):
    report = bench_fuzz.run(quick_args())
    emit(report, as_json=True)
    figures = json.loads(capsys.readouterr().out)
    assert figures["bench"] == "fuzz" and figures["crashes"] == 0
    for target in bench_fuzz.TARGETS:
        f = figures[target]
        assert f["crashes"] == 0 and f["crash_samples"] == []
        assert sum(f["outcomes"].values()) == f["inputs"] > 0
        assert f["rate_per_s"] > 0 and f["baseline_rate_per_s"] > 0 and f["time_vs_baseline_ratio"] > 0
        assert f["outcomes"].get("valid", 0) > 0 and len(f["outcomes"]) >= 2  # both accepted and refused inputs
    assert figures["decoder"]["differential_checked"] == figures["decoder"]["inputs"] // 10
    assert {"DecodeError", "SchemaError", "ValidationError"} <= set(figures["decoder"]["outcomes"])
    assert "TransportConfig" in figures["config"]["classes"]
    emit(report, as_json=False)
    text = capsys.readouterr().out
    assert "inputs/s" in text and "Outcomes per error class" in text


def test_a_crash_is_counted_and_sampled(monkeypatch):
    def broken(data, limits=None, *, full_validation=False):
        raise KeyError("a bug")

    monkeypatch.setattr(bench_fuzz, "decode", broken)
    result = bench_fuzz.fuzz_decoder(50, seed=3, differential_every=0)
    assert result.crashes == 50 and len(result.samples) == bench_fuzz.MAX_SAMPLES
    assert "KeyError" in result.samples[0] and "seed 3 input 0" in result.samples[0]


def test_defaults_written_as_toml_load_back_equal():
    for module, name in bench_fuzz.CONFIG_CLASSES:
        cls = getattr(__import__(module, fromlist=[name]), name)
        text = toml_dumps(config_to_dict(cls()))
        assert loads_config(cls, text) == cls()
    data = {"a": 1.5, "b": [1, "x", {"c": float("inf")}], "t": {"k": -0.0, "s": "q\"\n\u00e9"}}
    loaded = tomllib.loads(toml_dumps(data))
    assert loaded["a"] == 1.5 and loaded["b"][2]["c"] == float("inf") and loaded["t"]["s"] == "q\"\n\u00e9"


def test_config_inputs_are_reproducible_and_mostly_different(rng):
    base = config_to_dict(TransportConfig())
    a = list(config_fuzz_inputs(np.random.default_rng(5), base, 200))
    assert a == list(config_fuzz_inputs(np.random.default_rng(5), base, 200))
    assert len(set(a)) > 150
    mutated = [mutate_table(base, rng) for _ in range(100)]
    assert sum(m != base for m in mutated) > 80 and base == config_to_dict(TransportConfig())  # base untouched


def test_loads_config_names_the_source_and_field():
    with pytest.raises(ConfigError) as info:
        loads_config(TransportConfig, "lease_ms = [", source="swarm.toml")
    assert info.value.field == "swarm.toml" and "not valid TOML" in info.value.problem
    with pytest.raises(ConfigError) as info:
        loads_config(TransportConfig, "[transport]\nlease_ms = 1\n", section="transport")
    assert info.value.field == "transport.lease_ms"
