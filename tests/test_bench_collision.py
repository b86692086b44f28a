"""`covis bench collision --quick`: structure of the report and equal verdicts (never its speed)."""

from __future__ import annotations

import argparse
import json

import numpy as np

import agent.collision as col
from launch_scripts import bench_collision
from launch_scripts.bench_report import emit
from launch_scripts.cli import BENCHES


def test_quick_bench_reports_both_paths_and_equal_results(capsys):
    assert BENCHES["collision"][0] == "launch_scripts.bench_collision"
    use_kernels = col.USE_KERNELS
    parser = argparse.ArgumentParser()
    bench_collision.add_arguments(parser)
    report = bench_collision.run(parser.parse_args(["--quick"]))
    assert col.USE_KERNELS == use_kernels  # the bench leaves the switch as it found it
    assert report.name == "collision"
    scenes = report.figures["scenes"]
    assert set(scenes) == {key for key, _ in bench_collision.SCENES}
    for scene in scenes.values():
        # Both scenes exercise both public checks and every inner function.
        assert set(scene) == set(bench_collision.FUNCTIONS)
        for name, fig in scene.items():
            assert 1 <= fig["calls"] <= report.figures["calls_limit"]
            assert fig["p50_ms"] > 0 and fig["numpy_p50_ms"] > 0 and fig["speedup_ratio"] > 0
            assert fig["sum_ms"] >= fig["p50_ms"] and fig["numpy_sum_ms"] >= fig["numpy_p50_ms"]
            assert fig["results_equal"] and fig["mismatched_calls"] == 0, name
            assert fig["has_kernel"] == (name not in bench_collision.NO_KERNEL)
    assert report.figures["results_equal"]
    assert report.figures["warm_up_s"] >= 0
    emit(report, as_json=True)
    data = json.loads(capsys.readouterr().out)
    assert data["bench"] == "collision" and data["results_equal"] is True and "scenes" in data
    text = report.render()
    assert "kernels p50 ms" in text and "numpy p50 ms" in text and "identical results" in text


def test_same_result_is_exact():
    a = (np.array([True, False]), np.array([1.0, np.nan]))
    assert bench_collision.same_result(a, (a[0].copy(), a[1].copy()))
    assert not bench_collision.same_result(a, (a[0], np.array([1.0 + 1e-15, np.nan])))
    assert not bench_collision.same_result(a, (a[0].astype(float), a[1]))
    assert not bench_collision.same_result(np.zeros(2), np.zeros(3))
