"""``covis bench protocol --quick`` runs end to end and reports what it promises (not how fast)."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from launch_scripts import bench_protocol
from launch_scripts.bench_report import emit

pytestmark = [pytest.mark.network, pytest.mark.slow]


def test_quick_bench_reports_codec_and_delivery_figures(capsys):
    parser = argparse.ArgumentParser()
    bench_protocol.add_arguments(parser)
    report = bench_protocol.run(parser.parse_args(["--quick"]))
    codec, delivery = report.figures["codec"], report.figures["delivery"]
    assert set(codec) == {"m1000", "m10000"}
    assert codec["m10000"]["bytes"] > 9 * codec["m1000"]["bytes"]
    for row in codec.values():
        for key in ("encode_p50_ms", "encode_p99_ms", "decode_p50_ms", "decode_p99_ms", "copy_p50_ms",
                    "encode_after_idle_p50_ms", "decode_after_idle_p50_ms"):
            assert math.isfinite(row[key]) and row[key] > 0
        assert row["encode_p99_ms"] >= row["encode_p50_ms"]
    assert set(delivery) == {"shm_off", "shm_on"}
    for row in delivery.values():
        assert row["n"] == 30 and row["lost_covis"] < row["n"] and row["lost_bare"] < row["n"]
        assert row["covis_p99_ms"] >= row["covis_p50_ms"] > 0 and row["bare_p99_ms"] >= row["bare_p50_ms"] > 0
        assert row["ratio_p50"] == pytest.approx(row["covis_p50_ms"] / row["bare_p50_ms"])
        # 1,000 features of 32 + 24 + 72 bytes (no landmark ids there) and a small envelope
        assert 1000 * 128 < row["payload_bytes"] < 1000 * 128 + 1024
    assert [t.title.split(":")[0] for t in report.tables] == ["Codec", "One-way delivery of a 1000-feature FeatureMap"
                                                              " between two processes (interleaved, 100 Hz each)"]
    emit(report, as_json=True)
    figures = json.loads(capsys.readouterr().out)
    assert figures["bench"] == "protocol" and figures["delivery"]["shm_off"]["n"] == 30
    emit(report, as_json=False)
    assert "ratio p50" in capsys.readouterr().out
