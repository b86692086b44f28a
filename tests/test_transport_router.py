"""``covis router``: agents in client mode exchange messages and presence through it."""

from __future__ import annotations

import signal
import threading

import pytest
from netutil import Child, loopback_endpoint, wait_until

from protocol.fuzzing import random_message
from protocol.messages import MessageKind
from protocol.transport import Transport
from protocol.zenoh_config import Mode, TransportConfig

pytestmark = [pytest.mark.network, pytest.mark.slow]

RUN_CLI = "import sys\nfrom launch_scripts.cli import main\nsys.exit(main(sys.argv[1:]))\n"


def test_clients_talk_through_the_router_which_stops_cleanly_on_sigterm(rng):
    endpoint = loopback_endpoint()
    with Child(RUN_CLI, "router", "--listen", endpoint) as router:
        zid = router.expect("covis router: zid").split()[-1]
        assert 0 < int(zid, 16) < 2**128
        assert router.expect("covis router: listening on").split()[-1] == endpoint
        client = TransportConfig(mode=Mode.CLIENT, connect=(endpoint,))
        with Transport("r1", client) as a, Transport("r1", client) as b:
            assert [str(z) for z in a.session.info.routers_zid()] == [zid]
            joined, got = threading.Event(), []
            b.watch_presence(lambda agent: agent == "a0" and joined.set(), lambda agent: None)
            b.subscribe(MessageKind.TRAJECTORY, got.append)
            a.declare_alive("a0")
            assert joined.wait(20.0)
            plan = random_message(MessageKind.TRAJECTORY, rng, agent="a0")
            wait_until(lambda: a.publish(plan) and plan in got, 20.0, interval_s=0.2, what="delivery via router")
        router.signal(signal.SIGTERM)
        assert router.wait(20.0) == 0
        router.expect("covis router: stopped", 5.0)


def test_router_flags_are_checked(tmp_path):
    with Child(RUN_CLI, "router", "--listen", "tcp/127.0.0.1") as bad:
        assert bad.wait(20.0) == 2
        assert "--listen[0]" in bad.stderr and "Traceback" not in bad.stderr
    cfg = tmp_path / "router.toml"
    cfg.write_text('[transport]\nlisten = ["tcp/127.0.0.1:0"]\nlease_ms = 5\n')
    with Child(RUN_CLI, "router", "--config", str(cfg)) as bad:
        assert bad.wait(20.0) == 2
        assert "lease_ms" in bad.stderr
