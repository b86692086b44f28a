"""Bad flags and bad config files give one clear error line, exit status 2 and no traceback.

The table is the test: one row per (command, bad input), each with the text the error line
must contain (the flag or the dotted config field). Add a row when a command or a flag is
added; commands whose modules are not in this build are skipped. Rows run in this process
through ``launch_scripts.cli.main`` (fast); one row per command also runs as a real
``covis`` process to check the exit status and stderr of the interpreter itself.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
from dataclasses import dataclass

import pytest

from launch_scripts.cli import BENCHES, COMMANDS, main

MISSING = "{tmp}/no-such-file.toml"
CONFIGS = {
    "invalid": "[transport\nlease_ms = = 3\n",
    "transport_unknown": "[transport]\nbogus_key = 1\n",
    "transport_type": '[transport]\nlease_ms = "soon"\n',
    "transport_value": "[transport]\nlease_ms = 5\n",
    "sim_unknown": "[sim]\nbogus_key = 1\n",
    "sim_type": "[sim.camera]\nfx_px = \"wide\"\n",
    "agent_unknown": "[agent]\nbogus_key = 1\n",
    "agent_type": "[agent.loops]\ncomm_rate_hz = [1, 2]\n",
    "not_utf8": b"[transport]\nlease_ms = 3000 # \xff\xfe\n",
}


@dataclass(frozen=True)
class Row:
    command: tuple[str, ...]  # e.g. ("router",) or ("bench", "fuzz")
    argv: tuple[str, ...]  # "{cfg:NAME}" is replaced by the path of CONFIGS[NAME], "{tmp}" by a temp dir
    expect: str  # the error line must contain this (the flag or field)

    @property
    def id(self) -> str:
        return " ".join((*self.command, *self.argv)).replace("{", "").replace("}", "")[:80]


AGENT = ("agent", "--id", "a0", "--goal", "1,2,1")
# covis launch hands --config to its agents unread: the world and the agents start before the
# agents refuse the file. Remove the mark once cmd_launch loads the config before starting.
ROWS = [
    # covis router
    Row(("router",), ("--listen", "tcp/127.0.0.1"), "--listen[0]"),
    Row(("router",), ("--bogus",), "--bogus"),
    Row(("router",), ("--config", MISSING), "no-such-file.toml"),
    Row(("router",), ("--config", "{cfg:invalid}"), "not valid TOML"),
    Row(("router",), ("--config", "{cfg:transport_unknown}"), "transport.bogus_key"),
    Row(("router",), ("--config", "{cfg:transport_type}"), "transport.lease_ms"),
    Row(("router",), ("--config", "{cfg:transport_value}"), "lease_ms"),
    Row(("router",), ("--config", "{cfg:not_utf8}"), "not valid TOML"),
    Row(("router",), ("--set", "lease_ms"), "--set"),
    Row(("router",), ("--tls-ca", "ca.pem"), "--tls-ca"),
    Row(("router",), ("--tls-ca", MISSING, "--tls-cert", MISSING, "--tls-key", MISSING), "tls_ca"),
    Row(("router",), ("--access-control", "acl.json5"), "--access-control"),
    # covis certs
    Row(("certs",), ("--swarm", "s", "--out", "{tmp}/c"), "--agents"),
    Row(("certs",), ("--swarm", "S!", "--agents", "2", "--out", "{tmp}/c"), "--swarm"),
    Row(("certs",), ("--swarm", "s", "--agents", "two", "--out", "{tmp}/c"), "--agents"),
    Row(("certs",), ("--swarm", "s", "--ids", "a0,,a1", "--out", "{tmp}/c"), "--ids[1]"),
    Row(("certs",), ("--swarm", "s", "--agents", "2", "--out", "{cfg:invalid}"), "--out"),
    Row(("certs",), ("--swarm", "s", "--agents", "2", "--out", "{tmp}/c", "--days", "-3"), "--days"),
    # covis sim
    Row(("sim",), ("--agents", "0"), "--agents"),
    Row(("sim",), ("--zenoh-listen", "tcp/x"), "--zenoh-listen[0]"),
    Row(("sim",), ("--config", MISSING), "no-such-file.toml"),
    Row(("sim",), ("--config", "{cfg:invalid}"), "not valid TOML"),
    Row(("sim",), ("--config", "{cfg:sim_unknown}"), "sim.bogus_key"),
    Row(("sim",), ("--config", "{cfg:sim_type}"), "sim.camera.fx_px"),
    Row(("sim",), ("--config", "{cfg:transport_type}"), "transport.lease_ms"),
    Row(("sim",), ("--set", "sim.camera.fx_px=wide"), "sim.camera.fx_px"),
    # covis agent
    Row(("agent",), ("--goal", "1,2,1"), "--id"),
    Row(AGENT, ("--goal", "1,2"), "--goal"),
    Row(AGENT, ("--zenoh-connect", "tcp/1.2.3.4"), "--zenoh-connect[0]"),
    Row(AGENT, ("--config", MISSING), "no-such-file.toml"),
    Row(AGENT, ("--config", "{cfg:invalid}"), "not valid TOML"),
    Row(AGENT, ("--config", "{cfg:agent_unknown}"), "agent.bogus_key"),
    Row(AGENT, ("--config", "{cfg:agent_type}"), "agent.loops.comm_rate_hz"),
    Row(AGENT, ("--config", "{cfg:transport_unknown}"), "transport.bogus_key"),
    Row(AGENT, ("--set", "agent.loops.comm_rate_hz=-1"), "comm_rate_hz"),
    # covis launch / demo
    Row(("launch",), ("--agents", "x"), "--agents"),
    Row(("launch",), ("--config", MISSING), "no-such-file.toml"),
    Row(("launch",), ("--config", "{cfg:invalid}"), "not valid TOML"),
    Row(("launch",), ("--config", "{cfg:agent_unknown}"), "agent.bogus_key"),
    Row(("launch",), ("--set", "sim.camera_rate_hz=-3"), "camera_rate_hz"),
    Row(("demo",), ("--seed", "one"), "--seed"),
    # covis bench
    Row(("bench",), ("nosuch",), "nosuch"),
    Row(("bench", "fuzz"), ("--inputs", "0"), "--inputs"),
    Row(("bench", "fuzz"), ("--config-inputs", "-5"), "--config-inputs"),
    Row(("bench", "fuzz"), ("--target", "toaster"), "--target"),
    Row(("bench", "protocol"), ("--reps", "many"), "--reps"),
    Row(("bench", "collision"), ("--reps", "0"), "--reps"),
]
# The first row of each command also runs as a real process.
PROCESS_ROWS = list({row.command: row for row in reversed(ROWS) if isinstance(row, Row)}.values())


def available(row: Row) -> bool:
    if row.command[0] == "bench":
        name = row.command[1] if len(row.command) > 1 else None
        module = BENCHES[name][0] if name in BENCHES else None
    else:
        module = COMMANDS[row.command[0]][0]
    if module is None:
        return True  # the group itself (covis bench NAME with a bad NAME)
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name == module:
            return False
        raise
    return True


def materialise(row: Row, tmp_path) -> list[str]:
    args = []
    for arg in (*row.command, *row.argv):
        for name, text in CONFIGS.items():
            token = f"{{cfg:{name}}}"
            if token in arg:
                path = tmp_path / f"{name}.toml"
                path.write_bytes(text if isinstance(text, bytes) else text.encode())
                arg = arg.replace(token, str(path))
        args.append(arg.replace("{tmp}", str(tmp_path)))
    return args


def check_one_line(stderr: str, expect: str) -> None:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("covis"), lines[0]
    assert expect in lines[0], lines[0]
    assert "Traceback" not in stderr


@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.id if isinstance(r, Row) else None)
def test_bad_input_is_one_line_naming_the_field_and_exit_2(row, tmp_path, capsys):
    if not available(row):
        pytest.skip(f"covis {' '.join(row.command)} is not in this build")
    try:
        code = main(materialise(row, tmp_path))
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    captured = capsys.readouterr()
    assert code == 2, (captured.out, captured.err)
    check_one_line(captured.err, row.expect)


@pytest.mark.parametrize("row", PROCESS_ROWS, ids=lambda r: r.id)
def test_bad_input_as_a_real_process(row, tmp_path):
    if not available(row):
        pytest.skip(f"covis {' '.join(row.command)} is not in this build")
    out = subprocess.run([sys.executable, "-m", "launch_scripts.cli", *materialise(row, tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out
    check_one_line(out.stderr, row.expect)
