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
        assert fig["visible_per_pose_mean"] > 0 and 1 <= fig["checked_candidates_mean"] <= 100
        assert set(fig["stages_p50_ms"]) == {f"{k}_ms" for k in bench_planner.STAGES}
        assert all(v > 0 for v in fig["stages_p50_ms"].values())
    assert report.figures["cold_start_s"] >= 0
    emit(report, as_json=True)
    out = json.loads(capsys.readouterr().out)
    assert out["bench"] == "planner" and "sizes" in out
    emit(report, as_json=False)
    text = capsys.readouterr().out
    assert "reference p50 ms" in text and "where the step's time goes" in text
