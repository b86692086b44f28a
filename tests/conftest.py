"""Shared test fixtures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
# ../shared/reference beside the checkout (CI provides it at the same place).
SHARED_REFERENCE = REPO.parent / "shared" / "reference"


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load) every numba kernel once, before any test, so that the processes the
    tests start find them in the on-disk cache instead of compiling them at the same time."""
    from agent.agent_config import AgentConfig
    from agent.warmup import warm_up

    warm_up(AgentConfig())


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)


@pytest.fixture
def shared_reference() -> Path:
    if not SHARED_REFERENCE.is_dir():
        pytest.fail(f"reference data not found at {SHARED_REFERENCE}")
    return SHARED_REFERENCE
