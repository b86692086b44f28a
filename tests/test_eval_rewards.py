"""covis eval rewards (Fig. 4): one planning step's reward terms, from the code that flies."""

from __future__ import annotations

import json

import numpy as np
import pytest

from launch_scripts.cli import main as cli_main


@pytest.mark.slow
def test_rewards_step_outputs_and_the_selected_candidates(tmp_path):
    assert cli_main(["eval", "rewards", "--candidates", "300", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    s = doc["summary"]
    # 300 frustum samples plus the planner's goal stops (none here: the goal is out of range)
    assert s["candidates"] >= 300 and 0 < s["feasible"] <= s["candidates"]
    r = doc["runs"][0]
    total, r_goal, r_perc = (np.array(r[k]) for k in ("total", "r_goal_mps", "r_perc_nats"))
    ok = np.array(r["feasible"])
    eligible = np.array(r["eligible"])
    assert len(total) == s["candidates"]
    # the objective is the weighted sum of the two terms
    assert np.allclose(total, s["k_goal"] * r_goal + s["perception_weight"] * r_perc)
    # best of each term alone, among the feasible candidates
    assert s["best_perception"]["r_perc_nats"] == pytest.approx(r_perc[ok].max())
    assert s["best_progress"]["r_goal_mps"] == pytest.approx(r_goal[ok].max())
    # Algorithm 1 with the progress floor: the best total among feasible candidates within the floor
    chosen = s["chosen"]["index"]
    assert ok[chosen] and eligible[chosen] and total[chosen] == pytest.approx(total[ok & eligible].max())
    # the trade-off the figure shows: perception's favourite sees more, progress's gets on faster
    assert s["best_perception"]["visible_per_pose"] >= s["best_progress"]["visible_per_pose"]
    assert s["best_progress"]["r_goal_mps"] >= s["chosen"]["r_goal_mps"] >= s["best_perception"]["r_goal_mps"]
    assert (tmp_path / "rewards.png").stat().st_size > 10_000
