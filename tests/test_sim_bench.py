"""`covis bench sim --quick`: the report's structure (no timing assertions)."""

from __future__ import annotations

import argparse
import json

from launch_scripts import bench_sim
from launch_scripts.bench_report import emit


def test_quick_bench_report_structure(capsys):
    parser = argparse.ArgumentParser()
    bench_sim.add_arguments(parser)
    report = bench_sim.run(parser.parse_args(["--quick", "--repeats", "2", "--landmarks", "2000"]))
    assert report.name == "sim"
    sizes = report.figures["sizes"]
    assert set(sizes) == {"2", "8"}
    for fig in sizes.values():
        for key in ("frame_p50_ms", "frame_p95_ms", "visibility_p50_ms", "depth_p50_ms", "per_vehicle_loop_p50_ms",
                    "speedup_ratio", "budget_ratio", "naive_visibility_ms", "naive_speedup_ratio"):
            assert fig[key] > 0, key
        assert fig["naive_equal"]  # the vectorised visibility agrees with the naive loop
        assert fig["visible_per_vehicle_mean"] > 50 and fig["features_per_message_mean"] > 50
    assert isinstance(report.figures["realtime_target_met"], bool)
    emit(report, as_json=True)
    out = json.loads(capsys.readouterr().out)
    assert out["bench"] == "sim" and out["landmarks"] == 2000
    emit(report, as_json=False)
    assert "per-vehicle loop p50 ms" in capsys.readouterr().out
