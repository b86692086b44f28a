"""Helpers for network tests: free loopback ports, child Python processes, bounded waits.

Network tests run on loopback with explicit endpoints and scouting off, on ports they pick
here, so parallel runs never collide. Every wait has a timeout, so a broken peer fails a test
instead of hanging the suite; every child is killed when its ``with`` block ends.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

REPO = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int | None = None) -> str:
    """A Zenoh TCP endpoint on loopback, on ``port`` or on a fresh free port."""
    return f"tcp/127.0.0.1:{free_tcp_port() if port is None else port}"


def wait_until(predicate: Callable[[], T], timeout_s: float, interval_s: float = 0.01, what: str = "condition") -> T:
    """Poll ``predicate`` until it returns something truthy; raise TimeoutError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not reached within {timeout_s} s")
        time.sleep(interval_s)


class Child:
    """A child Python process whose stdout lines are read on a thread and can be awaited.

    ``Child(code, *args)`` runs ``python -c code args...`` from the repository root; the code
    talks to the test through stdout lines (and stdin, if the test writes to it). Use it as a
    context manager: the process is killed at the end of the block if still running.
    """

    def __init__(self, code: str, *args: str, env: dict[str, str] | None = None):
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, *args], cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, bufsize=1, env={**os.environ, **(env or {})})
        self.lines: queue.Queue[str] = queue.Queue()
        self.history: list[str] = []
        self._stderr: list[str] = []
        self._pumps = [threading.Thread(target=self._pump, args=(self.proc.stdout, self.lines), daemon=True),
                       threading.Thread(target=self._pump_stderr, daemon=True)]
        for pump in self._pumps:
            pump.start()

    @staticmethod
    def _pump(stream, out: queue.Queue) -> None:
        for line in stream:
            out.put(line.rstrip("\n"))

    def _pump_stderr(self) -> None:
        for line in self.proc.stderr:
            self._stderr.append(line)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def stderr(self) -> str:
        return "".join(self._stderr)

    def expect(self, prefix: str, timeout_s: float = 20.0) -> str:
        """Return the next stdout line starting with ``prefix`` (skipping others)."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"child never printed {prefix!r}; stderr:\n{self.stderr[-3000:]}")
            try:
                line = self.lines.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                if self.proc.poll() is not None:
                    self._pumps[0].join(2.0)  # the child is gone: wait until its last lines are queued
                    if not self.lines.empty():
                        continue
                    raise RuntimeError(f"child exited ({self.proc.returncode}) before printing {prefix!r};"
                                       f" stderr:\n{self.stderr[-3000:]}") from None
                continue
            self.history.append(line)
            if line.startswith(prefix):
                return line

    def drain(self) -> list[str]:
        """Every stdout line received so far and not yet consumed by ``expect``."""
        out = []
        while True:
            try:
                out.append(self.lines.get_nowait())
            except queue.Empty:
                self.history.extend(out)
                return out

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def wait(self, timeout_s: float = 10.0) -> int:
        """Wait for the exit status; afterwards ``stderr`` and ``lines`` hold all the output."""
        code = self.proc.wait(timeout_s)
        for pump in self._pumps:
            pump.join(timeout_s)
        return code

    def close(self, timeout_s: float = 5.0) -> None:
        """Close stdin (the child's cue to exit), then terminate, then kill."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout_s)

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGCONT)  # a stopped child could not exit
            except ProcessLookupError:
                pass
        self.close()


def python_command(*args: str) -> Sequence[str]:
    """``python args...`` with this interpreter (for running ``-m`` modules in children)."""
    return [sys.executable, *args]
