"""`covis bench planner --quick`: structure of the report (no timing assertions)."""

from __future__ import annotations

import argparse
import json

from launch_scripts import bench_planner
from launch_scripts.bench_report import emit


def test_quick_bench_report_structure(capsys):
    parser = argparse.ArgumentParser()
    bench_planner.add_arguments(parser)
    args = parser.parse_args(["--quick"])
    report = bench_planner.run(args)
    assert report.name == "planner"
    sizes = report.figures["sizes"]
    assert set(sizes) == {"500", "2000"}
    for fig in sizes.values():
        for key in ("p50_ms", "p95_ms", "per_candidate_p50_us", "reference_p50_ms", "speedup_ratio"):
            assert fig[key] > 0
        assert fig["counts_equal"] and fig["max_relative_lambda_difference"] < 1e-9
        assert fig["visible_per_pose_mean"] > 0
    assert report.figures["cold_start_s"] >= 0
    emit(report, as_json=True)
    out = json.loads(capsys.readouterr().out)
    assert out["bench"] == "planner" and "sizes" in out
    emit(report, as_json=False)
    assert "reference p50 ms" in capsys.readouterr().out
