"""covis eval sharing (Fig. 5): the quick run's outputs and the featureless region of the sparse world."""

from __future__ import annotations

import json

import pytest

from launch_scripts.cli import main as cli_main
from launch_scripts.eval_sharing import featureless_region


def test_featureless_region_comes_from_the_world_file():
    assert featureless_region("sparse") == ((-15.0, -10.0), (15.0, 2.5))


@pytest.mark.slow
def test_quick_run_writes_both_methods(tmp_path):
    assert cli_main(["eval", "sharing", "--quick", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert {r["label"] for r in doc["runs"]} == {"sharing", "no sharing"} and not doc["failures"]
    for r in doc["runs"]:
        a0, a1 = r["agents"]
        assert a0["region_s"] == 0.0  # a0 flies along the textured north
        assert a1["region_s"] > 5.0  # a1 starts (and ends) in the featureless south
        assert 0.0 <= a1["blind_s"] <= r["duration_s"] + 0.05
    s = doc["summary"]
    assert {"sharing.a1", "no sharing.a1", "change.a1"} <= set(s)
    assert (tmp_path / "sharing-topview.png").stat().st_size > 10_000
