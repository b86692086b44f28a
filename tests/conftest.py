"""Shared test fixtures."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
# ../shared/reference beside the checkout (CI provides it at the same place).
SHARED_REFERENCE = REPO.parent / "shared" / "reference"


def pytest_configure(config: pytest.Config) -> None:
    """Compile (or load) every numba kernel once, before any test, so that the processes the tests
    start find them in the on-disk cache instead of compiling them at the same time. The agent's
    two halves and the simulator's kernels compile in separate processes side by side (about 30 s
    on a fresh clone instead of 55 s). Only in the main pytest process: pytest-xdist's workers
    start after it and load from the cache."""
    if hasattr(config, "workerinput") or config.option.collectonly:
        return
    from agent.warmup import agent_parts, warm_up_in_parallel
    from sim_world.dynamics_kernel import warm_up as warm_up_sim

    parts = [*agent_parts(), warm_up_sim]
    try:
        warm_up_in_parallel(parts, jobs=2)
    except Exception as err:  # e.g. no process pool here: the same parts in this process instead
        warnings.warn(f"parallel kernel warm-up failed ({type(err).__name__}: {err}); warming up in-process",
                      stacklevel=1)
        for part in parts:
            part()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)


@pytest.fixture
def shared_reference() -> Path:
    if not SHARED_REFERENCE.is_dir():
        pytest.fail(f"reference data not found at {SHARED_REFERENCE}")
    return SHARED_REFERENCE
