"""Compiled (numba) steps of :class:`agent.obstacle_memory.ObstacleMemory.add`.

The memory takes one depth image per camera frame (10-20 Hz) and holds ~10,000 cubes; the
numpy path spends ~0.7 ms per image in some twenty array passes, most of them over the whole
memory. These two kernels do the same work in two passes:

* :func:`near_surface_points_C`: back-projection of the pixels with a return and the
  near-range filter, in one loop over the image (no pixel grids, no temporaries);
* :func:`merge_in_order`: the in-order merge, i.e. the image's cubes (sorted, the last point
  of each) replace the remembered ones, appended after the rest: membership by a small
  open-addressing hash table of the image's cubes, so the pass over the memory is linear.

Both use the arithmetic of the numpy path operation for operation (no fast-math: IEEE results
are the same), so the memory is bit-identical to it; tests check that on recorded flights'
images. The frame change between them stays in numpy (:func:`agent.geometry.transform_points`),
whose einsum has its own summation order.
"""

from __future__ import annotations

import math

import numpy as np

from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit
from agent.point_grid import hash_slot


def _near_surface_points_C(depth, fx, fy, cx, cy, max_range, near_range):
    """``(k, 3)`` points in C of the pixels with a return ``0 < d < max_range`` within ``near_range``."""
    h, w = depth.shape
    out = np.empty((h * w, 3))
    n = 0
    for v in range(h):
        for u in range(w):
            d = np.float64(depth[v, u])
            if not (math.isfinite(d) and d > 0.0 and d < max_range):
                continue
            x = (u + 0.5 - cx) / fx * d
            y = (v + 0.5 - cy) / fy * d
            if math.sqrt(x * x + y * y + d * d) <= near_range:
                out[n, 0] = x
                out[n, 1] = y
                out[n, 2] = d
                n += 1
    return out[:n]


def _merge_in_order(p_V, voxel, offset, max_index, mem_keys, mem_stamps, mem_points, stamp):
    """The in-order merge of :meth:`ObstacleMemory.add`: ``(keys, stamps, points)``, uncapped."""
    n = p_V.shape[0]
    new_keys = np.empty(n, dtype=np.int64)
    bits = np.int64(21)
    for i in range(n):
        packed = np.int64(0)
        for a in range(3):
            c = np.int64(math.floor(p_V[i, a] / voxel)) + offset
            c = min(max(c, np.int64(0)), max_index)
            packed = (packed << bits) | c if a else c
        new_keys[i] = packed
    order = np.argsort(new_keys, kind="mergesort")  # stable: ties keep image order
    # The last point of each distinct cube, in key order.
    uniq = np.empty(n, dtype=np.int64)
    fresh = np.empty(n, dtype=np.int64)
    u = 0
    for r in range(n):
        k = new_keys[order[r]]
        if r + 1 < n and new_keys[order[r + 1]] == k:
            continue
        uniq[u] = k
        fresh[u] = order[r]
        u += 1
    size = 1
    while size < 2 * u + 2:
        size *= 2
    mask = size - 1
    table = np.full(size, -1, dtype=np.int64)  # slot -> index into uniq
    for j in range(u):
        s = hash_slot(uniq[j], mask)
        while table[s] >= 0:
            s = (s + 1) & mask
        table[s] = j
    m = mem_keys.shape[0]
    keys = np.empty(m + u, dtype=np.int64)
    stamps = np.empty(m + u, dtype=np.int64)
    points = np.empty((m + u, 3))
    q = 0
    for i in range(m):
        k = mem_keys[i]
        s = hash_slot(k, mask)
        found = False
        while table[s] >= 0:
            if uniq[table[s]] == k:
                found = True
                break
            s = (s + 1) & mask
        if found:
            continue
        keys[q] = k
        stamps[q] = mem_stamps[i]
        points[q, 0] = mem_points[i, 0]
        points[q, 1] = mem_points[i, 1]
        points[q, 2] = mem_points[i, 2]
        q += 1
    for j in range(u):
        keys[q] = uniq[j]
        stamps[q] = stamp
        f = fresh[j]
        points[q, 0] = p_V[f, 0]
        points[q, 1] = p_V[f, 1]
        points[q, 2] = p_V[f, 2]
        q += 1
    return keys[:q], stamps[:q], points[:q]


if HAVE_NUMBA:
    near_surface_points_C = _jit()(_near_surface_points_C)
    merge_in_order = _jit()(_merge_in_order)
else:  # pragma: no cover - the numpy path of ObstacleMemory is used instead
    near_surface_points_C = merge_in_order = None


def warm_up() -> None:
    """Compile (or load from numba's cache) both kernels; the depth image writable and read-only
    (as a decoded message delivers it)."""
    if not HAVE_NUMBA:
        return
    d = np.full((2, 2), 1.0, dtype=np.float32)
    p = near_surface_points_C(d, 1.0, 1.0, 1.0, 1.0, 10.0, 4.0)
    d.flags.writeable = False
    near_surface_points_C(d, 1.0, 1.0, 1.0, 1.0, 10.0, 4.0)
    merge_in_order(p, 0.1, np.int64(1 << 20), np.int64((1 << 21) - 1), np.zeros(0, dtype=np.int64),
                   np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.int64(1))
