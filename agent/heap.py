"""Keep the start-up heap out of the garbage collector's way in a real-time process.

CPython's cyclic collector stops every thread of the process while it runs (it holds the
GIL), and a full (generation 2) collection walks every container object the process has.
Compiling the numba kernels leaves a large heap behind: measured after
:func:`agent.warmup.warm_up` in a process with an empty numba cache, 391,000 tracked objects
and **216 ms** of CPU per full collection; with the kernels loaded from the cache, 139,000
objects and 46 ms. The collector starts a full collection by itself whenever enough objects
have survived the younger generations, at a moment nobody chooses: within a planning step,
while the 50 Hz setpoint thread waits for the GIL. On a machine shared by eight agents (each
getting an eighth of a core) 216 ms of CPU is about 1.7 s of wall time, long enough for
PX4's offboard-loss failsafe (an 8-agent soak lost a vehicle to one 2.9 s step, 6 s after
a fresh-compile warm-up).

:func:`settle_heap` collects once, at start-up where a pause costs nothing, then moves every
surviving object into the permanent generation (``gc.freeze``), which later collections
skip. They then walk only what the process allocated since: the run's own state. Nothing is
disabled: garbage made after the call is collected as before. Objects frozen stay alive for
the life of the process, which is what start-up objects (modules, compiled kernels, configs)
do anyway.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class HeapSettled:
    """What :func:`settle_heap` did: the start-up collection's CPU time (ms), the objects it
    freed, and how many objects are now frozen (skipped by every later collection)."""

    collect_cpu_ms: float
    collected: int
    frozen: int

    def as_record(self) -> dict:
        return {"gc_collect_cpu_ms": self.collect_cpu_ms, "gc_collected": self.collected, "gc_frozen": self.frozen}


def settle_heap() -> HeapSettled:
    """Collect all garbage now, then freeze the survivors out of later collections (see the
    module docstring). Call once, after the imports and the warm-up, before the real-time loops
    start; calling it again freezes what was allocated in between."""
    t0 = time.process_time()
    collected = gc.collect()
    ms = (time.process_time() - t0) * 1e3
    gc.freeze()
    return HeapSettled(round(ms, 3), int(collected), int(gc.get_freeze_count()))
