"""The swarm as a user runs it: ``covis launch`` with separate OS processes over Zenoh and MAVLink."""

from __future__ import annotations

import argparse
import signal
import time

import pytest

from agent.run_record import read_records
from launch_scripts import cmd_launch

pytestmark = [pytest.mark.slow, pytest.mark.network]

D_SAFE_M = 0.6


def _launch(tmp_path, agents: int, *, duration_s: float = 100.0, seed: int = 0, world: str = "room"):
    args = argparse.Namespace(world=world, agents=agents, swarm=None, duration_s=duration_s, seed=seed, px4=False,
                              run_dir=str(tmp_path), config=None, set=[], quiet=True)
    return cmd_launch.make_plan(args)


def _records(tmp_path, agent, kind=None):
    path = tmp_path / f"{agent}.jsonl"
    return list(read_records(path, kind)) if path.exists() else []


def test_two_agents_fly_the_room_exchange_maps_and_keep_apart(tmp_path):
    plan = _launch(tmp_path, 2)
    summary = cmd_launch.run(plan, 100.0, quiet=True)
    agents = {a["agent"]: a for a in summary["agents"]}
    assert set(agents) == {"a0", "a1"}
    for name, a in agents.items():
        assert a["reached_goal"] and a["landed"] and a["exit_code"] == 0, (name, a)
        assert a["final_error_m"] < 0.6, (name, a["final_error_m"])
        assert a["alignments"] > 0, name
        other = "a1" if name == "a0" else "a0"
        comms = _records(tmp_path, name, "comm")
        assert any(other in c.get("neighbours", []) for c in comms), f"{name} never aligned with {other}'s map"
        plans = [p for p in _records(tmp_path, name, "plan") if p.get("n_neighbours")]
        assert plans, f"{name} never planned with {other}'s trajectory"
        (warm,) = _records(tmp_path, name, "warm_up")
        # Compiled kernels, and the start-up heap left out of later collections (agent.heap).
        assert warm["compiled_kernels"] and warm["gc_frozen"] > 10_000, warm
    assert summary["min_separation_m"] >= D_SAFE_M
    assert all(code is not None for code in summary["exit_codes"].values())  # nothing left running
    # The launcher filled the kernel cache once, before the agents (agent.warmup.main).
    assert summary["exit_codes"]["warmup"] == 0
    assert "covis warm-up:" in (tmp_path / "logs" / "warmup.log").read_text()
    assert summary["topview_png"] and (tmp_path / "topview.png").stat().st_size > 10_000


def test_a_killed_agent_is_noticed_within_a_second_and_the_others_finish(tmp_path):
    plan = _launch(tmp_path, 3, seed=2)
    killed = {}

    def on_tick(group, elapsed_s):
        if "t_ns" in killed or elapsed_s < 3.0:
            return
        flying = any(r.get("mode") == "flying" for r in _records(tmp_path, "a2", "phase"))
        if flying and elapsed_s > 12.0:
            group.signal("a2", signal.SIGKILL)
            killed["t_ns"] = time.time_ns()

    summary = cmd_launch.run(plan, 100.0, quiet=True, on_tick=on_tick)
    assert "t_ns" in killed, "a2 never got airborne"
    agents = {a["agent"]: a for a in summary["agents"]}
    assert summary["exit_codes"]["a2"] == -signal.SIGKILL
    for name in ("a0", "a1"):
        assert agents[name]["reached_goal"] and agents[name]["landed"], (name, agents[name])
        gone = [r["t_ns"] for r in _records(tmp_path, name, "presence") if r["agent"] == "a2" and not r["alive"]]
        dropped = [c["t_ns"] for c in _records(tmp_path, name, "comm") if "a2" in c.get("dropped_neighbours", [])]
        noticed = min(t for t in gone + dropped if t >= killed["t_ns"])
        delay_s = (noticed - killed["t_ns"]) * 1e-9
        assert delay_s <= 1.0, f"{name} noticed after {delay_s:.2f} s"
        after = [p for p in _records(tmp_path, name, "plan") if p["t_ns"] > noticed + 200_000_000]
        assert after and all(p.get("n_neighbours", 0) <= 1 for p in after)  # a2 is out of covisibility
    # the killed agent's record is intact up to its last complete line
    lines = _records(tmp_path, "a2")
    assert lines and lines[0]["kind"] == "start" and any(r["kind"] == "plan" for r in lines)
