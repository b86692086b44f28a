"""Several machines: world, router and two agents in separate network namespaces, secured.

The test builds its own little network: a bridge in a "switch" namespace and one veth pair per
host (10.77.x.0/24), so the processes' traffic crosses real interfaces. As the README's secure
swarm section describes, ``covis certs`` issues the swarm's certificates, the ``covis router``
enforces mutual TLS and access control, and the world server and the agents are its TLS
clients; each agent reaches its vehicle over MAVLink UDP on the world's address. Skipped, with
the reason, where namespaces cannot be created (not root, no CAP_NET_ADMIN, no iproute2).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from agent.run_record import read_records
from launch_scripts.cli import main as cli_main
from launch_scripts.process_group import ProcessGroup
from launch_scripts.run_summary import summarize
from sim_world.world import SimConfig, World

pytestmark = [pytest.mark.slow, pytest.mark.network]

HOSTS = ("world", "router", "a0", "a1")


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


class Network:
    """A bridge in its own namespace and one namespace per host, each with one address."""

    def __init__(self, subnet: int):
        tag = uuid.uuid4().hex[:5]
        self.switch = f"cvsw-{tag}"
        self.ns = {h: f"cv{h[:2]}{i}-{tag}" for i, h in enumerate(HOSTS)}
        self.addr = {h: f"10.77.{subnet}.{i + 1}" for i, h in enumerate(HOSTS)}
        self.created: list[str] = []

    def up(self) -> None:
        self._check(_ip("netns", "add", self.switch))
        self.created.append(self.switch)
        self._check(_ip("-n", self.switch, "link", "add", "br0", "type", "bridge"))
        self._check(_ip("-n", self.switch, "link", "set", "br0", "up"))
        for i, h in enumerate(HOSTS):
            ns = self.ns[h]
            self._check(_ip("netns", "add", ns))
            self.created.append(ns)
            self._check(_ip("-n", self.switch, "link", "add", f"p{i}", "type", "veth", "peer", "name", "eth0",
                            "netns", ns))
            self._check(_ip("-n", self.switch, "link", "set", f"p{i}", "master", "br0", "up"))
            self._check(_ip("-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0"))
            self._check(_ip("-n", ns, "link", "set", "eth0", "up"))
            self._check(_ip("-n", ns, "link", "set", "lo", "up"))

    def down(self) -> None:
        for ns in reversed(self.created):
            _ip("netns", "del", ns)

    @staticmethod
    def _check(res: subprocess.CompletedProcess) -> None:
        if res.returncode != 0:
            raise RuntimeError(res.stderr.strip() or res.stdout.strip())

    def argv(self, host: str, *cli: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], sys.executable, "-m", "launch_scripts.cli", *cli]


@pytest.fixture
def network():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 ('ip') is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CAP_NET_ADMIN)")
    net = Network(subnet=int(uuid.uuid4().int % 200) + 20)
    try:
        net.up()
    except (RuntimeError, subprocess.TimeoutExpired) as err:
        net.down()
        pytest.skip(f"cannot create network namespaces here: {err}")
    try:
        yield net
    finally:
        net.down()


def _wait_for(path, text: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.1)
    return False


def test_world_router_and_agents_on_separate_hosts_fly(network, tmp_path):
    net = network
    swarm = f"ns-{uuid.uuid4().hex[:6]}"
    router_ep = f"tls/{net.addr['router']}:7447"
    certs = tmp_path / "certs"
    assert cli_main(["certs", "--swarm", swarm, "--agents", "2", "--out", str(certs),
                     "--hosts", net.addr["router"]]) == 0

    def tls(name):
        return ["--tls-ca", str(certs / "ca.pem"), "--tls-cert", str(certs / f"{name}.pem"),
                "--tls-key", str(certs / f"{name}.key")]

    world = World("room", 2, seed=3, config=SimConfig(render_depth=False))
    group = ProcessGroup(tmp_path / "logs")
    try:
        group.start("router", net.argv("router", "router", "--listen", router_ep, *tls("router"),
                                       "--access-control", str(certs / "access_control.json5")))
        assert _wait_for(group.children["router"].log_path, "covis router", 30), "router did not start"
        group.start("sim", net.argv(
            "world", "sim", "--world", "room", "--agents", "2", "--swarm", swarm, "--seed", "3",
            "--mode", "client", "--zenoh-connect", router_ep, *tls("world"), "--vehicles", "mavlink",
            "--record-dir", str(tmp_path),
            "--duration-s", "150", "--set", "mavlink.bind_host=0.0.0.0", "--set", "mavlink.gcs_enabled=false",
            "--set", "mavlink.offboard_local_port_base=24580", "--set", f"mavlink.client_host={net.addr['a0']}"))
        assert _wait_for(group.children["sim"].log_path, "covis sim: running", 60), "world did not start"
        for i, a in enumerate(world.agents):
            T = world.initial_T_W_V(i)
            yaw = float(np.arctan2(T[1, 0], T[0, 0]))
            group.start(a, net.argv(
                a, "agent", "--id", a, "--swarm", swarm, "--goal", ",".join(f"{g:.4f}" for g in world.goals[i]),
                "--mavlink", f"udpout:{net.addr['world']}:{24580 + i}", "--target-system", str(i + 1),
                "--mode", "client", "--zenoh-connect", router_ep, *tls(a),
                f"--vio-origin={T[0, 3]:.4f},{T[1, 3]:.4f},{T[2, 3]:.4f},{yaw:.6f}",
                "--takeoff-altitude-m", f"{world.starts[i][2] - T[2, 3]:.3f}", "--run-dir", str(tmp_path),
                "--seed", str(100 + i), "--duration-s", "110"))
        deadline = time.monotonic() + 140
        while time.monotonic() < deadline and any(group.children[a].returncode() is None for a in world.agents):
            time.sleep(0.5)
        group.stop(list(world.agents), grace_s=20)
        group.stop(["sim", "router"], grace_s=10)
    finally:
        group.stop(grace_s=5)
    summary = summarize(tmp_path)
    for a in summary["agents"]:
        assert a["reached_goal"] and a["landed"], (a, (tmp_path / "logs" / f"{a['agent']}.log").read_text()[-2000:])
        other = "a1" if a["agent"] == "a0" else "a0"
        comms = list(read_records(tmp_path / f"{a['agent']}.jsonl", "comm"))
        assert any(other in c.get("neighbours", []) for c in comms), "maps did not cross the router"
    assert summary["min_separation_m"] >= 0.6
