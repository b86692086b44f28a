"""A longer memory of where the own VIO found features: where to look to feed it again.

The planner's map is the VIO's local map (the features tracked over the last second or so)
and the neighbours' (:meth:`agent.core.AgentCore.communicate`). That is the right map for
scoring the next seconds of flight, but it forgets everything behind the vehicle: an agent
that arrives at its goal facing a blank region (the edge of a textured floor, a blank end wall)
has lost its features before it stops, its map is nearly empty, and the hover view
(:mod:`agent.hover_view`) has nothing to turn to. The VIO then fails and drifts, and takes the
hovering vehicle with it (the ``sparse`` world: both agents' goals lie 2 m from the edge of
the textured floor they arrive along, and ``a0`` failed its VIO at its goal in every traced
flight, although it had flown over textured floor all the way).

This memory keeps the landmarks of the own VIO maps over ``horizon_s`` (30 s), one per voxel
of ``voxel_m`` (the newest sighting of each), at most ``max_points`` (the newest first), taken
at most every ``period_s``. It only answers "where were features", for choices of heading; it
never frees space or enters a safety check, so an outdated point can cost a worse view, never
a collision.

Why V, and what it assumes: points are kept in the VIO frame V (placed by the VIO pose of the
map's stamp) and handed out in W through the current correction, as
:mod:`agent.obstacle_memory` does. V must be continuous: a VIO that restarts in a new frame
would leave every older point misplaced (the simulated VIO, like many real ones, re-initialises
in its old frame). Maps that arrive while the VIO reports FAILED are not added: their pose
drifts by decimetres a second. Points added before a failure are kept through it; they are off
by the drift of the failure, which for a heading choice at a few metres is tolerable.

Pure: numpy in, numpy out; the caller passes the stamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.obstacle_memory import newest_per_key, voxel_keys  # the same voxels, one key scheme
from protocol.config import require


@dataclass(frozen=True)
class LandmarkMemoryConfig:
    """``horizon_s``: how long a landmark is remembered (0 disables the memory). ``voxel_m``: one
    landmark is kept per cube of this edge (the newest). ``max_points``: cap (the newest are
    kept). ``period_s``: a VIO map is added when at least this much newer than the last one
    added (a VIO map at camera rate overlaps the previous one almost entirely)."""

    horizon_s: float = 30.0
    voxel_m: float = 0.25
    max_points: int = 3000
    period_s: float = 0.5

    def __post_init__(self) -> None:
        require(self.horizon_s >= 0.0, "horizon_s", "must be non-negative")
        require(self.voxel_m > 0.0, "voxel_m", "must be positive")
        require(self.max_points >= 1, "max_points", "must be at least 1")
        require(self.period_s >= 0.0, "period_s", "must be non-negative")


def add_new_places(base: np.ndarray, extra: np.ndarray, voxel_m: float) -> np.ndarray:
    """``base (n, 3)`` and those points of ``extra (k, 3)`` (same frame, one per voxel) whose voxel
    holds no point of ``base``: the map ``base`` untouched, plus the places only ``extra`` knows."""
    base = np.asarray(base, dtype=float).reshape(-1, 3)
    extra = np.asarray(extra, dtype=float).reshape(-1, 3)
    if not len(extra):
        return base
    if not len(base):
        return extra
    new = ~np.isin(voxel_keys(extra, voxel_m), voxel_keys(base, voxel_m))
    return np.concatenate([base, extra[new]])


class LandmarkMemory:
    """Landmarks of the own VIO maps over a horizon, in V (see the module docstring)."""

    def __init__(self, config: LandmarkMemoryConfig | None = None):
        self.config = config or LandmarkMemoryConfig()
        self._p_V = np.zeros((0, 3))
        self._stamps = np.zeros(0, dtype=np.int64)
        self._last_added_ns: int | None = None

    def add(self, points_B: np.ndarray, T_V_B: np.ndarray, stamp_ns: int) -> bool:
        """Remember the map ``points_B (n, 3)`` (body frame) seen from ``T_V_B`` at ``stamp_ns``
        if it is due (``period_s``); True if added. Older or equal stamps are ignored."""
        cfg = self.config
        if cfg.horizon_s <= 0.0:
            return False
        last = self._last_added_ns
        if last is not None and stamp_ns - last < max(cfg.period_s * 1e9, 1):
            return False
        self._last_added_ns = stamp_ns
        pts = np.asarray(points_B, dtype=float).reshape(-1, 3)
        if len(pts):
            T = np.asarray(T_V_B, dtype=float)
            p_V = pts @ T[:3, :3].T + T[:3, 3]
            self._p_V = np.concatenate([self._p_V, p_V])
            self._stamps = np.concatenate([self._stamps, np.full(p_V.shape[0], stamp_ns, dtype=np.int64)])
            keep = newest_per_key(voxel_keys(self._p_V, cfg.voxel_m), self._stamps)
            self._p_V, self._stamps = self._p_V[keep], self._stamps[keep]
        self._forget(stamp_ns)
        return True

    def _forget(self, now_ns: int) -> None:
        cfg = self.config
        keep = self._stamps >= now_ns - int(cfg.horizon_s * 1e9)
        if keep.sum() > cfg.max_points:
            newest = np.argsort(-self._stamps, kind="stable")[: cfg.max_points]
            keep = np.zeros_like(keep)
            keep[newest] = True
        if not keep.all():
            self._p_V, self._stamps = self._p_V[keep], self._stamps[keep]

    def points_W(self, now_ns: int, T_W_V: np.ndarray) -> np.ndarray:
        """The landmarks within the horizon at ``now_ns``, in W through ``T_W_V``: ``(n, 3)`` m."""
        self._forget(now_ns)
        T = np.asarray(T_W_V, dtype=float)
        return self._p_V @ T[:3, :3].T + T[:3, 3]

    def clear(self) -> None:
        self._p_V = np.zeros((0, 3))
        self._stamps = np.zeros(0, dtype=np.int64)
        self._last_added_ns = None

    def __len__(self) -> int:
        return int(self._p_V.shape[0])
