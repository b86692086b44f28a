"""The largest recent tracking error of one vehicle: how far it flies off its own plan.

Two vehicles keep their distance through their *plans*: each checks its candidates against the
trajectories its neighbours shared. But neither vehicle flies its plan exactly: the measured
position trails the reference by the tracking error, 0.1-0.16 m each for the simulated
PX4-like vehicle when a busy CPU delays its setpoints (``covis bench soak``, 8 agents on 2
cores), where two plans kept ``d_safe + 0.1 m`` and the vehicles came 0.48 m close. So each
agent measures its own error at every planning step, keeps the peak of the last
``window_s``, shares it in every plan it publishes (``TrajectoryPlan.tracking_peak_m``), and
the separation that two plans must keep grows by both peaks
(:func:`agent.planner.required_separation`).

The peak rather than the current value: the error of the next seconds is what matters, and
the recent peak is the best bound on it that the vehicle has. Pure: times come in as
arguments.
"""

from __future__ import annotations

import math
from collections import deque


class TrackingPeak:
    """The maximum of the tracking errors sampled in the last ``window_s`` seconds.

    Times must not go back (one agent's planning steps): a query forgets what is older than
    its window, for every later query too.
    """

    def __init__(self, window_s: float) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window_s must be positive, got {window_s}")
        self._window_ns = round(window_s * 1e9)
        # (t_ns, error_m), with errors strictly decreasing from the left: a sample older and
        # smaller than a later one can never be the peak again (the monotonic-queue maximum).
        self._samples: deque[tuple[int, float]] = deque()

    def add(self, t_ns: int, error_m: float) -> None:
        """Record the error ``error_m`` (m) measured at ``t_ns``; a non-finite value is ignored."""
        if not math.isfinite(error_m):
            return
        error_m = max(0.0, float(error_m))
        while self._samples and self._samples[-1][1] <= error_m:
            self._samples.pop()
        self._samples.append((t_ns, error_m))

    def peak(self, now_ns: int) -> float:
        """The largest error sampled in ``(now_ns - window_s, now_ns]`` (m); 0 if none."""
        while self._samples and self._samples[0][0] <= now_ns - self._window_ns:
            self._samples.popleft()
        return self._samples[0][1] if self._samples else 0.0

    def clear(self) -> None:
        self._samples.clear()
