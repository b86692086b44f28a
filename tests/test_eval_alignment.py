"""covis eval alignment (Table II): the quick run's outputs, and alignment reducing the separation error."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from launch_scripts.cli import main as cli_main
from launch_scripts.eval_alignment import AXES, HOVER_STARTS, HoverTask, add_arguments, make_tasks, summarize
from protocol.errors import ConfigError


@pytest.mark.slow
def test_quick_run_alignment_removes_most_of_the_separation_error(tmp_path):
    assert cli_main(["eval", "alignment", "--quick", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["eval"] == "alignment" and len(doc["runs"]) == 2 and not doc["failures"]
    old = next(r for r in doc["runs"] if not r["aligned"])
    new = next(r for r in doc["runs"] if r["aligned"])
    # Without alignment the 0.5 m drift along x (the separation axis) shows in full in d(t).
    assert old["rmse_m"] == pytest.approx(0.5, abs=0.05) and old["alignments"] == 0
    assert new["rmse_m"] < 0.5 * old["rmse_m"] and new["alignments"] > 0.8 * new["comm_steps"]
    assert abs(new["true_separation_end_m"] - 0.6) < 0.05  # the drifted vehicle was brought back
    s = doc["summary"]["table2.X"]
    assert s["reduction_pct"] == pytest.approx(100 * (1 - new["rmse_m"] / old["rmse_m"]))
    md = (tmp_path / "results.md").read_text()
    assert "Table II" in md and (tmp_path / "separation-error.png").stat().st_size > 1000


def _args(argv):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(argv)


def test_tasks_cover_table2_and_both_sweeps_without_duplicates():
    tasks = make_tasks(_args(["--runs", "2"]))
    keys = [t.key for t in tasks]
    assert len(keys) == 2 * len(set(keys))  # two seeds of each distinct setting
    for axis in AXES:
        assert (axis, 0.5, 0.0, False) in keys and (axis, 0.5, 0.0, True) in keys
    assert {(d, a) for ax, d, o, a in keys if ax == "X" and o == 0.0} >= {(d, a) for d in (0.1, 2.0) for a in (0, 1)}
    assert {o for ax, d, o, a in keys if a and d == 0.5 and ax == "X"} == {0.0, 0.1, 0.2, 0.3, 0.5}
    assert all(t.window_s == 30.0 and t.t_inject_s == 2.0 for t in tasks)
    assert HOVER_STARTS[1][0] - HOVER_STARTS[0][0] == pytest.approx(0.6)
    with pytest.raises(ConfigError, match="--drifts-m"):
        make_tasks(_args(["--drifts-m", "3.5"]))


def _fake(axis, drift, outliers, aligned, rmse, seed=0):
    t = HoverTask(axis, drift, outliers, aligned, seed)
    return {"axis": t.axis, "drift_m": drift, "outliers": outliers, "aligned": aligned, "seed": seed,
            "rmse_m": rmse, "rmse_vector_m": rmse, "rmse_last20_m": rmse, "recovery_s": 0.2,
            "abs_error_end_m": [0.1, 0.1], "alignments": 10, "comm_steps": 10}


def test_summary_reduction_and_goal_verdict():
    runs = [_fake("X", 0.5, 0.0, False, 0.5), _fake("X", 0.5, 0.0, True, 0.02),
            _fake("Y", 0.5, 0.0, False, 0.2), _fake("Y", 0.5, 0.0, True, 0.05)]
    report = summarize(runs, None)
    assert report.figures["table2.X"]["reduction_pct"] == pytest.approx(96.0)
    assert report.figures["table2.X"]["goal_met"] and not report.figures["table2.Y"]["goal_met"]
    assert any("GOAL MISSED" in n and "Y" in n for n in report.notes)
    assert "table2.Z" not in report.figures and not math.isnan(report.figures["table2.Y"]["reduction_pct"])
