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
