"""A user-space TCP delay proxy: network latency and jitter between Zenoh peers, without netem.

Each *link* listens on a local port and forwards every accepted connection to an upstream
``host:port``, holding the bytes of each direction for a one-way delay ``delay_s`` plus a jitter
drawn per chunk (normal, standard deviation ``jitter_s``, never below zero extra delay). A TCP
stream cannot reorder, so a chunk is released no earlier than the one before it:
``release_k = max(release_{k-1}, arrival_k + delay_s + jitter_k)``. Sockets use ``TCP_NODELAY``
so the proxy adds no Nagle delay of its own; with ``delay_s = 0`` it forwards at once.

Zenoh sessions over a link see the delay in both directions (data and keep-alives alike), as
over a radio link with that latency. Message *loss* is not made here: dropping bytes of a TCP
stream would break the framing, not lose a message; covis drops whole messages above the
transport instead (``covis agent --eval-rx-loss``).

Use it in-process (:class:`DelayProxy`, on its own thread with an asyncio loop) or as a process::

    python -m launch_scripts.delay_proxy --link 0=127.0.0.1:7447 --delay-ms 100 --jitter-ms 10

which prints ``delay proxy: 127.0.0.1:PORT -> 127.0.0.1:7447`` per link and ``delay proxy:
ready`` once listening (``0`` picks a free port), and runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import random
import signal
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass

from protocol.config import require

_CHUNK = 1 << 16


@dataclass(frozen=True)
class LinkSpec:
    """One proxied link: listen on ``listen_port`` (0: any free port) and forward to ``upstream``."""

    listen_port: int
    upstream_host: str
    upstream_port: int
    listen_host: str = "127.0.0.1"

    def __post_init__(self) -> None:
        require(0 <= self.listen_port <= 65535, "listen_port", "must be in 0-65535")
        require(0 < self.upstream_port <= 65535, "upstream_port", "must be in 1-65535")


@dataclass(frozen=True)
class Impairment:
    """One-way delay and jitter (seconds) added to every byte in both directions."""

    delay_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        require(self.delay_s >= 0.0, "delay_s", "must be >= 0")
        require(self.jitter_s >= 0.0, "jitter_s", "must be >= 0")


class DelayProxy:
    """The proxy's links, served by one asyncio loop on a background thread.

    ``start()`` returns once every link listens; ``ports`` then holds the bound ports in link
    order. ``counters`` counts connections and bytes per direction. ``close()`` stops everything.
    """

    def __init__(self, links: list[LinkSpec], impairment: Impairment, *, seed: int = 0):
        self.links = list(links)
        self.impairment = impairment
        self._rng = random.Random(seed)
        self.ports: list[int] = []
        self.counters: Counter[str] = Counter()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._servers: list[asyncio.base_events.Server] = []
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._tasks: set[asyncio.Task] = set()

    # --- lifecycle --------------------------------------------------------------------------

    def start(self, timeout_s: float = 10.0) -> DelayProxy:
        self._thread = threading.Thread(target=self._run, name="delay-proxy", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("the delay proxy did not start")
        if self._error is not None:
            raise self._error
        return self

    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._listen())
        except BaseException as err:  # reported to start()
            self._error = err
            self._ready.set()
            return
        self._ready.set()
        try:
            self._loop.run_forever()
        finally:
            self._loop.run_until_complete(self._shutdown())
            self._loop.close()

    async def _listen(self) -> None:
        for spec in self.links:
            server = await asyncio.start_server(lambda r, w, s=spec: self._serve(r, w, s), spec.listen_host,
                                                spec.listen_port)
            self._servers.append(server)
            self.ports.append(server.sockets[0].getsockname()[1])

    async def _shutdown(self) -> None:
        for s in self._servers:
            s.close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    def close(self) -> None:
        if self._loop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def __enter__(self) -> DelayProxy:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- forwarding -------------------------------------------------------------------------

    def release_delay_s(self) -> float:
        """Delay of one chunk: ``delay_s`` plus normal jitter, never negative."""
        imp = self.impairment
        jitter = self._rng.gauss(0.0, imp.jitter_s) if imp.jitter_s > 0 else 0.0
        return max(0.0, imp.delay_s + jitter)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, spec: LinkSpec) -> None:
        self.counters["connections"] += 1
        _nodelay(writer)
        try:
            up_reader, up_writer = await asyncio.open_connection(spec.upstream_host, spec.upstream_port)
        except OSError:
            self.counters["upstream_refused"] += 1
            writer.close()
            return
        _nodelay(up_writer)
        a = asyncio.ensure_future(self._pipe(reader, up_writer, "up"))
        b = asyncio.ensure_future(self._pipe(up_reader, writer, "down"))
        for t in (a, b):
            self._tasks.add(t)
            t.add_done_callback(self._tasks.discard)
        await asyncio.wait([a, b], return_when=asyncio.FIRST_COMPLETED)
        for t in (a, b):
            t.cancel()
        for w in (writer, up_writer):
            w.close()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, direction: str) -> None:
        """Read chunks as they come; release each at its (order-preserving) due time."""
        queue: asyncio.Queue = asyncio.Queue()
        loop = asyncio.get_running_loop()

        async def release() -> None:
            while True:
                due, data = await queue.get()
                if data is None:
                    return
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                # Counted before they are handed to the socket: write() may send them at once, and
                # the peer (another thread) may read them and then the counters before this
                # coroutine runs its next line. Seen in CI: 288,741 of 300,000 bytes counted.
                self.counters[f"bytes_{direction}"] += len(data)
                writer.write(data)
                await writer.drain()

        sender = asyncio.ensure_future(release())
        last_due = 0.0
        try:
            while True:
                data = await reader.read(_CHUNK)
                if not data:
                    break
                last_due = max(last_due, loop.time() + self.release_delay_s())
                queue.put_nowait((last_due, data))
            queue.put_nowait((last_due, None))
            await sender
        except (ConnectionError, asyncio.CancelledError):
            sender.cancel()
            raise
        finally:
            if not sender.done():
                sender.cancel()


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass


def parse_link(text: str) -> LinkSpec:
    """``LISTEN_PORT=HOST:PORT`` (e.g. ``0=127.0.0.1:7447``)."""
    from protocol.errors import ConfigError

    listen, sep, upstream = text.partition("=")
    host, colon, port = upstream.rpartition(":")
    if not sep or not colon or not listen.strip().isdigit() or not port.isdigit() or not host:
        raise ConfigError("--link", f"{text!r} is not LISTEN_PORT=HOST:PORT")
    return LinkSpec(int(listen), host, int(port))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m launch_scripts.delay_proxy", description=__doc__.split("\n")[0])
    parser.add_argument("--link", action="append", required=True, metavar="LISTEN_PORT=HOST:PORT")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay (ms)")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="jitter standard deviation (ms)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from protocol.errors import InputError

    try:
        links = [parse_link(x) for x in args.link]
        imp = Impairment(args.delay_ms * 1e-3, args.jitter_ms * 1e-3)
    except InputError as err:
        print(f"delay proxy: error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with DelayProxy(links, imp, seed=args.seed) as proxy:
        for spec, port in zip(links, proxy.ports, strict=True):
            print(f"delay proxy: {spec.listen_host}:{port} -> {spec.upstream_host}:{spec.upstream_port}", flush=True)
        print("delay proxy: ready", flush=True)
        while not stop.wait(0.5):
            pass
        print(f"delay proxy: stopping ({dict(proxy.counters)})", flush=True)
    time.sleep(0.05)
    return 0


if __name__ == "__main__":
    sys.exit(main())
