"""The user-space TCP delay proxy: bytes arrive intact and in order, never earlier than the delay."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from launch_scripts.delay_proxy import DelayProxy, Impairment, LinkSpec, main, parse_link
from protocol.errors import ConfigError, InputError

pytestmark = pytest.mark.network


class _Echo:
    """A loopback TCP echo server on a free port."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._echo, args=(c,), daemon=True).start()

    @staticmethod
    def _echo(c):
        with c:
            while data := c.recv(65536):
                c.sendall(data)

    def close(self):
        self.sock.close()


@pytest.fixture
def echo():
    e = _Echo()
    yield e
    e.close()


def _roundtrip(port: int, payload: bytes) -> tuple[bytes, float]:
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        t0 = time.perf_counter()
        s.sendall(payload)
        got = b""
        while len(got) < len(payload):
            chunk = s.recv(1 << 20)
            assert chunk, "connection closed early"
            got += chunk
        return got, time.perf_counter() - t0


def test_bytes_pass_intact_and_not_before_twice_the_delay(echo, rng):
    payload = rng.integers(0, 256, 300_000, dtype=np.uint8).tobytes()  # several chunks each way
    with DelayProxy([LinkSpec(0, "127.0.0.1", echo.port)], Impairment(0.05, 0.01), seed=3) as proxy:
        got, rtt = _roundtrip(proxy.ports[0], payload)
        assert got == payload  # jitter never reorders a stream
        assert rtt >= 2 * 0.05 - 0.03  # up and down, each at least the delay minus a jitter excursion
        assert proxy.counters["bytes_up"] == proxy.counters["bytes_down"] == len(payload)
        assert proxy.counters["connections"] == 1


def test_zero_delay_forwards_several_links_and_connections(echo):
    links = [LinkSpec(0, "127.0.0.1", echo.port), LinkSpec(0, "127.0.0.1", echo.port)]
    with DelayProxy(links, Impairment()) as proxy:
        assert len(set(proxy.ports)) == 2
        for port in proxy.ports:
            for k in range(3):
                assert _roundtrip(port, b"hello %d" % k)[0] == b"hello %d" % k
        assert proxy.counters["connections"] == 6


def test_release_delay_is_never_negative_and_centred_on_the_delay():
    proxy = DelayProxy([], Impairment(0.01, 0.02), seed=1)
    d = np.array([proxy.release_delay_s() for _ in range(20000)])
    assert d.min() >= 0.0
    # a normal N(10 ms, 20 ms) clipped at 0: its mean is E[max(0, X)] (closed form)
    from scipy import stats

    mu, s = 0.01, 0.02
    expected = mu * stats.norm.cdf(mu / s) + s * stats.norm.pdf(mu / s)
    assert d.mean() == pytest.approx(expected, rel=0.03)


def test_a_refused_upstream_is_counted_and_the_client_closed():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    with DelayProxy([LinkSpec(0, "127.0.0.1", dead)], Impairment()) as proxy:
        with socket.create_connection(("127.0.0.1", proxy.ports[0])) as c:
            c.settimeout(5.0)
            assert c.recv(10) == b""
        deadline = time.monotonic() + 5
        while proxy.counters["upstream_refused"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proxy.counters["upstream_refused"] == 1


def test_link_and_impairment_validation():
    assert parse_link("0=127.0.0.1:7447") == LinkSpec(0, "127.0.0.1", 7447)
    for bad in ("127.0.0.1:7447", "x=127.0.0.1:7447", "0=127.0.0.1", "0=:7447"):
        with pytest.raises(ConfigError, match="--link"):
            parse_link(bad)
    with pytest.raises(InputError, match="delay_s"):
        Impairment(-1.0)
    with pytest.raises(InputError, match="upstream_port"):
        LinkSpec(0, "127.0.0.1", 0)
    assert main(["--link", "nonsense"]) == 2
