"""A short memory of earlier depth views: free space the vehicle saw but no longer sees.

The depth check (:func:`agent.collision.static_free`) trusts what the current image shows and
treats the rest as unknown. Near a goal that lies below (or above) the camera's vertical field
of view this leaves an agent stuck: a multirotor cannot pitch its camera down, so a stop at a
goal 0.45 m below and 0.45 m ahead fails the check from every yaw, although the agent saw
that very space free a second earlier on its way in (9 of Table III's 11 failures at
``b908a00``, each an agent hovering 0.4-0.7 m from its goal until the time limit). A real
planner keeps a local map of free space; this is the smallest one that does the job: a
keyframe of the depth stream every ``keyframe_period_s`` over the last ``horizon_s``, each
with the camera's pose at capture in the VIO frame V. A point that the current image cannot
judge is free if one of these views showed it free by the same rule as the current image (in
view with its footprint, nearer than the depth there less the clearance, and clear of that
view's surfaces). What the current image shows blocked stays blocked, so a view can only add
free space the vehicle has observed itself.

Why V: the VIO frame is smooth over seconds, so the keyframes stay where they were seen when
an alignment correction moves W; they are handed out in W through the current correction, as
:mod:`agent.obstacle_memory` does with its points. The horizon is that memory's by default, so
surfaces near a remembered free region are also in the obstacle memory's clearance check.

While the agent's VIO reports FAILED, keyframes are neither kept nor handed out (the agent
clears the memory): its estimate then drifts by decimetres a second, and a view placed by it
could free space that is not free.

Assumption: the scene is static over the horizon. Other vehicles are not (they are kept apart
by the inter-agent check on their shared trajectories, not by depth).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from agent.collision import DepthView
from protocol.config import require
from protocol.messages import DepthImage


@dataclass(frozen=True)
class ViewMemoryConfig:
    """``horizon_s``: how long a keyframe is kept (0 disables the memory). ``keyframe_period_s``:
    an image becomes a keyframe when it is at least this much newer than the last one.
    ``max_views``: cap on the keyframes kept (the oldest go first)."""

    horizon_s: float = 3.0
    keyframe_period_s: float = 0.3
    max_views: int = 10

    def __post_init__(self) -> None:
        require(self.horizon_s >= 0.0, "horizon_s", "must be non-negative")
        require(self.keyframe_period_s > 0.0, "keyframe_period_s", "must be positive")
        require(self.max_views >= 1, "max_views", "must be at least 1")


class ViewMemory:
    """Keyframes of the depth stream, in V (see the module docstring)."""

    def __init__(self, config: ViewMemoryConfig | None = None):
        self.config = config or ViewMemoryConfig()
        self._views: collections.deque[tuple[int, DepthView]] = collections.deque()  # (stamp, view in V), oldest first

    def add(self, msg: DepthImage, T_V_B: np.ndarray) -> bool:
        """Keep ``msg`` (taken with the body at ``T_V_B``) if it is due as a keyframe; True if kept."""
        cfg = self.config
        if cfg.horizon_s <= 0.0:
            return False
        if self._views and msg.stamp_ns - self._views[-1][0] < cfg.keyframe_period_s * 1e9:
            return False  # also drops out-of-order images: a keyframe is never older than the last
        self._views.append((msg.stamp_ns, DepthView.from_message(msg, T_V_B)))  # "W" of this view is V
        while len(self._views) > cfg.max_views:
            self._views.popleft()
        return True

    def views_W(self, now_ns: int, T_W_V: np.ndarray, before_ns: int | None = None) -> tuple[DepthView, ...]:
        """The keyframes within the horizon in W, newest first, forgetting older ones.

        ``before_ns``: only keyframes taken strictly before this stamp (the current image, which
        the planner already has, is not handed out twice).
        """
        oldest = now_ns - int(self.config.horizon_s * 1e9)
        while self._views and self._views[0][0] < oldest:
            self._views.popleft()
        T = np.asarray(T_W_V, dtype=float)
        return tuple(view.moved(T @ view.T_W_C) for stamp, view in reversed(self._views)
                     if before_ns is None or stamp < before_ns)

    def clear(self) -> None:
        """Forget every keyframe (the owner's VIO failed: they can no longer be placed)."""
        self._views.clear()

    def __len__(self) -> int:
        return len(self._views)
