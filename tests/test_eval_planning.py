"""covis eval planning (Table III): the quick run's outputs and headline effect, and the statistics on known runs."""

from __future__ import annotations

import json

import pytest

from launch_scripts.cli import main as cli_main
from launch_scripts.eval_planning import PAPER, agent_config, summarize, time_limit_s, time_note


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval-planning")
    assert cli_main(["eval", "planning", "--quick", "--out", str(out)]) == 0
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_quick_run_writes_results_table_and_figures(quick):
    out, doc = quick
    assert doc["eval"] == "planning" and doc["config"]["worlds"] == ["room"]
    assert len(doc["runs"]) == 4 and not doc["failures"]
    assert {(r["label"], r["seed"]) for r in doc["runs"]} == {(m, s) for m in ("agnostic", "aware") for s in (0, 1)}
    for r in doc["runs"]:
        assert len(r["agents"]) == 2 and r["duration_s"] <= 25.0 + 1e-6
        for a in r["agents"]:
            for key in ("mean_visible", "mean_covisible", "final_error_m", "final_vio_error_m", "vio_failures"):
                assert key in a
            assert a["mean_visible"] > 0 and a["flying_steps"] > 0
        assert r["min_separation_m"] > 0 and isinstance(r["success"], bool)
    s = doc["summary"]
    for m in ("agnostic", "aware"):
        assert s[f"room.{m}"]["runs"] == 2 and "lo" in s[f"room.{m}"]["visible"]
    assert s["room.change"]["pairs"] == 2
    md = (out / "results.md").read_text()
    command = doc["provenance"]["command"]
    assert command.startswith("covis eval planning") and "--quick" in command and command in md
    assert "Table III" in md and doc["provenance"]["commit"] in md
    for name in ("topview-room", "bars-mean_visible", "bars-mean_covisible", "bars-final_error_m"):
        assert (out / f"{name}.png").stat().st_size > 1000


@pytest.mark.slow
def test_quick_run_perception_aware_sees_more(quick):
    _, doc = quick
    s = doc["summary"]
    assert s["room.aware"]["visible"]["mean"] > s["room.agnostic"]["visible"]["mean"]
    assert s["room.change"]["visible"]["mean"] > 0


def _run(world, label, seed, vis, cov, err, success=True, sep=1.0):
    agents = [{"mean_visible": v, "mean_covisible": c, "final_error_m": e, "final_vio_error_m": 0.1,
               "final_est_error_m": 0.1, "vio_failures": 0, "collided": False}
              for v, c, e in zip(vis, cov, err, strict=True)]
    return {"world": world, "label": label, "seed": seed, "agents": agents, "success": success,
            "min_separation_m": sep, "d_safe_m": 0.6, "contact": False, "duration_s": 10.0, "cpu_s": 1.0}


def test_summarize_pairs_by_seed_and_states_the_verdict():
    runs = []
    for s in range(5):
        runs.append(_run("room", "agnostic", s, (100 + s, 100 + s), (20, 20), (0.2, 0.2)))
        runs.append(_run("room", "aware", s, (120 + s, 120 + s), (30 + s, 30 + s), (0.2, 0.2), sep=0.5))
    info = {"time_limit_s": {"room": 39}, "k_perc_aware": 0.1}
    report = summarize(runs, ["room"], info)
    ch = report.figures["room.change"]
    assert ch["visible"]["mean"] == pytest.approx(20.0) and ch["visible"]["rel_pct"] == pytest.approx(100 * 20 / 102)
    assert ch["covisible"]["mean"] == pytest.approx(12.0)
    assert ch["more_visible"] and ch["more_covisible"] and ch["error_no_worse"]
    aware = report.figures["room.aware"]
    assert aware["below_d_safe_runs"] == 5 and aware["min_separation_m"] == 0.5
    assert aware["success"]["mean"] == 1.0 and not any("GOAL MISSED" in n for n in report.notes)
    worse = [_run("room", "aware", s, (100 + s, 100 + s), (20, 20), (0.5 + 0.01 * s, 0.5)) for s in range(5)]
    report = summarize([r for r in runs if r["label"] == "agnostic"] + worse, ["room"], info)
    assert not report.figures["room.change"]["error_no_worse"]
    assert any("GOAL MISSED in: room" in n for n in report.notes)


def test_protocol_settings_are_the_papers():
    agn, aware = agent_config("agnostic", None, 100), agent_config("aware", 0.2, 100)
    assert agn.planner.k_perc == 0.0 and aware.planner.k_perc == 0.2
    for c in (agn, aware):
        assert c.planner.sampling.n_traj == 100 and c.planner.perception.n_poses == 10
        assert (c.planner.sampling.duration_min_s, c.planner.sampling.duration_max_s) == (1.0, 3.0)
        assert c.loops.plan_period_s == 0.1
    assert time_limit_s("room") == round(20 + 2 * (9.0**2 + 3.0**2) ** 0.5)
    assert set(PAPER) == {(w, m) for w in ("room", "hallway", "outdoor") for m in ("agnostic", "aware")}


def test_the_full_table_states_its_time_target_and_a_partial_run_does_not():
    full = {"worlds": ["room", "hallway", "outdoor"], "runs_per_setting": 100, "candidates": 100}
    assert time_note(600, 38.4, full) == "time: 600 flights in 38.4 min, target 30 min: MISSED"
    assert time_note(600, 29.96, full).endswith("target 30 min: met")
    assert time_note(600, 30.04, full).endswith("MISSED")  # as measured: 30.0 when rounded, over the target
    assert time_note(30, 2.0, dict(full, runs_per_setting=5)) is None
    assert time_note(200, 10.0, dict(full, worlds=["room"])) is None
    assert time_note(600, 20.0, dict(full, candidates=50)) is None
