"""covis eval latency: ages and alignment error from records, receive-side loss, the gossip switch, a quick run."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from agent.geometry import make_transform, rot_z
from agent.offboard_types import OffboardClientConfig
from agent.run_record import RunRecord
from agent.runtime import AgentOptions, AgentRuntime
from launch_scripts.cli import main as cli_main
from launch_scripts.eval_latency import alignment_error, degradation, flight_figures
from launch_scripts.eval_latency_probe import summarize_probes
from protocol.errors import ConfigError
from protocol.messages import MessageKind
from protocol.zenoh_config import TransportConfig, zenoh_config_entries


def _write_run(tmp_path, *, yaw_c=(0.0, 0.0), trans_c=((0, 0, 0), (0, 0, 0)), vio_offset=(0.0, 0.0, 0.0)):
    """A two-agent run folder: true positions, each VIO in W (agent 1 offset), and logged corrections."""
    T0 = [make_transform(rot_z(0.3), [-4.0, -1.0, 0.0]), make_transform(rot_z(-0.5), [-4.0, 1.0, 0.0])]
    t = np.arange(10) * 50_000_000 + 10**18
    p_true = np.stack([np.stack([np.linspace(-4, 0, 10), np.full(10, -1.0), np.full(10, 1.2)], 1),
                       np.stack([np.linspace(-4, 0, 10), np.full(10, 1.0), np.full(10, 1.2)], 1)], 1)
    p_est = p_true.copy()
    p_est[:, 1] += vio_offset
    with RunRecord(tmp_path / "sim.jsonl") as rec:
        rec.write("world", name="room", agents=["a0", "a1"], starts=[[0, 0, 0, 0]] * 2, goals=[[0, 0, 0]] * 2, T_W_V=T0)
        for k in range(10):
            rec.write("frame", t_s=k * 0.05, stamp_ns=int(t[k]), p_true=p_true[k], p_est=p_est[k])
    for i, a in enumerate(("a0", "a1")):
        with RunRecord(tmp_path / f"{a}.jsonl") as rec:
            rec.write("phase", mode="flying", t_ns=int(t[0]))
            # the correction: the initial T_W_V0, then (from frame 5) the logged one
            yaw0 = [0.3, -0.5][i]
            rec.write("comm", t_ns=int(t[0]) - 1, T_W_V_translation_m=T0[i][:3, 3], T_W_V_yaw_rad=yaw0,
                      status="aligned", map_age_s=[0.05])
            rec.write("comm", t_ns=int(t[5]), T_W_V_translation_m=np.asarray(trans_c[i]) + T0[i][:3, 3],
                      T_W_V_yaw_rad=yaw0 + yaw_c[i], status="aligned", map_age_s=[0.15])
            rec.write("plan", t_ns=int(t[5]), decision="new", plan_age_s=[0.12, 0.2])
            rec.write("end", counters={"rx_loss_dropped.features": 3, "transport_rx.features": 10})
    return p_true, T0


def test_alignment_error_is_zero_for_a_consistent_swarm(tmp_path):
    _write_run(tmp_path)
    err = alignment_error(tmp_path)
    assert err["frames"] == 10 and err["rel_p95_m"] == pytest.approx(0.0, abs=1e-9)


def test_alignment_error_reconstructs_the_corrected_estimates(tmp_path):
    # Agent 1's VIO is 0.5 m off along x; its correction removes it from frame 5 on.
    _write_run(tmp_path, vio_offset=(0.5, 0.0, 0.0), trans_c=((0, 0, 0), (-0.5, 0.0, 0.0)))
    err = alignment_error(tmp_path)
    # frames 0-4: relative error 0.5 m (across the 2 m separation along y), frames 5-9: none
    assert err["rel_p95_m"] == pytest.approx(0.5, abs=1e-6)
    d = math.hypot(2.0, 0.5) - 2.0
    assert err["sep_rmse_m"] == pytest.approx(math.sqrt(0.5 * d * d), abs=1e-6)


def test_alignment_error_applies_the_yaw_of_the_correction(tmp_path):
    # A correction that turns agent 1's frame by 0.1 rad about V's origin moves its estimate.
    p_true, T0 = _write_run(tmp_path, yaw_c=(0.0, 0.1))
    err = alignment_error(tmp_path)
    q = p_true[5:, 1] - T0[1][:3, 3]
    expected = np.linalg.norm((rot_z(0.1) @ q.T).T - q, axis=1)  # rotating W-offsets: same as in V
    assert err["rel_p95_m"] == pytest.approx(np.percentile(np.r_[np.zeros(5), expected], 95), rel=1e-6)


def test_flight_figures_collect_ages_and_losses(tmp_path):
    _write_run(tmp_path)
    summary = {"agents": [{"agent": a, "mean_covisible": 10.0, "reached_goal": True, "final_error_m": 0.1,
                           "messages_received": 5} for a in ("a0", "a1")], "min_separation_m": 0.9}
    f = flight_figures(tmp_path, summary)
    assert f["map_age_ms"]["n"] == 4 and f["map_age_ms"]["p50"] == pytest.approx(100.0)
    assert f["plan_age_ms"]["n"] == 4 and f["plan_age_ms"]["p50"] == pytest.approx(160.0)
    assert f["loss_dropped"] == 6 and f["safe"] and f["reached"] == 2


def _flight(delay, loss, rel, reached=2, safe=True):
    return {"delay_ms": delay, "loss": loss, "alignment": {"rel_p95_m": rel}, "reached": reached, "agents": 2,
            "safe": safe}


def test_degradation_names_the_settings_that_got_worse():
    flights = [_flight(0, 0, 0.05), _flight(20, 0, 0.06), _flight(300, 0, 0.2), _flight(300, 0.1, 0.3, 1, False)]
    text = degradation(flights)
    assert "20 ms" not in text and "300 ms / 0 % loss: alignment error p95 0.20 m" in text
    assert "1 agent(s) missed the goal" in text and "closer than d_safe" in text
    assert degradation(flights[:2]).endswith("none measured at these settings")


def test_probe_summary_counts_delivery():
    results = [{"latency_s": {"features": [0.001, 0.003]}, "sent": {"features": 2}, "received": {"features": 2}},
               {"latency_s": {"features": [0.002]}, "sent": {"features": 2}, "received": {"features": 1}}]
    s = summarize_probes(results, 2, 100)
    assert s["features"]["n"] == 3 and s["features"]["p50_ms"] == pytest.approx(2.0)
    assert s["features"]["delivery"] == pytest.approx(0.75) and s["trajectory"]["n"] == 0


def test_receive_side_loss_drops_the_configured_share_of_neighbour_messages():
    opts = AgentOptions(agent="a0", swarm="s", goal_W=(1.0, 0.0, 1.0), mavlink=OffboardClientConfig(), rx_loss=0.3)
    rt = AgentRuntime(opts)
    kept = []
    rt.inbox.put = kept.append  # what would reach the agent's inbox
    put = rt._lossy(MessageKind.FEATURES)
    for k in range(2000):
        put(k)
    dropped = rt.loss_counters["rx_loss_dropped.features"]
    assert dropped + len(kept) == 2000 and abs(dropped / 2000 - 0.3) < 0.04
    # seeded: the same agent drops the same messages again
    again = AgentRuntime(opts)
    kept2 = []
    again.inbox.put = kept2.append
    put2 = again._lossy(MessageKind.FEATURES)
    for k in range(2000):
        put2(k)
    assert kept2 == kept


def test_agent_flag_and_gossip_switch():
    from launch_scripts import cmd_agent

    parser = argparse.ArgumentParser()
    cmd_agent.add_arguments(parser)
    args = parser.parse_args(["--id", "a0", "--goal", "1,2,3", "--eval-rx-loss", "0.1"])
    assert cmd_agent.options(args).rx_loss == 0.1
    with pytest.raises(ConfigError, match="--eval-rx-loss"):
        cmd_agent.options(parser.parse_args(["--id", "a0", "--goal", "1,2,3", "--eval-rx-loss", "1.5"]))
    assert zenoh_config_entries(TransportConfig())["scouting/gossip/enabled"] is True
    assert zenoh_config_entries(TransportConfig(gossip_scouting=False))["scouting/gossip/enabled"] is False


@pytest.mark.slow
@pytest.mark.network
def test_quick_run_measures_transport_and_one_impaired_flight(tmp_path):
    assert cli_main(["eval", "latency", "--quick", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    (t,) = doc["transport"]
    assert t["agents"] == 2 and t["map_features"] == 100 and not t["errors"]
    for kind in ("features", "trajectory", "status"):
        assert t[kind]["n"] > 0 and 0 < t[kind]["p50_ms"] <= t[kind]["p99_ms"]
    (f,) = doc["runs"]
    assert "error" not in f, f.get("error")
    assert f["delay_ms"] == 100.0 and f["loss"] == 0.1
    # the neighbours' messages came through the proxy: none can be younger than its delay
    assert f["map_age_ms"]["n"] > 0 and f["map_age_ms"]["p50"] >= 100.0 - 3 * 10.0
    assert f["plan_age_ms"]["n"] > 0 and f["plan_age_ms"]["p50"] >= 100.0 - 3 * 10.0
    assert f["loss_dropped"] > 0 and f["proxy"]["bytes_up"] > 0 and f["proxy"]["bytes_down"] > 0
    assert f["min_separation_m"] >= f["d_safe_m"]  # safe at this setting
    assert (tmp_path / "latency.png").stat().st_size > 1000
