"""Checkpoints of a running world server, so that ``covis sim --resume`` continues a run.

A simulator that dies (a crash, an OOM kill, an operator's Ctrl-C) should not end an experiment
whose agents are still flying: the agents hold while their inputs are missing (see
:mod:`agent.runtime`), and a resumed world gives them back their vehicles where they were.

What a snapshot holds: the whole :class:`~sim_world.world.World` (clock, vehicle dynamics and
their random streams, VIO drift and feature tracks, collisions: everything that makes the next
frame what it would have been), each simulated autopilot's commander and parameters
(:class:`~sim_world.px4_vehicle.Px4Vehicle`: armed, mode, fail-safe, offboard stream, timers) and
the ground-truth recorder's accumulated visibility. Written every ``period_s`` of simulated time
to ``<record dir>/sim_snapshot.pkl`` by replacing the file atomically, so a kill at any moment
leaves the previous snapshot intact. It costs about 1-2 ms and 1-2 MB per write.

Resuming continues the simulated clock from the snapshot: time stands still while the server is
down, so the autopilots see no gap in their offboard stream (the agents kept streaming; the
first setpoint after the resume arrives on time by the simulated clock) and fly on in OFFBOARD.
The world is rolled back by at most one period; message stamps stay wall-clock and increasing
(the epoch is re-taken at start), so agents accept the resumed stream as newer.

The file is a Python pickle: load only snapshots your own simulator wrote.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.errors import ConfigError

SNAPSHOT_NAME = "sim_snapshot.pkl"
_FORMAT = 1


@dataclass
class SimSnapshot:
    """One checkpoint (see the module docstring)."""

    world: Any  # sim_world.world.World
    vehicles: list[tuple[Any, Any]]  # per endpoint: (Px4Vehicle, Px4Parameters); empty without endpoints
    recorder: dict[str, Any] | None  # TruthRecorder arrays ("seen", "coseen"), if one runs
    format: int = _FORMAT

    @property
    def t_s(self) -> float:
        return float(self.world.t_s)


def snapshot_path(record_dir: str | Path) -> Path:
    return Path(record_dir) / SNAPSHOT_NAME


def capture(world, endpoints=(), recorder=None) -> SimSnapshot:
    """The current state (references, not copies: pickle it before the next step)."""
    vehicles = [(ep.vehicle, ep.params) for ep in endpoints]
    rec = None if recorder is None else {"seen": recorder._seen, "coseen": recorder._coseen}
    return SimSnapshot(world, vehicles, rec)


def save(path: str | Path, snapshot: SimSnapshot) -> int:
    """Write ``snapshot`` atomically (temporary file, then rename); returns the bytes written."""
    path = Path(path)
    data = pickle.dumps(snapshot, protocol=pickle.HIGHEST_PROTOCOL)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)
    return len(data)


def load(path: str | Path, *, world_name: str, agents: tuple[str, ...]) -> SimSnapshot:
    """Read a snapshot of the same world and agents, else raise a ConfigError naming ``--resume``."""
    try:
        with open(path, "rb") as fh:
            snap = pickle.load(fh)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as err:
        raise ConfigError("--resume", f"cannot read the snapshot {path}: {type(err).__name__}: {err}") from None
    if not isinstance(snap, SimSnapshot) or getattr(snap, "format", None) != _FORMAT:
        raise ConfigError("--resume", f"{path} is not a covis world snapshot of format {_FORMAT}")
    w = snap.world
    if w.env.name != world_name or tuple(w.agents) != tuple(agents):
        raise ConfigError("--resume", f"{path} holds world {w.env.name!r} with agents {list(w.agents)}, "
                          f"not {world_name!r} with {list(agents)}")
    return snap


def restore(snapshot: SimSnapshot, endpoints=(), recorder=None) -> None:
    """Put the snapshot's autopilots into fresh ``endpoints`` and its visibility into ``recorder``
    (the world itself is ``snapshot.world``)."""
    if snapshot.vehicles and len(snapshot.vehicles) != len(endpoints):
        raise ConfigError("--resume", f"the snapshot has {len(snapshot.vehicles)} autopilots, "
                          f"this run {len(endpoints)}")
    for ep, (vehicle, params) in zip(endpoints, snapshot.vehicles, strict=False):
        ep.vehicle, ep.params = vehicle, params
    if recorder is not None and snapshot.recorder is not None:
        recorder.world = snapshot.world
        recorder._seen = snapshot.recorder["seen"]
        recorder._coseen = snapshot.recorder["coseen"]


class Snapshotter:
    """A world-server hook that saves a snapshot every ``period_s`` of simulated time."""

    def __init__(self, path: str | Path, world, endpoints=(), recorder=None, period_s: float = 1.0):
        self.path = Path(path)
        self.world = world
        self.endpoints = list(endpoints)
        self.recorder = recorder
        self.period_s = float(period_s)
        self._next_s = world.t_s
        self.saved = 0
        self.failures = 0

    def __call__(self, sim_now_s: float) -> None:
        if sim_now_s < self._next_s:
            return
        self._next_s = sim_now_s + self.period_s
        try:
            save(self.path, capture(self.world, self.endpoints, self.recorder))
            self.saved += 1
        except OSError:  # a full disk must not stop the simulation: the previous snapshot stays
            self.failures += 1
