"""`covis bench alignment --quick`: structure of the report (never its speed)."""

from __future__ import annotations

import argparse
import json

from launch_scripts import bench_alignment
from launch_scripts.bench_report import emit
from launch_scripts.cli import BENCHES


def test_quick_bench_reports_every_case_beside_its_baselines(capsys):
    assert BENCHES["alignment"][0] == "launch_scripts.bench_alignment"
    parser = argparse.ArgumentParser()
    bench_alignment.add_arguments(parser)
    report = bench_alignment.run(parser.parse_args(["--quick"]))
    regimes = [regime for regime, _, _ in bench_alignment.REGIMES]
    solve = report.figures["solve"]
    assert set(solve) == {f"{n}x{k}_{layout}_{regime}" for _, n, layout, k in bench_alignment.CASES
                          for regime in regimes}
    for fig in solve.values():
        assert fig["ours_p50_ms"] > 0 and fig["scipy_ms"] > 0 and fig["numpy_p50_ms"] > 0 and fig["iterations"] >= 1
        assert fig["speedup_ratio"] > 0 and fig["vs_numpy_ratio"] > 0
        assert fig["max_dxi"] < 1e-6  # the two solvers agree on every case
    swarm = report.figures["swarm"]
    assert set(swarm) == {f"{n}x{bench_alignment.SWARM_FEATURES}_{regime}" for n in bench_alignment.SWARMS
                          for regime in regimes}
    for key, fig in swarm.items():
        assert fig["baseline_p50_ms"] > 0 and fig["vs_baseline_ratio"] > 0 and fig["ungated_compiled_p50_ms"] > 0
        assert fig["accepted_edges"] >= 1 and fig["fused"] > 0
        assert fig["max_dxi_vs_baseline"] < 1e-6  # gating changes the cost, not the answer
        if key.startswith("8x"):
            assert fig["pairs"] == 28 and fig["accepted_edges"] < fig["pairs"]  # most pairs are not covisible
            assert 0 < fig["candidate_percent"] < 25
    for fig in report.figures["align"].values():
        assert fig["accepted_edges"] >= 1 and fig["fused"] > 0 and fig["baseline_p50_ms"] > 0
    assert report.figures["matching_1000x1000"]["matches"] > 900
    assert report.figures["jit"]["warm_up_s"] >= 0 and report.figures["jit"]["fresh_compile_s"] is None
    emit(report, as_json=True)
    data = json.loads(capsys.readouterr().out)
    assert data["bench"] == "alignment" and "solve" in data and "swarm" in data
    text = report.render()
    assert "joint solve" in text and "swarm maps" in text and "JIT cold start" in text
