"""`covis bench mavlink --quick` runs and reports the figures it promises (structure, not speed)."""

from __future__ import annotations

import argparse
import json

import pytest

from launch_scripts import bench_mavlink
from launch_scripts.bench_report import emit
from protocol.errors import ConfigError

pytestmark = [pytest.mark.network, pytest.mark.slow]


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_mavlink.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_quick_bench_reports_rate_jitter_baseline_and_vehicle_rate(capsys):
    report = bench_mavlink.run(_args("--quick", "--conditions", "idle"))
    fig = report.figures
    idle = fig["idle"]
    assert idle["rate_hz"] > 0 and idle["vehicle_rx_hz"] > 0
    for key in ("p50_ms", "p99_ms", "max_ms", "n"):
        assert key in idle["interval"] and key in idle["bare_interval"]
    assert idle["interval"]["p50_ms"] <= idle["interval"]["p99_ms"] <= idle["interval"]["max_ms"]
    assert idle["p99_vs_bare_ratio"] > 0 and idle["mean_vs_ideal_ratio"] > 0
    proc = fig["vehicle_processing"]
    assert proc["accepted_setpoints"] > 0 and proc["rate_msg_per_s"] > 0 and proc["vs_bare_ratio"] > 0
    emit(report, as_json=True)
    out = json.loads(capsys.readouterr().out)
    assert out["bench"] == "mavlink" and "idle" in out
    emit(report, as_json=False)
    text = capsys.readouterr().out
    assert "setpoint stream" in text and "vehicle-side processing" in text


def test_unknown_condition_is_a_config_error():
    with pytest.raises(ConfigError, match="--conditions"):
        bench_mavlink.run(_args("--quick", "--conditions", "nope"))
