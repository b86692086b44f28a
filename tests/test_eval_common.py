"""Evaluation plumbing: statistics against scipy and closed forms, the crash-tolerant pool, run folders."""

from __future__ import annotations

import argparse
import io
import json
import math
import os

import numpy as np
import pytest
from scipy import stats

from launch_scripts.bench_report import BenchReport, Table
from launch_scripts.eval_common import (
    Progress,
    add_common_arguments,
    fmt_ci,
    mean_ci,
    open_run_folder,
    paired_ci,
    proportion_ci,
    run_tasks,
    runs_of,
)
from protocol.errors import ConfigError


def test_mean_ci_matches_scipy_t_interval(rng):
    x = rng.normal(3.0, 2.0, 17)
    ci = mean_ci(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert ci["n"] == 17 and ci["mean"] == pytest.approx(x.mean())
    assert ci["lo"] == pytest.approx(lo) and ci["hi"] == pytest.approx(hi)


def test_mean_ci_skips_non_finite_and_degenerate_sizes():
    assert mean_ci([1.0, float("nan"), None, 3.0])["mean"] == 2.0
    one = mean_ci([5.0])
    assert one["mean"] == 5.0 and math.isnan(one["lo"])
    assert mean_ci([])["n"] == 0 and math.isnan(mean_ci([])["mean"])


def test_paired_ci_is_the_interval_of_the_differences(rng):
    a = rng.normal(10.0, 1.0, 12)
    b = a + 2.0 + rng.normal(0.0, 0.1, 12)
    d = paired_ci(a, b)
    ref = mean_ci(b - a)
    assert d["mean"] == pytest.approx(ref["mean"]) and d["lo"] == pytest.approx(ref["lo"])
    assert d["rel_pct"] == pytest.approx(100.0 * ref["mean"] / a.mean())
    # a pair with a missing member is left out, not counted as zero
    assert paired_ci([1.0, float("nan"), 3.0], [2.0, 5.0, 4.0])["n"] == 2


def test_proportion_ci_is_the_wilson_interval():
    # Wilson score interval for 8/10 at 95 %: the closed form (scipy's binomtest agrees).
    ci = proportion_ci(8, 10)
    ref = stats.binomtest(8, 10).proportion_ci(0.95, method="wilson")
    assert ci["mean"] == 0.8
    assert ci["lo"] == pytest.approx(ref.low) and ci["hi"] == pytest.approx(ref.high)
    full = proportion_ci(20, 20)
    assert full["hi"] == 1.0 and 0.8 < full["lo"] < 1.0


def test_fmt_ci():
    assert fmt_ci({"mean": 1.234, "lo": 1.0, "hi": 1.5}) == "1.23 [1.00, 1.50]"
    assert fmt_ci({"mean": 0.5, "lo": 0.25, "hi": 0.75}, 0, 100.0) == "50 [25, 75]"
    assert fmt_ci({"mean": 2.0, "lo": math.nan, "hi": math.nan}) == "2.00"
    assert fmt_ci({"mean": math.nan, "lo": math.nan, "hi": math.nan}) == "n/a"


def _square(x):
    return x * x


def _fail_on_three(x):
    if x == 3:
        raise ValueError("three")
    return x


def _die_on_two(x):
    if x == 2:
        os._exit(7)  # a crash the pool must survive (like a segfault in compiled code)
    return -x


def test_run_tasks_keeps_order_in_workers_and_in_process():
    tasks = list(range(9))
    multi = run_tasks(_square, tasks, workers=2)
    single = run_tasks(_square, tasks, workers=1)
    assert [o.value for o in multi] == [x * x for x in tasks] == [o.value for o in single]
    assert all(o.ok for o in multi)


def test_run_tasks_reports_an_exception_as_one_failed_task():
    out = run_tasks(_fail_on_three, [1, 2, 3, 4], workers=2)
    assert [o.ok for o in out] == [True, True, False, True]
    assert "ValueError: three" in out[2].error and out[3].value == 4


def test_run_tasks_survives_a_dying_worker_and_retries_once():
    progress = Progress("test", 5, stream=io.StringIO())
    out = run_tasks(_die_on_two, [0, 1, 2, 3, 4], workers=2, progress=progress)
    assert [o.ok for o in out] == [True, True, False, True, True]
    assert out[2].attempts == 2 and "exit code 7" in out[2].error
    assert [o.value for o in out if o.ok] == [0, -1, -3, -4]
    assert progress.done == 5 and progress.failed == 1
    assert "a run failed: the worker died 2 times (last exit code 7) on task 2: 2" in progress.stream.getvalue()


def test_progress_prints_counts_and_the_last_line():
    s = io.StringIO()
    p = Progress("eval x", 3, stream=s)
    for _ in range(3):
        p.advance()
    lines = s.getvalue().splitlines()
    assert lines[0].startswith("eval x [") and "1/3" in lines[0]
    assert "3/3" in lines[-1] and "left" not in lines[-1]


def _args(tmp_path, **kw):
    parser = argparse.ArgumentParser()
    add_common_arguments(parser, runs=7)
    return parser.parse_args(["--out", str(tmp_path / "run"), *kw.get("argv", [])])


def test_runs_flags(tmp_path):
    assert runs_of(_args(tmp_path), quick_runs=2) == 7
    assert runs_of(_args(tmp_path, argv=["--quick"]), quick_runs=2) == 2
    assert runs_of(_args(tmp_path, argv=["--quick", "--runs", "3"]), quick_runs=2) == 3
    with pytest.raises(ConfigError, match="--runs"):
        runs_of(_args(tmp_path, argv=["--runs", "0"]), quick_runs=2)


def test_run_folder_writes_results_with_provenance_and_publishes(tmp_path):
    args = _args(tmp_path)
    folder = open_run_folder("demo", args, argv=["covis", "eval", "demo", "--runs", "2"])
    p = folder.figure_path("plot")
    p.write_bytes(b"\x89PNG fake")
    t = Table("numbers", ["a", "b"])
    t.add(1, 2.5)
    report = BenchReport("eval demo", [t], {"a_m": 1.0, "nan_m": float("nan"), "arr": np.arange(3)}, ["a note"])
    folder.write(report, config={"k": 1}, runs=[{"x": np.float64(2.0)}], seed=5, publish=str(tmp_path / "pub"))
    doc = json.loads((folder.path / "results.json").read_text())
    assert doc["eval"] == "demo" and doc["seed"] == 5 and doc["summary"]["nan_m"] is None
    assert doc["summary"]["arr"] == [0, 1, 2] and doc["runs"] == [{"x": 2.0}]
    pv = doc["provenance"]
    assert pv["command"] == "covis eval demo --runs 2" and len(pv["commit"]) == 40 and isinstance(pv["dirty"], bool)
    assert doc["timing"]["wall_s"] >= 0 and doc["figures"] == ["plot.png"]
    md = (folder.path / "results.md").read_text()
    assert "`covis eval demo --runs 2`" in md and pv["commit"] in md and "| 1 | 2.500 |" in md
    assert "![plot](plot.png)" in md and "- a note" in md
    published = (tmp_path / "pub" / "demo.md").read_text()
    assert "![plot](demo/plot.png)" in published and (tmp_path / "pub" / "demo" / "plot.png").exists()


def test_provenance_of_an_exported_tree_reads_its_commit_file(tmp_path, monkeypatch):
    import launch_scripts.eval_common as ec

    monkeypatch.setattr(ec, "_git", lambda *a: None)  # not a checkout
    monkeypatch.setattr(ec, "REPO", tmp_path)
    assert ec.provenance("covis eval x")["commit"] is None
    (tmp_path / "COMMIT").write_text("a" * 40 + "\n")
    pv = ec.provenance("covis eval x")
    assert pv["commit"] == "a" * 40 and pv["dirty"] is False and "exported" in pv["source"]
