"""Spatially gated descriptor matching: only features that can be the same landmark are compared.

Features ``i`` of agent a and ``j`` of agent b, each mapped into W through its owner's current
estimate, can only be one landmark if ``|p_a,i - p_b,j| <= radius_m``: after the persistent
correction the two estimates disagree by at most the residual drift. The gated matching is
:func:`agent.matching.match_descriptors` restricted to those candidate pairs (nearest and
second nearest neighbours over the candidates only; see ``allowed`` there, which is the
reference definition). It costs time in proportion to the candidates, not to ``m x n``:

* a pair whose mapped extents (plus the gate) do not overlap is not compared at all;
* otherwise b's features are sorted into a grid of cells of half the gate's size (keys in x,
  y, z order, so the z cells of one column are one contiguous run, found through a dense table
  of cell starts), and each of a's features visits the columns whose rectangle comes within
  the gate and, in each, the z cells still within reach: first collecting the points inside
  the gate without branches, then comparing their descriptors (hardware popcount).

**Out-of-gate probe.** A gate alone cannot tell a neighbour that is not covisible from one
whose map is wildly wrong (offset by more than the gate): both give no candidates. So each
pair is first probed: ``probe_features`` of a's features, evenly spread over its map, are
matched against all of b's without the gate (nearest neighbour, ratio test, maximum
distance). If at least ``probe_min_matches`` of the confident probe matches lie beyond the
gate and they outnumber those inside it, the pair is matched without the gate (the exact
ungated pipeline), so verification and the consistency gate see the whole evidence: a wildly
wrong map is reported ``REJECTED`` as before instead of silently ``NO_EDGE``, and an honest
drift larger than the gate is still matched. For random (distinctive) descriptors the gated
result equals the ungated one whenever the true matches lie within the gate (tested).

Backends: a numba kernel (:mod:`agent.alignment_jit`) and the numpy reference (a dense
distance matrix masked by :func:`gate_mask`); both give identical integer results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.alignment_jit import Backend, jit, popcount64, use_kernels
from agent.descriptors import as_descriptors, hamming_distances
from agent.matching import DescriptorMatches, MatchingConfig, match_descriptors
from protocol.config import require

_MAX_CELLS_PER_AXIS = 1 << 20  # cells grow beyond their nominal size for absurd extents (keys stay in int64)
_CELLS_PER_RADIUS = 2  # cell edge = radius / 2: a point visits ~12 r^3 of cells instead of 27 r^3 with edge r
_REACH_MARGIN = 1e-9  # relative widening of the searched interval, so rounding can never miss a candidate
_NO_INDEX = -1
_FAR = 1 << 30  # "no candidate yet" distance in the kernels (above any Hamming distance)


@dataclass(frozen=True)
class SpatialGateConfig:
    """Spatial gating of descriptor matching (TOML table ``[alignment.spatial_gate]``).

    ``radius_m``: largest distance in W between two features that may be one landmark, i.e.
    the largest relative drift of two agents' estimates that gated matching still sees (3 m:
    the size of the largest correction alignment accepts, ``GateConfig.max_correction_m``;
    with a persistent correction the residual drift per step is centimetres, and the drift
    sweeps of the evaluation go to 2 m). ``probe_features`` / ``probe_min_matches``: the
    out-of-gate probe (module docstring); ``probe_features = 0`` disables it.
    ``enabled = False`` matches every pair without the gate (the ungated pipeline).
    """

    enabled: bool = True
    radius_m: float = 3.0
    probe_features: int = 32
    probe_min_matches: int = 4

    def __post_init__(self) -> None:
        require(self.radius_m > 0.0 and np.isfinite(self.radius_m), "radius_m", "must be positive and finite")
        require(self.probe_features >= 0, "probe_features", "must be non-negative")
        require(self.probe_min_matches >= 1, "probe_min_matches", "must be at least 1")


@dataclass(frozen=True)
class GatedMatches:
    """Matches of one pair and how they were found.

    ``overlap``: the mapped extents overlap within the gate; ``ungated``: the probe found most
    confident matches beyond the gate, so the pair was matched without it; ``n_candidates``:
    descriptor pairs compared (``m x n`` when ungated); ``probe_inside`` / ``probe_outside``:
    confident probe matches within / beyond the gate.
    """

    matches: DescriptorMatches
    overlap: bool
    ungated: bool
    n_candidates: int
    probe_inside: int = 0
    probe_outside: int = 0


def gate_mask(p_a: np.ndarray, p_b: np.ndarray, radius_m: float) -> np.ndarray:
    """``(m, n) bool``: ``|p_a[i] - p_b[j]| <= radius_m`` (the reference gate, dense)."""
    d = p_a[:, None, :] - p_b[None, :, :]
    sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]  # same rounding as the kernel
    return sq <= radius_m * radius_m


def bounding_box(p: np.ndarray) -> tuple[list[float], list[float]] | None:
    """``(lo, hi)`` corners (lists of 3 floats) of the points ``p (n, 3)``, None when there are none."""
    return (p.min(axis=0).tolist(), p.max(axis=0).tolist()) if p.shape[0] else None


def extents_overlap(box_a, box_b, radius_m: float) -> bool:
    """Whether two boxes (:func:`bounding_box`), one grown by ``radius_m``, intersect (False if either is None)."""
    if box_a is None or box_b is None:
        return False
    (lo_a, hi_a), (lo_b, hi_b) = box_a, box_b
    return all(lo_a[c] - radius_m <= hi_b[c] and lo_b[c] <= hi_a[c] + radius_m for c in range(3))


def probe_rows(m: int, count: int) -> np.ndarray:
    """``min(m, count)`` row indices spread evenly over ``range(m)`` (deterministic)."""
    k = min(m, count)
    return (np.arange(k, dtype=np.int64) * m) // max(k, 1)


# --- the numpy reference ----------------------------------------------------------------------


def _probe_numpy(desc_a, p_a, desc_b, p_b, rows, radius_m, config: MatchingConfig) -> tuple[int, int]:
    if rows.size == 0 or desc_b.shape[0] == 0:
        return 0, 0
    d = hamming_distances(desc_a[rows], desc_b)
    best = d.argmin(axis=1)
    best_d = d[np.arange(rows.size), best].astype(float)
    second = np.partition(d, 1, axis=1)[:, 1].astype(float) if d.shape[1] > 1 else np.full(rows.size, np.inf)
    confident = (best_d <= config.max_hamming) & (best_d < config.ratio * second)
    diff = p_a[rows] - p_b[best]
    sq = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
    inside = sq <= radius_m * radius_m
    return int(np.count_nonzero(confident & inside)), int(np.count_nonzero(confident & ~inside))


# --- the compiled kernels ---------------------------------------------------------------------


@jit()
def _hamming(wa, i, wb, j):
    return (popcount64(wa[i, 0] ^ wb[j, 0]) + popcount64(wa[i, 1] ^ wb[j, 1])
            + popcount64(wa[i, 2] ^ wb[j, 2]) + popcount64(wa[i, 3] ^ wb[j, 3]))


@jit()
def _lower_bound(keys, value):
    lo, hi = 0, keys.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@jit()
def _gated_candidates(wa, pa, wb, pb, radius, row_d, row_j, row_2, col_d, col_i, col_2):
    """Best / second best per row and column over the pairs within ``radius``; returns their number.

    b's points are sorted by cell (edge ``radius / 2``, keys in x, y, z order) and copied in
    that order, so the cells of one (x, y) column that a query can reach are one contiguous
    run, found through a dense table of cell starts (or a binary search when the grid is much
    larger than the point count). A query visits the columns whose rectangle comes within
    ``radius`` of it, and in each the z cells within ``radius``.
    """
    m, n = wa.shape[0], wb.shape[0]
    r2 = radius * radius
    reach = radius * (1.0 + _REACH_MARGIN) + 1e-12
    lo = np.empty(3)
    hi = np.empty(3)
    for c in range(3):
        lo[c] = pb[0, c]
        hi[c] = pb[0, c]
        for j in range(1, n):
            lo[c] = min(lo[c], pb[j, c])
            hi[c] = max(hi[c], pb[j, c])
    cell = radius / _CELLS_PER_RADIUS
    for c in range(3):
        cell = max(cell, (hi[c] - lo[c]) / (_MAX_CELLS_PER_AXIS - 2))
    nx = np.int64(np.floor((hi[0] - lo[0]) / cell)) + 1
    ny = np.int64(np.floor((hi[1] - lo[1]) / cell)) + 1
    nz = np.int64(np.floor((hi[2] - lo[2]) / cell)) + 1
    keys = np.empty(n, np.int64)
    for j in range(n):
        ix = min(np.int64(np.floor((pb[j, 0] - lo[0]) / cell)), nx - 1)
        iy = min(np.int64(np.floor((pb[j, 1] - lo[1]) / cell)), ny - 1)
        iz = min(np.int64(np.floor((pb[j, 2] - lo[2]) / cell)), nz - 1)
        keys[j] = (ix * ny + iy) * nz + iz
    order = np.argsort(keys, kind="mergesort")
    skeys = keys[order]
    spb = np.empty((n, 3))
    swb = np.empty((n, 4), np.uint64)
    for q in range(n):
        spb[q] = pb[order[q]]
        swb[q] = wb[order[q]]
    n_cells = nx * ny * nz
    dense = n_cells <= 8 * n + 4096
    start = np.zeros(n_cells + 1 if dense else 1, np.int64)
    if dense:
        for q in range(n):
            start[skeys[q] + 1] += 1
        for c in range(n_cells):
            start[c + 1] += start[c]
    scol_d = np.full(n, _FAR, np.int64)
    scol_i = np.full(n, _NO_INDEX, np.int64)
    scol_2 = np.full(n, _FAR, np.int64)
    hits = np.empty(n + 1, np.int64)  # one spare slot: pass 1 writes before it decides
    gy2 = np.empty(ny)
    reach2 = reach * reach
    n_cand = 0
    for i in range(m):
        ax, ay, az = pa[i, 0], pa[i, 1], pa[i, 2]
        if (ax < lo[0] - reach or ax > hi[0] + reach or ay < lo[1] - reach or ay > hi[1] + reach
                or az < lo[2] - reach or az > hi[2] + reach):
            continue
        # Cells reachable along each axis (floor is monotone, so no point within reach is missed).
        x0 = max(np.int64(np.floor((ax - reach - lo[0]) / cell)), 0)
        x1 = min(np.int64(np.floor((ax + reach - lo[0]) / cell)), nx - 1)
        y0 = max(np.int64(np.floor((ay - reach - lo[1]) / cell)), 0)
        y1 = min(np.int64(np.floor((ay + reach - lo[1]) / cell)), ny - 1)
        z0 = max(np.int64(np.floor((az - reach - lo[2]) / cell)), 0)
        z1 = min(np.int64(np.floor((az + reach - lo[2]) / cell)), nz - 1)
        # Pass 1, branch-free: the sorted positions of the points within the gate (a branch
        # per visited point would mispredict about every third time).
        n_in = 0
        for y in range(y0, y1 + 1):  # squared gaps from the point to each row of columns, in y
            g = max(0.0, lo[1] + y * cell - ay, ay - (lo[1] + (y + 1) * cell))
            gy2[y - y0] = g * g
        for x in range(x0, x1 + 1):
            gx = max(0.0, lo[0] + x * cell - ax, ax - (lo[0] + (x + 1) * cell))  # gap to the column, x
            for y in range(y0, y1 + 1):
                left = reach2 - gx * gx - gy2[y - y0]
                if left < 0.0:  # the column's rectangle is out of reach
                    continue
                za, zb = z0, z1
                if left < reach2:  # an off-centre column: less z reach left
                    zr = math.sqrt(left)
                    za = max(np.int64(np.floor((az - zr - lo[2]) / cell)), z0)
                    zb = min(np.int64(np.floor((az + zr - lo[2]) / cell)), z1)
                    if za > zb:  # the reach left lies wholly above or below the grid: za may exceed nz - 1
                        continue
                base = (x * ny + y) * nz
                if dense:
                    s, e = start[base + za], start[base + zb + 1]
                else:
                    s, e = _lower_bound(skeys, base + za), _lower_bound(skeys, base + zb + 1)
                for q in range(s, e):
                    dx = ax - spb[q, 0]
                    dy = ay - spb[q, 1]
                    dz = az - spb[q, 2]
                    hits[n_in] = q
                    n_in += dx * dx + dy * dy + dz * dz <= r2
        n_cand += n_in
        # Pass 2: descriptor distances of the candidates.
        best, best_j, second = _FAR, _NO_INDEX, _FAR
        for h in range(n_in):
            q = hits[h]
            d = _hamming(wa, i, swb, q)
            j = order[q]
            # Cells are visited out of index order: break ties by the index explicitly.
            if d < best or (d == best and j < best_j):
                second, best, best_j = best, d, j
            elif d < second:
                second = d
            if d < scol_d[q]:  # rows arrive in increasing i: the first minimum is the smallest i
                scol_2[q], scol_d[q], scol_i[q] = scol_d[q], d, i
            elif d < scol_2[q]:
                scol_2[q] = d
        row_d[i], row_j[i], row_2[i] = best, best_j, second
    for q in range(n):
        j = order[q]
        col_d[j], col_i[j], col_2[j] = scol_d[q], scol_i[q], scol_2[q]
    return n_cand


@jit()
def _match_kernel(wa, pa, wb, pb, radius, gated, max_hamming, ratio, mutual, out_a, out_b, out_d):
    """Gated (or, with ``gated`` False, complete) matching; fills ``out_*``, returns (matches, candidates)."""
    m, n = wa.shape[0], wb.shape[0]
    row_d = np.full(m, _FAR, np.int64)
    row_j = np.full(m, _NO_INDEX, np.int64)
    row_2 = np.full(m, _FAR, np.int64)
    col_d = np.full(n, _FAR, np.int64)
    col_i = np.full(n, _NO_INDEX, np.int64)
    col_2 = np.full(n, _FAR, np.int64)
    n_cand = 0
    if not gated:
        for i in range(m):
            best, best_j, second = _FAR, _NO_INDEX, _FAR  # the row's state lives in registers
            for j in range(n):
                d = _hamming(wa, i, wb, j)
                if d < best:  # j increases: the first minimum is the smallest index
                    second, best, best_j = best, d, j
                elif d < second:
                    second = d
                # Column j's best (smallest i on ties: i increases) and second best. Written out
                # here: a kernel call taking arrays costs reference counting per candidate.
                if d < col_d[j]:
                    col_2[j], col_d[j], col_i[j] = col_d[j], d, i
                elif d < col_2[j]:
                    col_2[j] = d
            row_d[i], row_j[i], row_2[i] = best, best_j, second
        n_cand = m * n
    elif m > 0 and n > 0:
        n_cand = _gated_candidates(wa, pa, wb, pb, radius, row_d, row_j, row_2, col_d, col_i, col_2)
    # Accept as match_descriptors does (second best "none" is +inf in the ratio test).
    count = np.zeros(n, np.int64)
    k = 0
    for i in range(m):
        j = row_j[i]
        if j < 0 or row_d[i] > max_hamming:
            continue
        best = float(row_d[i])
        if row_2[i] < _FAR and not best < ratio * row_2[i]:
            continue
        if col_2[j] < _FAR and not best < ratio * col_2[j]:
            continue
        if mutual and col_i[j] != i:
            continue
        out_a[k] = i
        out_b[k] = j
        out_d[k] = row_d[i]
        count[j] += 1
        k += 1
    if not mutual:  # two rows may pick one column: keep only columns picked once
        kept = 0
        for q in range(k):
            if count[out_b[q]] == 1:
                out_a[kept], out_b[kept], out_d[kept] = out_a[q], out_b[q], out_d[q]
                kept += 1
        k = kept
    return k, n_cand


@jit()
def _probe_kernel(wa, pa, wb, pb, rows, radius, max_hamming, ratio):
    """Confident nearest neighbours of a's ``rows`` among all of b: (within the gate, beyond it)."""
    n = wb.shape[0]
    inside, outside = 0, 0
    for i in rows:
        best, best_j, second = _FAR, _NO_INDEX, _FAR
        for j in range(n):
            d = _hamming(wa, i, wb, j)
            if d < best:
                second, best, best_j = best, d, j
            elif d < second:
                second = d
        if best_j < 0 or best > max_hamming or (second < _FAR and not float(best) < ratio * second):
            continue
        dx = pa[i, 0] - pb[best_j, 0]
        dy = pa[i, 1] - pb[best_j, 1]
        dz = pa[i, 2] - pb[best_j, 2]
        if dx * dx + dy * dy + dz * dz <= radius * radius:
            inside += 1
        else:
            outside += 1
    return inside, outside


# --- the public functions ---------------------------------------------------------------------


def match_gated(
    desc_a: np.ndarray, p_a: np.ndarray, desc_b: np.ndarray, p_b: np.ndarray, radius_m: float | None,
    config: MatchingConfig, backend: Backend = Backend.COMPILED,
) -> tuple[DescriptorMatches, int]:
    """Matches among pairs within ``radius_m`` in W (all pairs if None); ``(matches, candidates)``.

    ``desc_* (m|n, 32) uint8``; ``p_* (m|n, 3)`` positions in W (m). Same result as
    ``match_descriptors(desc_a, desc_b, config, allowed=gate_mask(p_a, p_b, radius_m))``.
    """
    desc_a, desc_b = as_descriptors(desc_a, "desc_a"), as_descriptors(desc_b, "desc_b")
    m, n = desc_a.shape[0], desc_b.shape[0]
    if not use_kernels(backend):
        allowed = None if radius_m is None else gate_mask(p_a, p_b, radius_m)
        cand = m * n if allowed is None else int(np.count_nonzero(allowed))
        return match_descriptors(desc_a, desc_b, config, allowed), cand
    out_a, out_b, out_d = np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m, np.int64)
    k, cand = _match_kernel(desc_a.view(np.uint64), np.ascontiguousarray(p_a, dtype=float), desc_b.view(np.uint64),
                            np.ascontiguousarray(p_b, dtype=float), float(radius_m or 0.0), radius_m is not None,
                            int(config.max_hamming), float(config.ratio), bool(config.mutual), out_a, out_b, out_d)
    return DescriptorMatches(out_a[:k], out_b[:k], out_d[:k]), int(cand)


def probe_outside_gate(
    desc_a: np.ndarray, p_a: np.ndarray, desc_b: np.ndarray, p_b: np.ndarray, gate: SpatialGateConfig,
    config: MatchingConfig, backend: Backend = Backend.COMPILED,
) -> tuple[int, int]:
    """Confident ungated nearest neighbours of a's probe rows: ``(within the gate, beyond it)``."""
    rows = probe_rows(desc_a.shape[0], gate.probe_features)
    if rows.size == 0 or desc_b.shape[0] == 0:
        return 0, 0
    if not use_kernels(backend):
        return _probe_numpy(desc_a, p_a, desc_b, p_b, rows, gate.radius_m, config)
    inside, outside = _probe_kernel(as_descriptors(desc_a).view(np.uint64), np.ascontiguousarray(p_a, dtype=float),
                                    as_descriptors(desc_b).view(np.uint64), np.ascontiguousarray(p_b, dtype=float),
                                    rows, float(gate.radius_m), int(config.max_hamming), float(config.ratio))
    return int(inside), int(outside)


def match_pair(
    desc_a: np.ndarray, p_a: np.ndarray, desc_b: np.ndarray, p_b: np.ndarray, gate: SpatialGateConfig,
    config: MatchingConfig, backend: Backend = Backend.COMPILED, *, box_a=None, box_b=None,
) -> GatedMatches:
    """Match one pair of agents: the probe, then gated matching (or ungated, see the module docstring).

    ``box_a``, ``box_b``: the points' :func:`bounding_box`, if the caller has them.
    """
    if not gate.enabled:
        matches, cand = match_gated(desc_a, p_a, desc_b, p_b, None, config, backend)
        return GatedMatches(matches, True, True, cand)
    box_a = bounding_box(p_a) if box_a is None else box_a
    box_b = bounding_box(p_b) if box_b is None else box_b
    overlap = extents_overlap(box_a, box_b, gate.radius_m)
    inside, outside = probe_outside_gate(desc_a, p_a, desc_b, p_b, gate, config, backend)
    if outside >= gate.probe_min_matches and outside > inside:
        matches, cand = match_gated(desc_a, p_a, desc_b, p_b, None, config, backend)
        return GatedMatches(matches, overlap, True, cand, inside, outside)
    if not overlap:
        empty = np.zeros(0, dtype=np.int64)
        return GatedMatches(DescriptorMatches(empty, empty.copy(), empty.copy()), False, False, 0, inside, outside)
    matches, cand = match_gated(desc_a, p_a, desc_b, p_b, gate.radius_m, config, backend)
    return GatedMatches(matches, True, False, cand, inside, outside)


def warm_up_matching() -> None:
    """Compile (or load) the matching kernels on a tiny input."""
    if not use_kernels(Backend.COMPILED):
        return
    rng = np.random.default_rng(0)
    d = rng.integers(0, 256, (4, 32), dtype=np.uint8)
    p = rng.normal(size=(4, 3))
    cfg = MatchingConfig()
    match_gated(d, p, d, p, 1.0, cfg)
    match_gated(d, p, d, p, None, cfg)
    probe_outside_gate(d, p, d, p, SpatialGateConfig(), cfg)
