"""Nearest point within a short distance, by a uniform grid (for the planner's clearance checks).

The static check asks, for a few hundred points along the candidates' paths, whether any
observed surface point lies nearer than the vehicle's clearance (~0.4 m): in the current depth
image (~3,000 points) and in the obstacle memory (~10,000). A k-d tree answers that, but it is
rebuilt for every planning step (new image, new memory) and its build costs more than all the
queries (0.6-0.8 ms for the memory). Queries bounded by a radius ``r`` need far less: points
hashed into cubes of side ``r`` (one linear pass), and each query looks at the 27 cubes around
it, which hold every point within ``r``.

:class:`PointGrid` answers ``query(x, k=1, distance_upper_bound=r)`` as
``scipy.spatial.cKDTree`` does for that case (the distance to the nearest point if it is below
``r``, else inf, with the index), computing squared distances in the tree's order, so the
answers are the same; a test checks that against cKDTree. The grid is built on the first query
of a radius and kept for later queries with the same radius.
"""

from __future__ import annotations

import math

import numpy as np

from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit
from protocol.errors import InputError

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK21 = (1 << _BITS) - 1
_GOLDEN = 0x9E3779B97F4A7C15


def _cell_key(ix, iy, iz):
    return ((ix + _OFFSET) << (2 * _BITS)) | ((iy + _OFFSET) << _BITS) | (iz + _OFFSET)


def hash_slot(key, mask):
    """Slot of a non-negative int64 key in an open-addressing table of ``mask + 1`` (a power of
    two) slots: Fibonacci hashing (a wrapping 64-bit multiply, high bits kept)."""
    return int((np.uint64(key) * np.uint64(_GOLDEN)) >> np.uint64(32)) & mask


def _build(points, cell):
    """Hash table of the occupied cubes ``(key, start, count)`` and the points grouped by cube
    (``order``: their original indices), in two linear passes (count, then place)."""
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        ix = min(max(np.int64(math.floor(points[i, 0] / cell)), -_OFFSET), _OFFSET - 1)
        iy = min(max(np.int64(math.floor(points[i, 1] / cell)), -_OFFSET), _OFFSET - 1)
        iz = min(max(np.int64(math.floor(points[i, 2] / cell)), -_OFFSET), _OFFSET - 1)
        keys[i] = _cell_key(ix, iy, iz)
    size = 1
    while size < 2 * n + 2:
        size *= 2
    mask = size - 1
    t_key = np.full(size, -1, dtype=np.int64)
    t_start = np.zeros(size, dtype=np.int64)
    t_count = np.zeros(size, dtype=np.int64)
    slot_of = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = keys[i]
        s = hash_slot(k, mask)
        while t_key[s] >= 0 and t_key[s] != k:
            s = (s + 1) & mask
        t_key[s] = k
        t_count[s] += 1
        slot_of[i] = s
    total = 0
    for s in range(size):
        t_start[s] = total
        total += t_count[s]
    fill = t_start.copy()
    pts = np.empty((n, 3))
    order = np.empty(n, dtype=np.int64)
    for i in range(n):  # in index order within each cube
        r = fill[slot_of[i]]
        fill[slot_of[i]] = r + 1
        pts[r, 0] = points[i, 0]
        pts[r, 1] = points[i, 1]
        pts[r, 2] = points[i, 2]
        order[r] = i
    return t_key, t_start, t_count, pts, order


def _query(queries, cell, radius_sq, first_only, t_key, t_start, t_count, pts, order, gap, index):
    """Per query: the distance to the nearest point if its square is below ``radius_sq`` (else
    inf), and its index; ``first_only``: stop at the first point below (any point, not the nearest)."""
    mask = t_key.shape[0] - 1
    for q in range(queries.shape[0]):
        x, y, z = queries[q, 0], queries[q, 1], queries[q, 2]
        cx = np.int64(math.floor(x / cell))
        cy = np.int64(math.floor(y / cell))
        cz = np.int64(math.floor(z / cell))
        best = radius_sq
        found = -1
        for ix in range(cx - 1, cx + 2):
            for iy in range(cy - 1, cy + 2):
                for iz in range(cz - 1, cz + 2):
                    if not (-_OFFSET <= ix < _OFFSET and -_OFFSET <= iy < _OFFSET and -_OFFSET <= iz < _OFFSET):
                        continue
                    k = _cell_key(ix, iy, iz)
                    s = hash_slot(k, mask)
                    while t_key[s] >= 0 and t_key[s] != k:
                        s = (s + 1) & mask
                    if t_key[s] < 0:
                        continue
                    for r in range(t_start[s], t_start[s] + t_count[s]):
                        dx = x - pts[r, 0]
                        dy = y - pts[r, 1]
                        dz = z - pts[r, 2]
                        d = dx * dx
                        d += dy * dy
                        d += dz * dz  # summed as scipy's cKDTree does
                        if d < best or (d == best and found >= 0 and order[r] < found):
                            best = d
                            found = order[r]
                            if first_only:
                                break
                    if first_only and found >= 0:
                        break
                if first_only and found >= 0:
                    break
            if first_only and found >= 0:
                break
        gap[q] = math.sqrt(best) if found >= 0 else np.inf
        index[q] = found


if HAVE_NUMBA:
    _cell_key = _jit()(_cell_key)
    hash_slot = _jit()(hash_slot)
    _build = _jit()(_build)
    _query = _jit()(_query)


class PointGrid:
    """Points ``(n, 3)`` for nearest-within-radius queries (see the module docstring).

    Only ``query(x, k=1, distance_upper_bound=r)`` with a finite ``r > 0`` is offered. Without
    numba it falls back to ``scipy.spatial.cKDTree``.
    """

    def __init__(self, points: np.ndarray):
        pts = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 3))
        self.data = pts
        self.n = pts.shape[0]
        self._grids: dict[float, tuple] = {}

    def query(self, x, k: int = 1, distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """``(distance (q,), index (q,))`` of the nearest point below ``distance_upper_bound``, else
        ``(inf, n)``, as ``cKDTree.query`` returns them."""
        r = float(distance_upper_bound)
        if k != 1 or not (np.isfinite(r) and r > 0.0):
            raise InputError("distance_upper_bound", "PointGrid answers k=1 queries with a finite positive bound")
        q = np.ascontiguousarray(np.asarray(x, dtype=float).reshape(-1, 3))
        if not HAVE_NUMBA:  # pragma: no cover
            from scipy.spatial import cKDTree

            return cKDTree(self.data).query(q, k=1, distance_upper_bound=r)
        gap, index = self._run(q, r, first_only=False)
        index[index < 0] = self.n
        return gap, index

    def any_within(self, x, distance: float) -> np.ndarray:
        """``(q,)`` bool: some point is nearer than ``distance`` (strictly; as ``query`` finding one)."""
        r = float(distance)
        if not (np.isfinite(r) and r > 0.0):
            raise InputError("distance", "must be finite and positive")
        q = np.ascontiguousarray(np.asarray(x, dtype=float).reshape(-1, 3))
        if not HAVE_NUMBA:  # pragma: no cover
            return np.isfinite(self.query(q, distance_upper_bound=r)[0])
        return self._run(q, r, first_only=True)[1] >= 0

    def _run(self, q: np.ndarray, r: float, first_only: bool) -> tuple[np.ndarray, np.ndarray]:
        # Cubes a little larger than r: a point nearer than r is then at most one cube away along
        # each axis even after the rounding of coordinate / cube.
        cell = r * (1.0 + 1e-9)
        grid = self._grids.get(r)
        if grid is None:
            grid = self._grids[r] = _build(self.data, cell)
        gap = np.empty(q.shape[0])
        index = np.empty(q.shape[0], dtype=np.int64)
        _query(q, cell, r**2, first_only, *grid, gap, index)
        return gap, index


def warm_up() -> None:
    """Compile (or load from numba's cache) the grid's kernels."""
    if HAVE_NUMBA:
        PointGrid(np.zeros((2, 3))).query(np.zeros((1, 3)), distance_upper_bound=1.0)
