"""The covis command: listing, one-line errors, exit codes."""

from __future__ import annotations

import subprocess
import sys

from launch_scripts.cli import BENCHES, COMMANDS, EVALS, main


def run(*args):
    return subprocess.run([sys.executable, "-m", "launch_scripts.cli", *args], capture_output=True, text=True)


def test_help_lists_every_command():
    out = run("--help")
    assert out.returncode == 0
    for name in COMMANDS:
        assert name in out.stdout
    bench = run("bench", "--help")
    for name in BENCHES:
        assert name in bench.stdout
    ev = run("eval", "--help")
    for name in EVALS:
        assert name in ev.stdout


def test_bad_command_is_one_line_and_exit_2():
    out = run("no-such-command")
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1
    assert "Traceback" not in out.stderr


def test_no_arguments_prints_help_and_fails():
    assert main([]) == 2
