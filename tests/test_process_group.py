"""Child processes are stopped in every way the launcher can end."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from launch_scripts.process_group import ProcessGroup

SLEEPER = [sys.executable, "-c", "import time\nwhile True: time.sleep(0.1)"]
STUBBORN = [
    sys.executable,
    "-c",
    "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('up', flush=True)\n"
    "while True: time.sleep(0.1)",
]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_stop_terminates_then_kills(tmp_path):
    group = ProcessGroup(tmp_path)
    a = group.start("a", SLEEPER)
    b = group.start("b", STUBBORN)
    deadline = time.monotonic() + 10
    while b'up' not in (tmp_path / "b.log").read_bytes() and time.monotonic() < deadline:
        time.sleep(0.05)
    codes = group.stop(grace_s=0.5)
    assert codes["a"] == -signal.SIGTERM
    assert codes["b"] == -signal.SIGKILL
    assert not _alive(a.pid) and not _alive(b.pid)


def test_children_die_when_the_launcher_is_killed(tmp_path):
    code = textwrap.dedent(f"""
        import sys, time
        from launch_scripts.process_group import ProcessGroup
        g = ProcessGroup({str(tmp_path)!r})
        c = g.start("child", {SLEEPER!r})
        print(c.pid, flush=True)
        time.sleep(60)
    """)
    launcher = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    child_pid = int(launcher.stdout.readline())
    assert _alive(child_pid)
    launcher.kill()
    launcher.wait(timeout=10)
    deadline = time.monotonic() + 10
    while _alive(child_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child_pid)


def test_poll_reports_exited_children(tmp_path):
    group = ProcessGroup(tmp_path)
    group.start("quick", [sys.executable, "-c", "raise SystemExit(3)"])
    group.wait(timeout_s=10)
    assert group.poll() == {"quick": 3}
    assert group.running() == []


def test_a_child_started_with_niceness_runs_at_that_lower_priority(tmp_path):
    group = ProcessGroup(tmp_path)
    try:
        nice = group.start("nice", [sys.executable, "-c", "import time; time.sleep(30)"], niceness=5)
        plain = group.start("plain", [sys.executable, "-c", "import time; time.sleep(30)"])
        base = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, nice.pid) == min(base + 5, 19)
        assert os.getpriority(os.PRIO_PROCESS, plain.pid) == base
    finally:
        group.stop(grace_s=2.0)
