"""Run records survive SIGKILL and convert numpy values."""

from __future__ import annotations

import enum
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from agent.run_record import RunRecord, read_records, to_jsonable


class Mode(enum.Enum):
    A = "a"


def test_values_are_plain_json(tmp_path):
    with RunRecord(tmp_path / "r.jsonl") as rec:
        rec.write("step", t=np.float64(1.5), n=np.int64(3), v=np.arange(3), mode=Mode.A, bad=float("nan"))
    (line,) = list(read_records(tmp_path / "r.jsonl"))
    assert line == {"kind": "step", "t": 1.5, "n": 3, "v": [0, 1, 2], "mode": "a", "bad": None}
    assert to_jsonable((np.float32(2.0),)) == [2.0]


def test_torn_last_line_is_skipped_and_other_corruption_raises(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_bytes(b'{"kind":"a"}\n{"kind":"b"}\n{"kind":"c", "x": 1')
    assert [r["kind"] for r in read_records(p)] == ["a", "b"]
    p.write_bytes(b'{"kind":"a"}\n{"kind":\n{"kind":"c"}\n')
    try:
        list(read_records(p))
    except ValueError:
        pass
    else:
        raise AssertionError("a torn middle line must raise")


def test_sigkill_loses_nothing_that_was_written(tmp_path):
    path = tmp_path / "k.jsonl"
    code = textwrap.dedent(f"""
        import sys, time
        from agent.run_record import RunRecord
        rec = RunRecord({str(path)!r})
        i = 0
        while True:
            rec.write("step", i=i, payload="x" * 500)
            i += 1
            if i == 200:
                print("ready", flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, cwd=os.getcwd())
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    records = list(read_records(path))
    assert len(records) >= 200
    assert [r["i"] for r in records] == list(range(len(records)))


def test_the_launch_summary_says_how_each_flight_ended_and_how_long_nothing_was_feasible(tmp_path):
    """What a user reads first when an agent did not arrive (the fault test's a1 once turned in
    place for 75 s and landed at the time limit): the reason of its last landing request, and
    the seconds from each step that found nothing feasible to the next step."""
    from launch_scripts.run_summary import summarize, summary_table

    s = 1_000_000_000
    with RunRecord(tmp_path / "a0.jsonl") as rec:
        rec.write("start", agent="a0", goal_W=[1.0, 0.0, 1.5])
        rec.write("phase", mode="flying", t_ns=10 * s)
        for k in range(10):  # steps 0.1 s apart; steps 3-6 found nothing, step 7 came 2 s late
            t = 10 * s + k * s // 10 + (2 * s if k >= 7 else 0)
            rec.write("plan", t_ns=t, duration_ms=5.0, decision="keep" if 3 <= k <= 6 else "new",
                      reason="no_feasible_candidate" if 3 <= k <= 6 else None)
        rec.write("phase", mode="landing", reason="max_duration", t_ns=15 * s)
        rec.write("phase", mode="landed", t_ns=16 * s)
    with RunRecord(tmp_path / "a1.jsonl") as rec:
        rec.write("start", agent="a1", goal_W=[1.0, 0.0, 1.5])
        rec.write("phase", mode="flying", t_ns=10 * s)
        rec.write("phase", mode="failed", reason="vehicle landed on its own", t_ns=12 * s)
    with RunRecord(tmp_path / "a2.jsonl") as rec:
        rec.write("start", agent="a2", goal_W=[1.0, 0.0, 1.5])
        rec.write("phase", mode="flying", t_ns=10 * s)
    by = {a["agent"]: a for a in summarize(tmp_path)["agents"]}
    assert by["a0"]["ended"] == "max_duration" and not by["a0"]["reached_goal"]
    assert abs(by["a0"]["no_plan_s"] - (0.3 + 1.0)) < 1e-9  # three 0.1 s gaps, and the 2.1 s one capped at 1 s
    assert by["a1"]["ended"] == "failed: vehicle landed on its own" and by["a1"]["no_plan_s"] == 0.0
    assert by["a2"]["ended"] == "none"
    table = summary_table(summarize(tmp_path))
    assert table.columns[2:4] == ["ended", "no plan s"]
    assert table.rows[0][2:4] == ["max_duration", by["a0"]["no_plan_s"]]
