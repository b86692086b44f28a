"""The candidate governor: AIMD on the step duration, bounded, and a no-op when disabled."""

from __future__ import annotations

import pytest

from agent.candidate_governor import CandidateGovernor, GovernorConfig
from protocol.errors import ConfigError

BUDGET = 0.1


def test_long_steps_shrink_the_count_geometrically_down_to_the_floor():
    gov = CandidateGovernor(100, GovernorConfig(target_share=0.5, decrease=0.75, min_candidates=20, start_low=False))
    assert gov.count == 100
    counts = [gov.update(0.08, BUDGET) for _ in range(8)]  # 80 ms > 50 ms target
    assert counts == [75, 56, 42, 31, 23, 20, 20, 20]


def test_short_steps_grow_it_additively_up_to_the_configured_count():
    gov = CandidateGovernor(100, GovernorConfig(increase=4, min_candidates=20))
    assert gov.count == 20  # it starts at the floor (start_low)
    counts = [gov.update(0.01, BUDGET) for _ in range(25)]  # 10 ms < 25 ms (half the target)
    assert counts[:3] == [24, 28, 32] and counts[-1] == 100 and max(counts) == 100


def test_steps_within_the_band_keep_the_count():
    gov = CandidateGovernor(100, GovernorConfig(start_low=False))
    gov.update(0.07, BUDGET)
    kept = gov.count
    assert [gov.update(0.04, BUDGET) for _ in range(5)] == [kept] * 5  # 25 ms <= 40 ms <= 50 ms


def test_a_step_time_that_scales_with_the_count_settles_inside_the_band():
    """A simulated computer on which a step costs 5 ms plus 0.9 ms per candidate: 95 ms at 100.
    The count settles where steps take 25-50 ms, and stays there."""
    gov = CandidateGovernor(100)
    durations = []
    for _ in range(200):
        step = 0.005 + 0.0009 * gov.count
        durations.append(step)
        gov.update(step, BUDGET)
    assert all(0.025 <= d <= 0.05 for d in durations[-100:])
    assert 22 <= gov.count <= 50


def test_disabled_or_a_small_configured_count():
    off = CandidateGovernor(100, GovernorConfig(enabled=False))
    assert off.count == 100  # disabled: the configured count from the first step
    assert [off.update(1.0, BUDGET) for _ in range(3)] == [100, 100, 100]
    small = CandidateGovernor(8, GovernorConfig(min_candidates=20))  # the floor never exceeds the count
    assert small.update(1.0, BUDGET) == 8 and small.update(0.0, BUDGET) == 8


@pytest.mark.parametrize("field, value", [("target_share", 0.0), ("decrease", 1.0), ("increase", 0),
                                          ("min_candidates", 0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        GovernorConfig(**{field: value})
