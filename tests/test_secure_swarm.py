"""A secure swarm: mutual TLS on every link, access control by certificate name, forged ids dropped.

Certificates come from ``covis certs`` (run once per module). Members are covis Transports;
intruders are raw Zenoh sessions (without a certificate, or with one from another CA), since a
TransportConfig cannot even be built without a certificate. Loopback, explicit ports, no
scouting; "cannot connect" is judged after a generous wait in which a valid member connects.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import signal
import stat
import threading
import time

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID
from netutil import Child, free_tcp_port, wait_until

from launch_scripts import cmd_certs
from protocol import certs
from protocol import transport as transport_module
from protocol.codec import encode
from protocol.config import config_from_dict
from protocol.errors import ConfigError
from protocol.fuzzing import random_message
from protocol.messages import AgentStatus, MessageKind
from protocol.transport import Transport
from protocol.zenoh_config import Mode, RateLimits, TransportConfig, build_zenoh_config

pytestmark = pytest.mark.network
SWARM = "sec"
UNLIMITED = RateLimits(**{f"{k.value}_hz": 0.0 for k in MessageKind})
RUN_CLI = "import sys\nfrom launch_scripts.cli import main\nsys.exit(main(sys.argv[1:]))\n"
INTRUDER_WAIT_S = 2.5  # valid members connect within a few hundred ms on loopback


def run_certs(out, *extra, swarm=SWARM, agents="3"):
    parser = argparse.ArgumentParser()
    cmd_certs.add_arguments(parser)
    args = parser.parse_args(["--swarm", swarm, "--agents", agents, "--out", str(out), "--days", "30", *extra])
    assert cmd_certs.main(args) == 0


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    ours, theirs = tmp_path_factory.mktemp("pki"), tmp_path_factory.mktemp("other-ca")
    run_certs(ours, "--hosts", "uav-1.local,10.1.2.3")
    run_certs(theirs)  # same names, another CA
    return ours, theirs


def member(pki_dir, name, **kw) -> TransportConfig:
    base = dict(tls_ca=str(pki_dir / "ca.pem"), tls_cert=str(pki_dir / f"{name}.pem"),
                tls_key=str(pki_dir / f"{name}.key"), rate_limits=UNLIMITED)
    return TransportConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def router(pki):
    ours, _ = pki
    endpoint = f"tls/localhost:{free_tcp_port()}"
    cfg = member(ours, "router", mode=Mode.ROUTER, listen=(endpoint.replace("localhost", "127.0.0.1"),),
                 access_control=str(ours / "access_control.json5"))
    with Transport("router", cfg) as r:
        yield r, endpoint


def client(pki_dir, name, endpoint) -> Transport:
    t = Transport(SWARM, member(pki_dir, name, mode=Mode.CLIENT, connect=(endpoint,)))
    wait_until(lambda: list(t.session.info.routers_zid()), 10.0, what=f"{name} connected to the router")
    return t


class Collector:
    def __init__(self):
        self.items, self.lock = [], threading.Lock()

    def __call__(self, msg):
        with self.lock:
            self.items.append(msg)

    def seqs(self, agent=None):
        with self.lock:
            return [m.seq for m in self.items if agent is None or m.agent == agent]


def status(seq, agent="a0"):
    return AgentStatus(agent=agent, seq=seq, stamp_ns=seq, mode="flying", goal_W=[1, 2, 3], p_W=[0, 0, 1],
                       health=1, counters={})


def until_delivered(sender, collector, make, timeout_s=10.0):
    """Publish fresh messages until one arrives (declarations propagate asynchronously)."""
    seq = [10**9]

    def attempt():
        seq[0] += 1
        sender.publish(make(seq[0]))
        try:
            return wait_until(lambda: seq[0] in collector.seqs(), 0.2)
        except TimeoutError:
            return False

    wait_until(attempt, timeout_s, 0.0, what="first delivery")


# --- certificates -----------------------------------------------------------------------------


def test_covis_certs_writes_a_ca_member_certificates_private_keys_and_the_access_control(pki):
    ours, theirs = pki
    ca = certs.Credential("ca", (ours / "ca.pem").read_bytes(), (ours / "ca.key").read_bytes())
    for name in ("a0", "a1", "a2", "router", "world", "observer"):
        pem = (ours / f"{name}.pem").read_bytes()
        assert certs.common_name(pem) == name and certs.signed_by(pem, ca)
        assert not certs.signed_by((theirs / f"{name}.pem").read_bytes(), ca)
        assert stat.S_IMODE(os.stat(ours / f"{name}.key").st_mode) == 0o600
        cert = x509.load_pem_x509_certificate(pem)
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {"localhost", "uav-1.local"} <= set(san.get_values_for_type(x509.DNSName))
        assert {"127.0.0.1", "10.1.2.3"} <= {str(a) for a in san.get_values_for_type(x509.IPAddress)}
        assert cert.not_valid_after_utc - cert.not_valid_before_utc < dt.timedelta(days=31)
    assert stat.S_IMODE(os.stat(ours / "ca.key").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(ours).st_mode) == 0o700
    acl = json.loads((ours / "access_control.json5").read_text().split("\n", 1)[1])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["publish-a1"]["key_exprs"] == [f"covis/{SWARM}/agent/a1/**"]
    assert rules["alive-a1"]["key_exprs"] == [f"covis/{SWARM}/alive/a1"]
    zenoh.Config.from_file(str(ours / "router.json5"))  # the stock router can load it


def test_rerunning_covis_certs_adds_members_and_keeps_the_rest(tmp_path):
    out = tmp_path / "pki"
    run_certs(out, agents="2")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    parser = argparse.ArgumentParser()
    cmd_certs.add_arguments(parser)
    assert cmd_certs.main(parser.parse_args(["--swarm", SWARM, "--ids", "a0,scout-7", "--out", str(out)])) == 0
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    for name in ("ca.pem", "ca.key", "a0.pem", "a0.key", "a1.pem", "router.key"):
        assert after[name] == before[name]
    assert certs.common_name(after["scout-7.pem"]) == "scout-7"
    acl = (out / "access_control.json5").read_text()
    assert "agent/a1/**" in acl and "agent/scout-7/**" in acl  # every agent certificate in the directory
    run_certs(out, "--force", agents="2")
    assert (out / "ca.pem").read_bytes() != before["ca.pem"]


def test_bad_certs_flags_name_the_flag(tmp_path):
    parser = argparse.ArgumentParser()
    cmd_certs.add_arguments(parser)
    cases = [(["--agents", "0"], "--agents"), (["--ids", "a0,A1"], "--ids[1]"), (["--ids", "a0,a0"], "--ids"),
             (["--ids", "world"], "--ids"), (["--agents", "2", "--hosts", "a b"], "--hosts[0]"),
             (["--agents", "2", "--days", "0"], "--days"),
             (["--agents", "2", "--router-listen", "tcp/0.0.0.0:7447"], "--router-listen")]
    for extra, flag in cases:
        args = parser.parse_args(["--swarm", SWARM, "--out", str(tmp_path / "x"), *extra])
        with pytest.raises(ConfigError) as info:
            cmd_certs.main(args)
        assert info.value.field == flag


# --- configuration ------------------------------------------------------------------------------


def test_tls_configs_refuse_plain_endpoints_and_acl_without_tls(pki):
    ours, _ = pki
    tls = {"tls_ca": "ca.pem", "tls_cert": "a0.pem", "tls_key": "a0.key"}
    for data, field in [({**tls, "connect": ["tcp/10.0.0.1:7447"]}, "connect[0]"),
                        ({**tls, "listen": ["tls/0.0.0.0:7447", "udp/0.0.0.0:7447"]}, "listen[1]"),
                        ({"access_control": "acl.json5"}, "access_control"),
                        ({"tls_ca": "ca.pem", "tls_cert": "a0.pem"}, "tls_ca")]:
        with pytest.raises(ConfigError) as info:
            config_from_dict(TransportConfig, data)
        assert info.value.field == field
    z = build_zenoh_config(member(ours, "a0", connect=("tls/10.0.0.1:7447",)))
    assert json.loads(z.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(z.get_json("listen/endpoints")) == []  # a TLS node never falls back to a TCP listener
    assert json.loads(z.get_json("transport/link/tls/verify_name_on_connect")) is True


def test_missing_files_and_readable_keys_are_config_errors(pki, tmp_path):
    ours, _ = pki
    with pytest.raises(ConfigError, match="no such file") as info:
        Transport(SWARM, member(ours, "a0", tls_ca=str(tmp_path / "nope.pem")))
    assert info.value.field == "transport.tls_ca"
    key = tmp_path / "a0.key"
    key.write_bytes((ours / "a0.key").read_bytes())
    key.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600") as info:
        Transport(SWARM, member(ours, "a0", tls_key=str(key)))
    assert info.value.field == "transport.tls_key"
    bad_acl = tmp_path / "acl.json5"
    bad_acl.write_text("{ enabled: true, rules: [ {")
    with pytest.raises(ConfigError) as info:
        Transport(SWARM, member(ours, "a0", access_control=str(bad_acl)))
    assert info.value.field == "transport.access_control"


# --- members and intruders ------------------------------------------------------------------------


def test_members_exchange_messages_and_presence_through_the_tls_router(pki, router):
    ours, _ = pki
    _, endpoint = router
    with client(ours, "a0", endpoint) as a0, client(ours, "a1", endpoint) as a1, \
            client(ours, "world", endpoint) as world, client(ours, "observer", endpoint) as observer:
        assert a0.tls_identity == "a0"
        got_status, got_vio, joined = Collector(), Collector(), threading.Event()
        a1.subscribe(MessageKind.STATUS, got_status)
        a0.subscribe(MessageKind.VIO, got_vio, agent="a0")
        observer.watch_presence(lambda agent: agent == "a0" and joined.set(), lambda agent: None)
        until_delivered(a0, got_status, lambda s: status(s, "a0"))
        vio = random_message(MessageKind.VIO, np.random.default_rng(1), agent="a0", m=20)
        until_delivered(world, got_vio, lambda s: dataclasses.replace(vio, seq=s))
        a0.declare_alive("a0")
        assert joined.wait(10.0)
        assert a1.stats()["dropped"] == {}


def test_an_agent_may_not_publish_under_another_agents_key(pki, router):
    ours, _ = pki
    _, endpoint = router
    with client(ours, "a0", endpoint) as a0, client(ours, "a1", endpoint) as a1, \
            client(ours, "observer", endpoint) as observer:
        got, present = Collector(), []
        a1.subscribe(MessageKind.STATUS, got)
        a1.watch_presence(present.append, lambda agent: None)
        until_delivered(a0, got, lambda s: status(s, "a0"))
        for seq in range(5):
            a0.publish(status(seq, "a1"))  # the key follows the message: covis/sec/agent/a1/status
            a0.session.put(f"covis/{SWARM}/agent/a2/status", encode(status(seq, "a2")))
            observer.publish(status(100 + seq, "observer"))
            truth = random_message(MessageKind.TRUTH, np.random.default_rng(seq))
            a0.session.put(f"covis/{SWARM}/sim/truth", encode(truth))
        a0.session.liveliness().declare_token(f"covis/{SWARM}/alive/a1")
        a0.publish(status(7, "a0"))  # after the forgeries: once it arrives, they would have too
        wait_until(lambda: 7 in got.seqs("a0"), 10.0)
        assert got.seqs("a1") == [] and got.seqs("a2") == [] and got.seqs("observer") == []
        assert "a1" not in present  # a1's own session is not announced; a0 may not announce it
        assert a1.stats()["dropped"] == {}  # refused by the router: nothing reached a1 at all
        assert a0.stats()["foreign_publish"] == {"status": 5}  # the sender is told (logged once)
        assert transport_module._ROLE_NAMES == certs.ROLES


def test_forged_ids_the_access_control_lets_through_are_dropped_and_counted(pki, router):
    ours, _ = pki
    _, endpoint = router
    with client(ours, "a0", endpoint) as a0, client(ours, "a1", endpoint) as a1, \
            client(ours, "world", endpoint) as world:
        got, got_vio = Collector(), Collector()
        a1.subscribe(MessageKind.STATUS, got)
        a1.subscribe(MessageKind.VIO, got_vio)
        until_delivered(a0, got, lambda s: status(s, "a0"))
        for seq in range(3):  # allowed keys, another agent's id inside
            a0.session.put(f"covis/{SWARM}/agent/a0/status", encode(status(seq, "a1")))
            vio = random_message(MessageKind.VIO, np.random.default_rng(seq), agent="a2")
            world.session.put(f"covis/{SWARM}/agent/a0/vio", encode(vio))
        a0.publish(status(8, "a0"))
        wait_until(lambda: 8 in got.seqs("a0"), 10.0)
        wait_until(lambda: a1.stats()["dropped"].get("vio", {}).get("agent_mismatch") == 3, 10.0)
        assert a1.stats()["dropped"]["status"] == {"agent_mismatch": 3}
        assert got.seqs("a1") == [] and got_vio.items == []
        assert a1.counters()["drop.status.agent_mismatch"] == 3


def test_without_access_control_forgeries_reach_receivers_which_drop_them(pki):
    ours, _ = pki
    port = free_tcp_port()
    open_router = member(ours, "router", mode=Mode.ROUTER, listen=(f"tls/127.0.0.1:{port}",))
    with Transport("router", open_router):
        endpoint = f"tls/localhost:{port}"
        with client(ours, "a0", endpoint) as a0, client(ours, "a1", endpoint) as a1:
            got = Collector()
            a1.subscribe(MessageKind.STATUS, got)
            until_delivered(a0, got, lambda s: status(s, "a0"))
            a0.session.put(f"covis/{SWARM}/agent/a1/status", encode(status(1, "a0")))  # a1's key, a0's id
            wait_until(lambda: a1.stats()["dropped"].get("status"), 10.0)
            assert a1.stats()["dropped"]["status"] == {"agent_mismatch": 1} and 1 not in got.seqs()


def _raw_config(mode, connect=(), listen=(), tls=None, timeout_ms=-1):
    c = zenoh.Config()
    for path, value in [("mode", mode), ("scouting/multicast/enabled", False), ("connect/endpoints", list(connect)),
                        ("listen/endpoints", list(listen)), ("connect/exit_on_failure", False),
                        ("connect/timeout_ms", timeout_ms)]:
        c.insert_json5(path, json.dumps(value))
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


def _intruder_configs(pki, endpoint, mode, timeout_ms=-1):
    """Raw sessions without a certificate, with another CA's certificate, and on plain TCP."""
    ours, theirs = pki
    tcp = endpoint.replace("tls/", "tcp/")

    def tls(ca, cert_dir, name="a0"):
        return {"root_ca_certificate": str(ca), "enable_mtls": True, "verify_name_on_connect": False,
                **({} if cert_dir is None else {
                    "connect_certificate": str(cert_dir / f"{name}.pem"),
                    "connect_private_key": str(cert_dir / f"{name}.key"),
                    "listen_certificate": str(cert_dir / f"{name}.pem"),
                    "listen_private_key": str(cert_dir / f"{name}.key")})}

    return {
        "no certificate": _raw_config(mode, [endpoint], tls=tls(ours / "ca.pem", None), timeout_ms=timeout_ms),
        "another CA": _raw_config(mode, [endpoint], tls=tls(theirs / "ca.pem", theirs), timeout_ms=timeout_ms),
        "another CA, trusting ours": _raw_config(mode, [endpoint], tls=tls(ours / "ca.pem", theirs),
                                                 timeout_ms=timeout_ms),
        "plain TCP": _raw_config(mode, [tcp], timeout_ms=timeout_ms),
    }


def test_intruders_cannot_connect_to_the_router(pki, router):
    ours, _ = pki
    r, endpoint = router
    # A Zenoh client that cannot reach a router within its connect timeout fails to open.
    outcomes = {}

    def attempt(label, cfg):
        try:
            zenoh.open(cfg).close()
            outcomes[label] = "connected"
        except zenoh.ZError as err:
            outcomes[label] = str(err)

    clients = _intruder_configs(pki, endpoint, "client", timeout_ms=int(INTRUDER_WAIT_S * 1000))
    threads = [threading.Thread(target=attempt, args=item) for item in clients.items()]
    for t in threads:
        t.start()
    peers = {label: zenoh.open(cfg) for label, cfg in _intruder_configs(pki, endpoint, "peer").items()}
    try:
        with client(ours, "a1", endpoint) as a1:  # meanwhile a member connects
            got = Collector()
            a1.subscribe(MessageKind.STATUS, got)
            for t in threads:
                t.join(INTRUDER_WAIT_S + 10.0)
            for s in peers.values():
                s.put(f"covis/{SWARM}/agent/a0/status", encode(status(1, "a0")))
            time.sleep(0.5)
            assert set(outcomes) == set(clients)
            assert all("Unable to connect" in text for text in outcomes.values()), outcomes
            for label, s in peers.items():
                assert list(s.info.routers_zid()) == [] and list(s.info.peers_zid()) == [], label
            assert got.items == [] and a1.stats()["dropped"] == {}
            assert {str(z) for z in r.session.info.peers_zid()}.isdisjoint(str(s.zid()) for s in peers.values())
    finally:
        for s in peers.values():
            s.close()


def test_intruders_cannot_connect_to_a_tls_peer(pki):
    ours, _ = pki
    endpoint = f"tls/localhost:{free_tcp_port()}"
    listen = (endpoint.replace("localhost", "127.0.0.1"),)
    acl = str(ours / "access_control.json5")
    with Transport(SWARM, member(ours, "a1", listen=listen, access_control=acl)) as a1:
        intruders = {label: zenoh.open(cfg) for label, cfg in _intruder_configs(pki, endpoint, "peer").items()}
        try:
            with Transport(SWARM, member(ours, "a0", connect=(endpoint,), access_control=acl)) as a0:
                got = Collector()
                a1.subscribe(MessageKind.STATUS, got)
                until_delivered(a0, got, lambda s: status(s, "a0"))  # a valid peer connects and delivers
                a0.publish(status(3, "a2"))  # a peer's access control holds it to its own key too
                a0.publish(status(4, "a0"))
                wait_until(lambda: 4 in got.seqs("a0"), 10.0)
                time.sleep(INTRUDER_WAIT_S)
                for label, s in intruders.items():
                    assert list(s.info.peers_zid()) == [], label
                assert [str(z) for z in a1.session.info.peers_zid()] == [a0.zid]
                assert got.seqs("a2") == []
        finally:
            for s in intruders.values():
                s.close()


def test_an_expired_certificate_cannot_connect(pki, router, tmp_path):
    ours, _ = pki
    _, endpoint = router
    ca = certs.Credential("ca", (ours / "ca.pem").read_bytes(), (ours / "ca.key").read_bytes())
    old = certs.new_member(ca, "a2", (), dt.datetime.now(dt.UTC) - dt.timedelta(days=10), days=2)
    (tmp_path / "a2.pem").write_bytes(old.cert_pem)
    (tmp_path / "a2.key").write_bytes(old.key_pem)
    (tmp_path / "a2.key").chmod(0o600)
    # A peer (a client would wait in zenoh.open for the router forever)
    cfg = TransportConfig(connect=(endpoint,), tls_ca=str(ours / "ca.pem"),
                          tls_cert=str(tmp_path / "a2.pem"), tls_key=str(tmp_path / "a2.key"))
    with Transport(SWARM, cfg) as stale:
        time.sleep(INTRUDER_WAIT_S)
        assert list(stale.session.info.routers_zid()) == []


def test_covis_router_cli_serves_a_secure_swarm(pki):
    ours, _ = pki
    port = free_tcp_port()
    flags = ["--tls-ca", str(ours / "ca.pem"), "--tls-cert", str(ours / "router.pem"),
             "--tls-key", str(ours / "router.key"), "--access-control", str(ours / "access_control.json5")]
    with Child(RUN_CLI, "router", "--listen", f"tls/127.0.0.1:{port}", *flags) as proc:
        assert proc.expect("covis router: listening on", 30.0).split()[-1] == f"tls/127.0.0.1:{port}"
        assert "as router" in proc.expect("covis router: mutual TLS", 10.0)
        endpoint = f"tls/localhost:{port}"
        with client(ours, "a0", endpoint) as a0, client(ours, "a1", endpoint) as a1:
            got = Collector()
            a1.subscribe(MessageKind.STATUS, got)
            until_delivered(a0, got, lambda s: status(s, "a0"))
            a0.publish(status(5, "a1"))
            a0.publish(status(6, "a0"))
            wait_until(lambda: 6 in got.seqs(), 10.0)
            assert got.seqs("a1") == []
        proc.signal(signal.SIGTERM)
        assert proc.wait(20.0) == 0
