"""covis bench swarm's figures from run records (the bench itself runs real swarms: not in CI)."""

from __future__ import annotations

import json

from launch_scripts.bench_swarm import _agent_figures, _collided

S = 1_000_000_000


def _write(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_collisions_come_from_the_world_servers_last_frame(tmp_path):
    sim = tmp_path / "sim.jsonl"
    _write(sim, [{"kind": "world"}, {"kind": "frame", "collided": [False, False]},
                 {"kind": "frame", "collided": [False, True]}, {"kind": "landmarks"}])
    assert _collided(sim) == [False, True]
    assert _collided(tmp_path / "missing.jsonl") == []


def test_agent_figures_count_missed_slots_overruns_and_candidates(tmp_path):
    rec = tmp_path / "a0.jsonl"
    plans = [{"kind": "plan", "t_ns": 10 * S + k * S // 10, "duration_ms": 20.0 + k, "cpu_ms": 5.0 + k,
              "overrun": k == 3, "missed_slots": 2 if k == 5 else 0,
              **({"n_candidates": 100 - 10 * k} if k < 8 else {})}
             for k in range(10)]
    status = [{"kind": "status", "t_ns": 10 * S, "cpu_s": 1.0}, {"kind": "status", "t_ns": 11 * S, "cpu_s": 1.25}]
    _write(rec, [{"kind": "phase", "mode": "flying", "t_ns": 10 * S}, *plans, *status])
    f = _agent_figures(rec, None, None)
    assert f["plan_steps"] == 10
    assert abs(f["rate_hz"] - 10.0) < 1e-9  # 9 intervals over 0.9 s
    assert abs(f["missed_deadlines_pct"] - 100.0 * 3 / 12) < 1e-9  # 1 overrun + 2 unserved of 12 slots
    assert abs(f["cpu_pct"] - 25.0) < 1e-9
    assert abs(f["candidates_mean"] - 65.0) < 1e-9  # the 8 steps that planned: 100 .. 30
    assert abs(f["plan_cpu_p50_ms"] - 8.5) < 1e-9  # of those 8: 5 .. 12 ms
