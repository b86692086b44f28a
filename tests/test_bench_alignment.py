"""`covis bench alignment --quick`: structure of the report (never its speed)."""

from __future__ import annotations

import argparse
import json

from launch_scripts import bench_alignment
from launch_scripts.bench_report import emit
from launch_scripts.cli import BENCHES


def test_quick_bench_reports_every_case_beside_scipy(capsys):
    assert BENCHES["alignment"][0] == "launch_scripts.bench_alignment"
    parser = argparse.ArgumentParser()
    bench_alignment.add_arguments(parser)
    report = bench_alignment.run(parser.parse_args(["--quick"]))
    solve = report.figures["solve"]
    assert set(solve) == {f"{n}x{k}_{layout}_{regime}" for _, n, layout, k in bench_alignment.CASES
                          for regime, _, _ in bench_alignment.REGIMES}
    for fig in solve.values():
        assert fig["ours_p50_ms"] > 0 and fig["scipy_ms"] > 0 and fig["iterations"] >= 1
        assert fig["speedup_ratio"] > 0
        assert fig["max_dxi"] < 1e-6  # the two solvers agree on every case
    for fig in report.figures["align"].values():
        assert fig["accepted_edges"] >= 1 and fig["fused"] > 0
    assert report.figures["matching_1000x1000"]["matches"] > 900
    emit(report, as_json=True)
    data = json.loads(capsys.readouterr().out)
    assert data["bench"] == "alignment" and "solve" in data
    assert "joint solve" in report.render()
