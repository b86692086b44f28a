"""``covis bench soak --quick``: the soak bench's structure on a short flight, and its helpers."""

from __future__ import annotations

import argparse
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

from launch_scripts import bench_soak
from launch_scripts.bench_report import emit
from sim_world.worlds import build_environment, load_world


def test_memory_figures_fit_the_slope_and_judge_flatness():
    t = np.arange(0.0, 601.0, 30.0)
    growing = bench_soak.memory_figures(list(zip(t, 300.0 + 0.05 * t, strict=True)))  # 3 MB a minute
    assert growing["slope_mb_per_h"] == pytest.approx(180.0) and growing["growth_mb"] == pytest.approx(30.0)
    assert not growing["flat"] and growing["start_mb"] == 300.0 and growing["max_mb"] == pytest.approx(330.0)
    noisy = bench_soak.memory_figures([(x, 300.0 + (2.0 if k % 2 else -2.0)) for k, x in enumerate(t)])
    assert noisy["flat"] and abs(noisy["slope_mb_per_h"]) < 2.0
    assert not bench_soak.memory_figures([])["flat"]
    # The later half: a leak's half of its growth (t = 300..600 s); nothing once a cache is full.
    assert growing["late_growth_mb"] == pytest.approx(15.0)
    filling = bench_soak.memory_figures(list(zip(t, 300.0 + 12.0 * (1.0 - np.exp(-t / 60.0)), strict=True)))
    assert filling["growth_mb"] > 11.9 and filling["late_growth_mb"] < 0.1


def test_agent_figures_count_rechecks_and_evasive_brakes_in_the_window(tmp_path):
    """From the plan records between the marks: rechecks passed and failed, and the brakes that
    climbed or dived (a plain brake records a climb of 0)."""
    S = 1_000_000_000
    plans = [{"recheck": "pass"}, {"recheck": "fail"}, {}, {"decision": "brake", "brake_climb_m": 0.5},
             {"decision": "brake", "brake_climb_m": 0.0}, {"decision": "brake"}, {"recheck": "pass"},
             {"decision": "brake", "brake_climb_m": -0.25}]
    lines = [{"kind": "plan", "t_ns": (k + 1) * S, "duration_ms": 10.0, **p} for k, p in enumerate(plans)]
    lines.append({"kind": "end", "t_ns": 20 * S, "code": 0, "counters": {}})
    path = tmp_path / "a0.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    f = bench_soak.agent_figures(path, None, None)
    assert (f["plan_steps"], f["rechecks"], f["rechecks_failed"], f["evasive_brakes"]) == (8, 3, 1, 2)
    early = bench_soak.agent_figures(path, S, 6 * S)  # the last recheck and dive are after the window
    assert (early["rechecks"], early["rechecks_failed"], early["evasive_brakes"]) == (2, 1, 1)


def test_proc_sample_reads_this_process():
    rss_mb, cpu_s = bench_soak.proc_sample(os.getpid())
    assert 10.0 < rss_mb < 10_000.0 and cpu_s > 0.0
    assert bench_soak.proc_sample(2**22 + 12345) is None  # no such process


def test_soak_world_has_one_lane_per_agent(tmp_path):
    path = tmp_path / "soak.toml"
    path.write_text(bench_soak.soak_world(8))
    env = build_environment(load_world(path))
    starts, goals = env.starts(8), env.goals(8)
    np.testing.assert_allclose(goals[:, 0] - starts[:, 0], bench_soak.LANE_LENGTH_M)
    np.testing.assert_allclose(np.diff(starts[:, 1]), bench_soak.LANE_SPACING_M)
    assert len(env.landmarks.positions_W) > 1000


@pytest.mark.slow
@pytest.mark.network
def test_quick_soak_reports_memory_messages_deadlines_and_flight(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    bench_soak.add_arguments(parser)
    report = bench_soak.run(parser.parse_args(["--quick", "--out", str(tmp_path)]))
    emit(report, as_json=True)
    f = json.loads(capsys.readouterr().out)
    assert f["bench"] == "soak" and f["agents"] == 2 and f["complete"] and 12.0 <= f["measured_s"] < 20.0
    assert set(f["processes"]) == {"sim", "a0", "a1"}
    for name, p in f["processes"].items():
        assert p["samples"] >= 4 and 50.0 < p["start_mb"] < 2000.0 and p["cpu_pct"] > 0.0, name
        assert {"end_mb", "growth_mb", "late_growth_mb", "slope_mb_per_h", "flat"} <= set(p)
    series = json.loads((tmp_path / "soak-2" / "memory.json").read_text())
    assert set(series) == {"sim", "a0", "a1"} and len(series["a0"]) == f["processes"]["a0"]["samples"]
    assert f["total_decode_errors"] == 0
    assert f["safety"]["frames"] > 100 and f["safety"]["min_separation_m"] >= f["safety"]["d_safe_m"]
    for name, a in f["per_agent"].items():
        assert a["exit_code"] == 0 and a["flight_s"] >= 12.0, (name, a)
        assert a["plan_steps"] > 50 and a["rate_hz"] > 5.0 and 0.0 <= a["missed_deadlines_pct"] <= 100.0
        assert a["received_by_kind"]["features"] > 50 and a["received_by_kind"]["trajectory"] > 50
        assert a["messages_sent"] > 0 and a["cpu_pct"] > 0.0
    emit(report, as_json=False)
    text = capsys.readouterr().out
    for title in ("resident memory", "messages per agent", "planning and CPU", "flight per agent"):
        assert title in text


def test_a_patrol_cut_short_is_reported_as_incomplete(tmp_path):
    """A launch that ends before the patrol's duration (seen: a 250 s warm-up ate into a fixed
    time limit, and the figures were reported for 600 s with a negative measured time)."""
    plan = SimpleNamespace(agent_argv={})
    samples = {"sim": [(0.0, 100.0, 0.0), (30.0, 100.0, 10.0), (405.0, 101.0, 150.0)]}
    marks = {"t0": 1000.0, "t0_ns": 1, "load_start": (1.0, 1.0, 1.0)}
    report = bench_soak._report(SimpleNamespace(), plan, tmp_path, samples, marks, 8, 600.0)
    f = report.figures
    assert not f["complete"] and f["measured_s"] == 405.0
    assert any(n.startswith("INCOMPLETE: the patrol ended after 405 s of the 600 s") for n in report.notes)
    marks["t1"] = 1600.5
    done = bench_soak._report(SimpleNamespace(), plan, tmp_path, samples, marks, 8, 600.0).figures
    assert done["complete"] and done["measured_s"] == 600.5


def test_safety_figures_from_the_worlds_frames(tmp_path):
    """Known answers: the closest pair, its distance and the frames below d_safe."""
    rows = [{"kind": "world", "agents": ["x", "y", "z"], "T_W_V": []}]
    for k, gap in enumerate([3.0, 0.5, 0.3, 0.8]):  # x and z close in on each other, then part
        p_true = [[0, 0, 1], [0, 5, 1], [gap, 0, 1]]
        rows.append({"kind": "frame", "t_s": 0.1 * k, "stamp_ns": 100 + k, "p_true": p_true, "p_est": p_true})
    (tmp_path / "sim.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    f = bench_soak.safety_figures(tmp_path, None, None, 0.6)
    assert f["frames"] == 4 and f["min_separation_m"] == pytest.approx(0.3) and f["closest_pair"] == ["x", "z"]
    assert f["frames_below_d_safe"] == 2 and f["closest_t_s"] == pytest.approx(0.2)
    late = bench_soak.safety_figures(tmp_path, 103, None, 0.6)  # the window: the last frame only
    assert late["frames"] == 1 and late["min_separation_m"] == pytest.approx(0.8) and late["frames_below_d_safe"] == 0
