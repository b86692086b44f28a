"""A uniform grid over the feature map: points sorted by cubic cell, with each cell's bounding sphere.

The information kernel culls whole cells against each candidate's and each pose's view
(:mod:`agent.information_kernel`). Points are sorted by a stable counting sort (compiled) over
the grid's cells, or by argsort when the grid would have more than ``_MAX_GRID_KEYS`` cells (a
huge, sparse map); both give the same result. A cell's sphere is the one around the bounding box
of its points (centre and half diagonal), so it holds every point of the cell.
"""

from __future__ import annotations

import math

import numpy as np

from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit


def _bounds(pts):
    """Per-axis minimum and maximum of ``pts (n >= 1, 3)``."""
    lo = pts[0].copy()
    hi = pts[0].copy()
    for p in range(1, pts.shape[0]):
        for a in range(3):
            lo[a] = min(lo[a], pts[p, a])
            hi[a] = max(hi[a], pts[p, a])
    return lo, hi


def _grid_counting_sort(pts, lo, cell_m, dims):
    """Points sorted by cell (a stable counting sort over the ``dims`` grid from ``lo``), with each
    non-empty cell's start, count, and the centre and radius of the bounding box of its points."""
    n = pts.shape[0]
    n_keys = dims[0] * dims[1] * dims[2]
    key = np.empty(n, dtype=np.int64)
    count = np.zeros(n_keys, dtype=np.int64)
    for p in range(n):
        i = min(math.floor((pts[p, 0] - lo[0]) / cell_m), dims[0] - 1)
        j = min(math.floor((pts[p, 1] - lo[1]) / cell_m), dims[1] - 1)
        k = min(math.floor((pts[p, 2] - lo[2]) / cell_m), dims[2] - 1)
        key[p] = (i * dims[1] + j) * dims[2] + k
        count[key[p]] += 1
    first = np.empty(n_keys, dtype=np.int64)
    total = 0
    n_used = 0
    for k in range(n_keys):
        first[k] = total
        total += count[k]
        n_used += count[k] > 0
    out = np.empty((n, 3))
    fill = first.copy()
    for p in range(n):  # stable: points keep their input order within a cell
        d = fill[key[p]]
        out[d, 0], out[d, 1], out[d, 2] = pts[p, 0], pts[p, 1], pts[p, 2]
        fill[key[p]] = d + 1
    start = np.empty(n_used, dtype=np.int64)
    cnt = np.empty(n_used, dtype=np.int64)
    centre = np.empty((n_used, 3))
    radius = np.empty(n_used)
    c = 0
    for k in range(n_keys):
        if count[k] == 0:
            continue
        start[c], cnt[c] = first[k], count[k]
        r2 = 0.0
        for a in range(3):
            blo = bhi = out[first[k], a]
            for d in range(first[k] + 1, first[k] + count[k]):
                blo = min(blo, out[d, a])
                bhi = max(bhi, out[d, a])
            centre[c, a] = (blo + bhi) / 2.0
            r2 += (bhi - blo) ** 2
        radius[c] = math.sqrt(r2) / 2.0
        c += 1
    return out, centre, radius, start, cnt


if HAVE_NUMBA:
    _bounds = _jit()(_bounds)
    _grid_counting_sort_jit = _jit()(_grid_counting_sort)

_MAX_GRID_KEYS = 1 << 21  # larger (sparse, huge) grids are sorted by argsort instead of counting


def build_grid(points_W: np.ndarray, cell_m: float):
    """Sort points into cubic cells of ``cell_m``; per non-empty cell the centre and radius of
    the bounding box of its points. Returns ``(points_sorted, centre (C, 3), radius (C,), start, count)``.
    Points with a non-finite coordinate are left out.
    """
    pts = np.ascontiguousarray(points_W, dtype=float)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():  # never seen, and a NaN cell index would write outside the compiled sort's arrays
        pts = np.ascontiguousarray(pts[finite])
    if pts.shape[0] == 0:
        return pts, np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    lo, hi = _bounds(pts) if HAVE_NUMBA else (pts.min(axis=0), pts.max(axis=0))
    dims = np.floor((hi - lo) / cell_m).astype(np.int64) + 1
    if HAVE_NUMBA and int(np.prod(dims)) <= _MAX_GRID_KEYS:
        return _grid_counting_sort_jit(pts, lo, float(cell_m), dims)
    ijk = np.minimum(np.floor((pts - lo) / cell_m).astype(np.int64), dims - 1)
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    pts, key = np.ascontiguousarray(pts[order]), key[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[start, key.size])
    box_lo = np.minimum.reduceat(pts, start, axis=0)
    box_hi = np.maximum.reduceat(pts, start, axis=0)
    return (pts, np.ascontiguousarray((box_lo + box_hi) / 2.0), np.linalg.norm(box_hi - box_lo, axis=1) / 2.0,
            start.astype(np.int64), count.astype(np.int64))


def single_cell(points_W: np.ndarray):
    """All points in one unbounded cell: what :func:`build_grid` gives when culling is off."""
    pts = np.ascontiguousarray(points_W, dtype=float)
    return pts, np.zeros((1, 3)), np.array([np.inf]), np.zeros(1, dtype=np.int64), np.array([pts.shape[0]])
