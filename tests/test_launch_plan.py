"""What ``covis launch`` decides before it starts any process (no process is started here)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from launch_scripts import cmd_launch
from sim_world.worlds import world_path


def _args(world: str, **kw) -> argparse.Namespace:
    base = dict(world=world, agents=2, swarm="s", duration_s=10.0, seed=0, px4=False, run_dir=None, config=None,
                set=[], quiet=True)
    return argparse.Namespace(**{**base, **kw})


def test_a_world_file_names_the_run_folder_by_its_stem_and_is_passed_to_the_world(tmp_path, monkeypatch):
    own = tmp_path / "worlds" / "my_room.toml"
    own.parent.mkdir()
    shutil.copy(world_path("room"), own)
    monkeypatch.chdir(tmp_path)
    plan = cmd_launch.make_plan(_args(str(own)))
    assert plan.run_dir.parent == Path("runs")  # relative to where the launcher runs
    assert plan.run_dir.name.startswith("my_room-") and plan.run_dir.is_dir()
    assert plan.sim_argv[plan.sim_argv.index("--world") + 1] == str(own)
    named = cmd_launch.make_plan(_args("room"))
    assert named.run_dir.name.startswith("room-")
