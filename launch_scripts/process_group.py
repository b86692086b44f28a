"""Start and stop a group of child processes without ever leaving an orphan.

The launcher starts the world server and N agents as separate OS processes. Three ways the
launcher can end, and what happens to its children:

* normally or by Ctrl-C/SIGTERM: :meth:`ProcessGroup.stop` sends SIGTERM to every child,
  waits ``grace_s``, then SIGKILLs whatever is left;
* killed outright (SIGKILL): each child was started with ``PR_SET_PDEATHSIG = SIGTERM``
  (Linux), so the kernel tells it to stop when the launcher dies;
* a child exits on its own: :meth:`poll` reports it; the caller decides.

Children's stdout/stderr go to log files in the run folder, so a chatty child can never
block on a full pipe.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

_PR_SET_PDEATHSIG = 1


def _die_with_parent(niceness: int = 0) -> None:  # runs in the child between fork and exec
    if niceness > 0:
        os.nice(niceness)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        except OSError:
            pass
    # A new process group: the terminal's Ctrl-C reaches only the launcher, which then
    # stops the children in order (agents first, so they can land, then the world).
    os.setpgid(0, 0)


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log_path: Path
    started_s: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return self.process.pid

    def returncode(self) -> int | None:
        return self.process.poll()


class ProcessGroup:
    """A set of named child processes started from argument lists."""

    def __init__(self, log_dir: Path, *, env: dict[str, str] | None = None):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, **(env or {})}
        self.children: dict[str, Child] = {}

    def start(self, name: str, argv: list[str], *, niceness: int = 0) -> Child:
        """Start ``argv`` as child ``name``; ``niceness`` > 0 lowers its scheduling priority
        (unprivileged; see :data:`launch_scripts.cmd_launch.AGENT_NICENESS` for why)."""
        if name in self.children and self.children[name].returncode() is None:
            raise RuntimeError(f"child {name!r} is already running")
        log_path = self.log_dir / f"{name}.log"
        log = log_path.open("ab")
        try:
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                env=self.env, preexec_fn=lambda: _die_with_parent(niceness),
            )
        finally:
            log.close()  # the child holds its own descriptor
        child = Child(name, proc, log_path)
        self.children[name] = child
        return child

    def poll(self) -> dict[str, int]:
        """Return code of every child that has exited."""
        return {n: c.returncode() for n, c in self.children.items() if c.returncode() is not None}

    def running(self) -> list[str]:
        return [n for n, c in self.children.items() if c.returncode() is None]

    def signal(self, name: str, sig: int) -> None:
        child = self.children[name]
        if child.returncode() is None:
            try:
                child.process.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, names: list[str] | None = None, timeout_s: float | None = None) -> bool:
        """Wait until the named children (default: all) exit; False on timeout."""
        names = list(self.children) if names is None else names
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for n in names:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                self.children[n].process.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                return False
        return True

    def stop(self, names: list[str] | None = None, *, grace_s: float = 5.0) -> dict[str, int]:
        """SIGTERM the named children (default: all), SIGKILL after ``grace_s``. Returns codes."""
        names = list(self.children) if names is None else names
        for n in names:
            self.signal(n, signal.SIGTERM)
        if not self.wait(names, timeout_s=grace_s):
            for n in names:
                self.signal(n, signal.SIGKILL)
            self.wait(names, timeout_s=5.0)
        return {n: self.children[n].returncode() for n in names}

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
