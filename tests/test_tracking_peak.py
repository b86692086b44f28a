"""The recent peak tracking error: a windowed maximum, against a brute-force scan."""

from __future__ import annotations

import numpy as np
import pytest

from agent.tracking_peak import TrackingPeak

S = 1_000_000_000


def test_the_peak_equals_the_maximum_of_the_samples_inside_the_window():
    rng = np.random.default_rng(3)
    peak = TrackingPeak(window_s=2.0)
    times = np.cumsum(rng.integers(S // 50, S // 2, 400))
    errors = rng.exponential(0.05, 400)
    errors[rng.random(400) < 0.05] = np.nan  # no estimate at that step: ignored
    ends = np.append(times[1:], times[-1] + 3 * S)
    for i, (t, e) in enumerate(zip(times, errors, strict=True)):
        peak.add(int(t), float(e))
        for now in (int(t), int(t + ends[i]) // 2):  # at the sample and before the next one
            inside = (times[: i + 1] > now - 2 * S) & ~np.isnan(errors[: i + 1])
            expected = float(errors[: i + 1][inside].max()) if inside.any() else 0.0
            assert peak.peak(now) == expected


def test_an_old_peak_is_forgotten_after_the_window_and_a_clear_forgets_all():
    peak = TrackingPeak(window_s=1.0)
    peak.add(0, 0.4)
    peak.add(S // 2, 0.1)
    assert peak.peak(S // 2) == 0.4
    assert peak.peak(S) == 0.1  # the 0.4 of t = 0 is exactly one window old: out
    assert peak.peak(2 * S) == 0.0
    peak.add(3 * S, -0.2)  # a distance is never negative: clamped
    assert peak.peak(3 * S) == 0.0
    peak.add(3 * S, 0.3)
    peak.clear()
    assert peak.peak(3 * S) == 0.0
    with pytest.raises(ValueError, match="window_s"):
        TrackingPeak(0.0)
