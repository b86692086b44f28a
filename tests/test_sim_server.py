"""The real-time world server: scheduling on a fake clock, publishing, and `covis sim` over Zenoh."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from netutil import REPO, Child, loopback_endpoint, wait_until

from protocol.messages import MessageKind
from sim_world.dynamics import Setpoint
from sim_world.server import DirectSource, HoverSource, IdleSource, WorldServer
from sim_world.world import SimConfig, World


class FakeClock:
    """Simulated wall time: sleeping advances it; each reading costs ``work_s`` (the tick's work)."""

    def __init__(self, work_s: float = 0.002):
        self.t = 100.0
        self.work_s = work_s
        self.stall_at: float | None = None

    def __call__(self) -> float:
        self.t += self.work_s
        if self.stall_at is not None and self.t >= self.stall_at:
            self.t += 1.0  # a one-second stall (e.g. the process was descheduled)
            self.stall_at = None
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class Recorder:
    def __init__(self):
        self.messages = []

    def publish(self, msg):
        self.messages.append(msg)


def test_server_keeps_the_schedule_on_a_fake_clock():
    w = World("room", 2, seed=0, config=SimConfig(start_airborne=True))
    clock, rec = FakeClock(), Recorder()
    server = WorldServer(w, rec, [IdleSource(), HoverSource(w.starts[1])], clock=clock, sleep=clock.sleep)
    stats = server.run(duration_s=2.0)
    assert stats.ticks == 100
    assert stats.frames in (39, 40)  # 20 Hz for 2 s (the last tick lands just before the 40th frame)
    assert len(rec.messages) == stats.frames * 5  # 2 VIO, 2 depth, 1 truth per frame
    kinds = [m.KIND for m in rec.messages[:5]]
    assert kinds == [MessageKind.VIO, MessageKind.VIO, MessageKind.DEPTH, MessageKind.DEPTH, MessageKind.TRUTH]
    seqs = [m.seq for m in rec.messages if m.KIND is MessageKind.TRUTH]
    assert seqs == list(range(len(seqs)))
    assert not w.armed(0) and w.armed(1)
    assert abs(w.t_s - 2.0) < 0.03  # simulated time follows the (fake) wall clock


def test_after_a_stall_the_world_catches_up_without_skipping_frames():
    w = World("wall", 1, seed=0, config=SimConfig(start_airborne=True, render_depth=False))
    clock = FakeClock()
    clock.stall_at = clock.t + 0.5
    rec = Recorder()
    stats = WorldServer(w, rec, [IdleSource()], clock=clock, sleep=clock.sleep, max_catchup_s=0.25).run(3.0)
    truth = [m for m in rec.messages if m.KIND is MessageKind.TRUTH]
    assert [m.seq for m in truth] == list(range(len(truth)))  # every frame produced, in order
    assert len(truth) >= 58
    assert stats.max_lag_s > 0.9  # the stall shows
    assert abs(w.t_s - 3.0) < 0.05  # and it caught up


def test_direct_source_commands_from_another_thread_in_real_time():
    w = World("room", 1, seed=0, config=SimConfig(start_airborne=True, render_depth=False))
    src = DirectSource()
    rec = Recorder()
    target = w.starts[0, :3] + [0.5, 0.0, 0.3]
    t = threading.Timer(0.1, lambda: src.set(Setpoint(p_W=target), True))
    t.start()
    stats = WorldServer(w, rec, [src]).run(duration_s=2.5)
    t.join()
    assert stats.frames >= 45 and not stats.falling_behind
    np.testing.assert_allclose(w.vehicle_state(0).p_W, target, atol=0.15)
    stamps = [m.stamp_ns for m in rec.messages if m.KIND is MessageKind.TRUTH]
    assert np.all(np.diff(stamps) == 50_000_000)
    assert abs(stamps[-1] - time.time_ns()) < 0.3e9  # stamped on the wall clock


@pytest.mark.network
@pytest.mark.parametrize("agents", [2, 8])
def test_covis_sim_publishes_over_zenoh_and_reports_its_rate(agents):
    # The short form of the 60 s acceptance runs (done by hand): all agents' messages arrive and
    # the server does not fall behind.
    from protocol.transport import Transport
    from protocol.zenoh_config import TransportConfig

    endpoint = loopback_endpoint()
    code = ("import sys; from launch_scripts.cli import main; "
            f"sys.exit(main(['sim', '--world', 'room', '--agents', '{agents}', '--duration-s', '4', '--vehicles', "
            f"'hover', '--swarm', 'simtest', '--zenoh-listen', '{endpoint}']))")
    received = {"vio": [], "depth": [], "truth": []}
    with Child(code) as child:
        child.expect("covis sim: running", timeout_s=30)
        with Transport("simtest", TransportConfig(connect=(endpoint,))) as t:
            t.subscribe(MessageKind.VIO, lambda m: received["vio"].append(m))
            t.subscribe(MessageKind.DEPTH, lambda m: received["depth"].append(m))
            t.subscribe(MessageKind.TRUTH, lambda m: received["truth"].append(m))
            wait_until(lambda: len(received["truth"]) >= 20, 15, what="20 ground-truth messages")
            summary = child.expect("covis sim: achieved", timeout_s=15)
        assert child.wait(10) == 0
    ids = {f"a{i}" for i in range(agents)}
    assert {m.agent for m in received["vio"]} == ids
    assert {m.agent for m in received["depth"]} == ids
    assert received["truth"][-1].agents == tuple(sorted(ids, key=lambda a: int(a[1:])))
    # The report is there; whether this machine kept the rate is measured by `covis sim` runs and
    # `covis bench sim`, not asserted here (a test cannot know what else the machine is doing).
    assert "step time p50" in summary and "p99" in summary and "camera rate" in summary


def test_covis_sim_stops_cleanly_on_sigint():
    import signal

    code = ("import sys; from launch_scripts.cli import main; "
            "sys.exit(main(['sim', '--world', 'wall', '--agents', '1', '--no-zenoh']))")
    with Child(code) as child:
        child.expect("covis sim: a0", timeout_s=30)
        time.sleep(1.0)
        child.signal(signal.SIGINT)
        summary = child.expect("covis sim: achieved", timeout_s=15)
        assert child.wait(10) == 0
    assert "camera rate" in summary


def test_covis_sim_bad_flags_are_one_line_errors():
    for args in (["--agents", "0"], ["--set", "nonsense"], ["--world", "moon"], ["--set", "sim.vio.max_features=0"]):
        out = subprocess.run([sys.executable, "-m", "launch_scripts.cli", "sim", "--no-zenoh", "--duration-s", "1",
                              *args], capture_output=True, text=True, cwd=REPO, timeout=60)
        assert out.returncode == 2, (args, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def test_covis_sim_configuration_from_file_flags_and_overrides(tmp_path):
    import argparse

    from launch_scripts import cmd_sim
    from sim_world.vio import VioFrame

    cfg = tmp_path / "run.toml"
    cfg.write_text("[sim]\nvehicle_radius_m = 0.3\n[sim.vio]\ndescriptor_confusion = 0.1\n"
                   "[transport]\nlease_ms = 2000\n")
    parser = argparse.ArgumentParser()
    cmd_sim.add_arguments(parser)
    args = parser.parse_args(["--config", str(cfg), "--set", "sim.vio.frame=world", "--camera-rate-hz", "10",
                              "--zenoh-connect", "tcp/127.0.0.1:7447", "--mode", "client"])
    sim, transport, mavlink_sets = cmd_sim.configs(args)
    assert sim.vehicle_radius_m == 0.3 and sim.camera_rate_hz == 10.0
    assert sim.vio.descriptor_confusion == 0.1 and sim.vio.frame is VioFrame.WORLD
    assert transport.lease_ms == 2000 and transport.connect == ("tcp/127.0.0.1:7447",)
    assert transport.mode.value == "client"
    assert mavlink_sets == {}
