"""A short memory of the surfaces the depth camera saw, for collision checks near the vehicle.

The planner's depth check trusts only what the current image shows: space beside the image is
unknown. Very close to the vehicle that rule cannot be enforced (a body-sized footprint there
spans most of the image), so a vehicle turning around a corner would graze it: the corner has
just left the view (seen in the room world). Real planners keep a local map for this; this is
the smallest one that works: the surface points seen within ``near_range_m`` of the camera
during the last ``horizon_s`` seconds, one per ``voxel_m`` cube (the most recent observation
of that cube), against which every sampled path point keeps the vehicle's clearance
(Euclidean), in addition to the checks against the current image.

Points are stored in the VIO frame V (the agent's own odometry, smooth over seconds) and handed
out in W through the current persistent correction, so an alignment correction moves them with
the vehicle's own estimate instead of leaving them behind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.collision import surface_points_C
from agent.geometry import transform_points
from agent.obstacle_memory_kernel import merge_in_order, near_surface_points_C
from protocol.config import require
from protocol.messages import DepthImage

_BITS = 21  # per axis in a packed voxel key: +-2^20 voxels (+-100 km at 0.1 m)
_OFFSET = 1 << (_BITS - 1)
_MAX_INDEX = (1 << _BITS) - 1


@dataclass(frozen=True)
class ObstacleMemoryConfig:
    """``horizon_s``: how long a seen surface is remembered (0 disables the memory).
    ``near_range_m``: only surfaces this close to the camera are remembered (the memory is for
    the vehicle's surroundings, not for the far field the current image covers). ``voxel_m``:
    one point is kept per cube of this size. ``max_points``: cap (the oldest cubes go first)."""

    horizon_s: float = 3.0
    near_range_m: float = 4.0
    voxel_m: float = 0.1
    max_points: int = 20000

    def __post_init__(self) -> None:
        require(self.horizon_s >= 0.0, "horizon_s", "must be non-negative")
        require(self.near_range_m > 0.0, "near_range_m", "must be positive")
        require(self.voxel_m > 0.0, "voxel_m", "must be positive")
        require(self.max_points >= 1, "max_points", "must be at least 1")


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One int64 key per point: its ``voxel_m`` cube, packed (21 bits per axis)."""
    ijk = np.floor(np.asarray(points, dtype=float) / voxel_m).astype(np.int64) + _OFFSET
    ijk = np.clip(ijk, 0, (1 << _BITS) - 1)
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def newest_per_key(keys: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Indices of the newest entry of every distinct key (ties: the later index)."""
    order = np.lexsort((np.arange(len(keys)), stamps, keys))
    k = keys[order]
    last = np.ones(len(k), dtype=bool)
    last[:-1] = k[1:] != k[:-1]
    return order[last]


class ObstacleMemory:
    """Surface points of recent depth images in V, one per voxel (see the module docstring).

    ``compiled``: use the numba kernels of :mod:`agent.obstacle_memory_kernel` (default: where
    numba is installed); False keeps the numpy path, which they equal bit for bit.
    """

    def __init__(self, config: ObstacleMemoryConfig | None = None, compiled: bool | None = None):
        self.config = config or ObstacleMemoryConfig()
        self.compiled = merge_in_order is not None if compiled is None else bool(compiled and merge_in_order)
        self._keys = np.zeros(0, dtype=np.int64)
        self._stamps = np.zeros(0, dtype=np.int64)
        self._points_V = np.zeros((0, 3))

    def add(self, msg: DepthImage, T_V_B: np.ndarray) -> None:
        """Remember the near surfaces of ``msg``, taken with the body at ``T_V_B`` (VIO frame)."""
        cfg = self.config
        if cfg.horizon_s <= 0.0:
            return
        if self.compiled:
            p_C = near_surface_points_C(msg.depth_m, float(msg.fx_px), float(msg.fy_px), float(msg.cx_px),
                                        float(msg.cy_px), float(msg.max_range_m), float(cfg.near_range_m))
        else:
            p_C = surface_points_C(msg.depth_m, msg.fx_px, msg.fy_px, msg.cx_px, msg.cy_px, msg.max_range_m)
            p_C = p_C[np.linalg.norm(p_C, axis=1) <= cfg.near_range_m]
        if not len(p_C):
            return
        p_V = transform_points(np.asarray(T_V_B, dtype=float) @ msg.T_B_C, p_C)
        # The memory is kept in time order (stamps non-decreasing), so the cap drops a prefix.
        in_order = not len(self._stamps) or msg.stamp_ns >= self._stamps[-1]
        if in_order and self.compiled:
            keys, stamps, points = merge_in_order(p_V, float(cfg.voxel_m), np.int64(_OFFSET), np.int64(_MAX_INDEX),
                                                  self._keys, self._stamps, self._points_V, np.int64(msg.stamp_ns))
        elif in_order:
            # The usual case, images in time order: the new image's cubes replace the remembered
            # ones and keep its last point per cube, appended. Same result as the general merge
            # below (ties go to the later entry), without sorting the whole memory per image.
            new_keys = voxel_keys(p_V, cfg.voxel_m)
            order = np.argsort(new_keys, kind="stable")
            k = new_keys[order]
            last = np.ones(len(k), dtype=bool)
            last[:-1] = k[1:] != k[:-1]
            uniq, fresh = k[last], order[last]  # sorted distinct cubes, and the last point of each
            at = np.minimum(np.searchsorted(uniq, self._keys), len(uniq) - 1)
            old = uniq[at] != self._keys
            keys = np.concatenate([self._keys[old], uniq])
            stamps = np.concatenate([self._stamps[old], np.full(len(uniq), msg.stamp_ns, dtype=np.int64)])
            points = np.concatenate([self._points_V[old], p_V[fresh]])
        else:
            new_keys = voxel_keys(p_V, cfg.voxel_m)
            keys = np.concatenate([self._keys, new_keys])
            stamps = np.concatenate([self._stamps, np.full(len(p_V), msg.stamp_ns, dtype=np.int64)])
            points = np.concatenate([self._points_V, p_V])
            keep = newest_per_key(keys, stamps)
            keep = keep[np.argsort(stamps[keep], kind="stable")]
            keys, stamps, points = keys[keep], stamps[keep], points[keep]
        cut = max(len(keys) - cfg.max_points, 0)  # the oldest cubes go first
        self._keys, self._stamps, self._points_V = keys[cut:], stamps[cut:], points[cut:]

    def points_W(self, now_ns: int, T_W_V: np.ndarray) -> np.ndarray:
        """Remembered points ``(k, 3)`` in W, forgetting cubes not seen within the horizon."""
        first = int(np.searchsorted(self._stamps, now_ns - int(self.config.horizon_s * 1e9), side="left"))
        if first:  # time order: the cubes not seen within the horizon are a prefix
            self._keys, self._stamps, self._points_V = self._keys[first:], self._stamps[first:], self._points_V[first:]
        if not len(self._points_V):
            return np.zeros((0, 3))
        return transform_points(np.asarray(T_W_V, dtype=float), self._points_V)

    def __len__(self) -> int:
        return len(self._keys)
