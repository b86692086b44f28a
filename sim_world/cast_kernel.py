"""Compiled ray casting and ground height of a :class:`~sim_world.scene.Scene` (numba).

The same arithmetic as the numpy functions of :mod:`sim_world.obstacles`, one ray at a time:
the slab tests of boxes and enclosures, the quadric of cylinders and the sphere tracing of the
height field (with its march and bisection for grazing rays). Every operation is written in
the reference's order with numpy's NaN and signed-zero rules for minimum/maximum, and without
fast-math (nothing is reassociated or fused), so hit distances are the same to the last bit.

Culling is by pixel rectangles: ray ``k`` belongs to group (camera) ``group[k]`` and sits at
pixel ``pix[k]`` (row-major in an image ``width`` wide); it is tested against primitive ``p``
only when that pixel lies in ``rect[group[k], p] = [u0, u1, v0, v1]`` (inclusive; an empty
rectangle culls the primitive for the whole group). The depth renderer's projected bounding
boxes are such rectangles; a per-group relevance mask is the one-pixel case.

:class:`PackedScene` holds a scene's primitives as flat arrays for the kernels (built once per
scene). ``HAVE_NUMBA`` false: the kernels run as (slow) Python, the scene uses numpy instead.
"""

from __future__ import annotations

import math

import numpy as np

from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit
from sim_world.obstacles import MAX_TRACE_STEPS, TOL_HIT_M

__all__ = ["HAVE_NUMBA", "PackedScene", "cast_rays", "ground_heights", "warm_up"]

_MIN_STEP_M = 0.2 * TOL_HIT_M  # as in obstacles.ray_heightfield
_BISECTIONS = 8


class PackedScene:
    """A scene's primitives as contiguous arrays for the kernels (see the module docstring).

    Boxes: ``box_c (B, 3)``, ``box_R (B, 3, 3)`` (``R_W_O``), ``box_h (B, 3)`` half sizes,
    ``box_flags (B, 3)`` int ``[inverted, axis_aligned, ground]``. Cylinders: ``cyl (C, 6)``
    ``[x, y, r, r^2, z_min, z_max]``, ``cyl_ground (C,)``. Height field (all zero-size without
    one): ``hf_coef (M, 4)`` per-cell bilinear coefficients, ``hf_par (13,)`` floats
    ``[x0, y0, 1/cell, nx, ny, x1, y1, zlo, zhi, lipschitz, cell, present, ground]``.
    """

    def __init__(self, scene) -> None:
        nb = scene.n_boxes
        self.box_c = np.ascontiguousarray(scene.box_c, dtype=float).reshape(nb, 3)
        self.box_R = np.ascontiguousarray(scene.box_R, dtype=float).reshape(nb, 3, 3)
        self.box_h = np.ascontiguousarray(scene.box_h, dtype=float).reshape(nb, 3)
        self.box_flags = np.array([[b.inverted, aa, b.ground] for b, aa in zip(scene.boxes, scene._box_axis_aligned,
                                                                               strict=True)],
                                  dtype=np.int64).reshape(nb, 3)
        # r ** 2 as the numpy path computes it (a Python float power), so c is bit-identical.
        self.cyl = np.array([[x, y, r, float(r) ** 2, z0, z1] for (x, y), r, (z0, z1)
                             in zip(scene.cyl_xy.tolist(), scene.cyl_r.tolist(), scene.cyl_z.tolist(), strict=True)],
                            dtype=float).reshape(-1, 6)
        self.cyl_ground = np.array([c.ground for c in scene.cylinders], dtype=np.int64)
        hf = scene.heightfield
        if hf is None:
            self.hf_coef = np.zeros((0, 4))
            self.hf_par = np.zeros(13)
        else:
            ny, nx = hf.heights_m.shape
            x0, x1, y0, y1 = hf.extent_xy_m
            self.hf_coef = np.ascontiguousarray(hf._coef)
            self.hf_par = np.array([hf.origin_xy_m[0], hf.origin_xy_m[1], 1.0 / hf.cell_m, nx, ny, x1, y1,
                                    float(hf.heights_m.min()) - 1.0, float(hf.heights_m.max()), hf.lipschitz,
                                    hf.cell_m, 1.0, float(hf.ground)], dtype=float)
            # x0, y0 of the extent are the origin itself.
            assert x0 == hf.origin_xy_m[0] and y0 == hf.origin_xy_m[1]
        self.n_primitives = scene.n_primitives

    def cast(self, o: np.ndarray, d: np.ndarray, limit: np.ndarray, group: np.ndarray, pix: np.ndarray,
             width: int, rect: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`cast_rays` on this scene."""
        return cast_rays(o, d, limit, group, pix, width, rect, self)

    def ground(self, xy: np.ndarray, default_m: float) -> np.ndarray:
        """:func:`ground_heights` on this scene."""
        return ground_heights(xy, default_m, self)


def cast_rays(o: np.ndarray, d: np.ndarray, limit: np.ndarray, group: np.ndarray, pix: np.ndarray, width: int,
              rect: np.ndarray, packed: PackedScene) -> tuple[np.ndarray, np.ndarray]:
    """First hits of rays ``o + t d`` (``(K, 3)`` in W, ``d`` unit) within ``limit (K,)`` (m).

    ``group (K,)``, ``pix (K,)`` and ``rect (G, P, 4)`` cull as the module docstring says.
    Returns ``t (K,)`` (``inf``: no hit) and the hit primitive ``(K,)`` (-1: none), equal to
    :meth:`Scene.cast` with the same candidates.
    """
    K = o.shape[0]
    t = np.empty(K)
    ids = np.empty(K, dtype=np.int64)
    _cast_kernel(np.ascontiguousarray(o, dtype=float), np.ascontiguousarray(d, dtype=float),
                 np.ascontiguousarray(limit, dtype=float), np.ascontiguousarray(group, dtype=np.int64),
                 np.ascontiguousarray(pix, dtype=np.int64), int(width), np.ascontiguousarray(rect, dtype=np.int64),
                 packed.box_c, packed.box_R, packed.box_h, packed.box_flags, packed.cyl, packed.hf_coef,
                 packed.hf_par, t, ids)
    return t, ids


def ground_heights(xy: np.ndarray, default_m: float, packed: PackedScene) -> np.ndarray:
    """:meth:`Scene.ground_height` of ``(n, 2)`` points (m), compiled."""
    xy = np.ascontiguousarray(xy, dtype=float).reshape(-1, 2)
    out = np.empty(xy.shape[0])
    for_each_ground(xy, float(default_m), packed.box_c, packed.box_R, packed.box_h, packed.box_flags, packed.cyl,
                    packed.cyl_ground, packed.hf_coef, packed.hf_par, out)
    return out


# --- scalar helpers (numpy's rules: minimum/maximum propagate NaN and return b on ties) ----------


def _mn(a, b):
    return a if (a < b or a != a) else b


def _mx(a, b):
    return a if (a > b or a != a) else b


def _safe_inv(x):
    return 1.0 / (1e-300 if x == 0.0 else x)


def _hf_height(coef, par, x, y):
    """HeightField.height_xy of one point."""
    nx, ny = int(par[3]), int(par[4])
    gx = (x - par[0]) * par[2]
    gy = (y - par[1]) * par[2]
    gx = _mn(_mx(gx, 0.0), nx - 1.0)
    gy = _mn(_mx(gy, 0.0), ny - 1.0)
    ix = min(int(gx), nx - 2)
    iy = min(int(gy), ny - 2)
    fx = gx - ix
    fy = gy - iy
    k = iy * (nx - 1) + ix
    return coef[k, 0] + fx * (coef[k, 1] + coef[k, 3] * fy) + coef[k, 2] * fy


def _hf_contains(par, x, y):
    return x >= par[0] and x <= par[5] and y >= par[1] and y <= par[6]


def _box_t(ox, oy, oz, dx, dy, dz, ix, iy, iz, box_c, box_R, box_h, box_flags, p):
    """obstacles.ray_box of box ``p`` for one ray (``i*``: the reciprocal direction in W).

    Indexing the packed arrays here, not passing row views: a view costs a reference count."""
    ex, ey, ez = ox - box_c[p, 0], oy - box_c[p, 1], oz - box_c[p, 2]
    if box_flags[p, 1] != 0:
        lx, ly, lz, jx, jy, jz = ex, ey, ez, ix, iy, iz
    else:
        R = box_R
        lx = R[p, 0, 0] * ex + R[p, 1, 0] * ey + R[p, 2, 0] * ez
        ly = R[p, 0, 1] * ex + R[p, 1, 1] * ey + R[p, 2, 1] * ez
        lz = R[p, 0, 2] * ex + R[p, 1, 2] * ey + R[p, 2, 2] * ez
        jx = _safe_inv(R[p, 0, 0] * dx + R[p, 1, 0] * dy + R[p, 2, 0] * dz)
        jy = _safe_inv(R[p, 0, 1] * dx + R[p, 1, 1] * dy + R[p, 2, 1] * dz)
        jz = _safe_inv(R[p, 0, 2] * dx + R[p, 1, 2] * dy + R[p, 2, 2] * dz)
    hx, hy, hz = box_h[p, 0], box_h[p, 1], box_h[p, 2]
    if box_flags[p, 0] != 0:
        t_out = ((hx if jx > 0 else -hx) - lx) * jx
        t_out = _mn(t_out, ((hy if jy > 0 else -hy) - ly) * jy)
        t_out = _mn(t_out, ((hz if jz > 0 else -hz) - lz) * jz)
        inside = abs(lx) < hx and abs(ly) < hy and abs(lz) < hz
        return t_out if inside else 0.0
    t1, t2 = (-hx - lx) * jx, (hx - lx) * jx
    t_near, t_far = _mn(t1, t2), _mx(t1, t2)
    t1, t2 = (-hy - ly) * jy, (hy - ly) * jy
    t_near, t_far = _mx(t_near, _mn(t1, t2)), _mn(t_far, _mx(t1, t2))
    t1, t2 = (-hz - lz) * jz, (hz - lz) * jz
    t_near, t_far = _mx(t_near, _mn(t1, t2)), _mn(t_far, _mx(t1, t2))
    return _first_entry(t_near, t_far)


def _first_entry(t_in, t_out):
    t0 = _mx(t_in, 0.0)
    return t0 if (t_out >= t0 and t_out >= 0.0) else np.inf


def _cyl_t(ox, oy, oz, dx, dy, iz, cyl, i):
    """obstacles.ray_cylinder of cylinder ``i`` for one ray."""
    ex = ox - cyl[i, 0]
    ey = oy - cyl[i, 1]
    a = dx * dx + dy * dy
    b = ex * dx + ey * dy
    c = ex * ex + ey * ey - cyl[i, 3]
    disc = b * b - a * c
    vertical = a < 1e-14
    a_safe = 1.0 if vertical else a
    sq = math.sqrt(_mx(disc, 0.0))
    t0 = -np.inf if vertical else (-b - sq) / a_safe
    t1 = np.inf if vertical else (-b + sq) / a_safe
    miss = (c > 0.0) if vertical else (disc < 0.0)
    tz1 = (cyl[i, 4] - oz) * iz
    tz2 = (cyl[i, 5] - oz) * iz
    t = _first_entry(_mx(t0, _mn(tz1, tz2)), _mn(t1, _mx(tz1, tz2)))
    return np.inf if miss else t


def _hf_t(ox, oy, oz, dx, dy, dz, ix, iy, iz, coef, par, limit):
    """obstacles.ray_heightfield for one ray: sphere tracing, then march and bisection."""
    # Slab against the height field's bounding box.
    t1, t2 = (par[0] - ox) * ix, (par[5] - ox) * ix
    t_near, t_far = _mn(t1, t2), _mx(t1, t2)
    t1, t2 = (par[1] - oy) * iy, (par[6] - oy) * iy
    t_near, t_far = _mx(t_near, _mn(t1, t2)), _mn(t_far, _mx(t1, t2))
    t1, t2 = (par[7] - oz) * iz, (par[8] - oz) * iz
    t_near, t_far = _mx(t_near, _mn(t1, t2)), _mn(t_far, _mx(t1, t2))
    t = _mx(t_near, 0.0)
    t_end = _mn(t_far, limit)
    if not t <= t_end:
        return np.inf
    if oz <= _hf_height(coef, par, ox, oy) and _hf_contains(par, ox, oy):
        return 0.0
    inv_rate = 1.0 / (abs(dz) + par[9] * math.hypot(dx, dy) + 1e-12)
    for _ in range(MAX_TRACE_STEPS):
        gap = oz + t * dz - _hf_height(coef, par, ox + t * dx, oy + t * dy)
        if gap <= TOL_HIT_M:
            return t
        t = t + _mx(gap * inv_rate, _MIN_STEP_M)
        if not t <= t_end:
            return np.inf
    # Grazing: march in quarter cells to the first sample at or under the surface, then bisect.
    step = 0.25 * par[10]
    lo, hi = t, t
    j = 1
    while True:
        hi = _mn(t + step * j, t_end)
        if oz + hi * dz - _hf_height(coef, par, ox + hi * dx, oy + hi * dy) <= TOL_HIT_M:
            break
        if not hi < t_end:  # the last sample (clamped to t_end) is above the surface: no hit
            return np.inf
        lo = hi
        j += 1
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if oz + mid * dz - _hf_height(coef, par, ox + mid * dx, oy + mid * dy) <= TOL_HIT_M:
            hi = mid
        else:
            lo = mid
    return hi


def _cast_kernel(o, d, limit, group, pix, width, rect, box_c, box_R, box_h, box_flags, cyl, hf_coef, hf_par,
                 t_out, ids_out):
    nb, nc = box_c.shape[0], cyl.shape[0]
    has_hf = hf_par[11] > 0.0
    n_prim = nb + nc + (1 if has_hf else 0)
    for k in range(o.shape[0]):
        ox, oy, oz = o[k, 0], o[k, 1], o[k, 2]
        dx, dy, dz = d[k, 0], d[k, 1], d[k, 2]
        ix, iy, iz = _safe_inv(dx), _safe_inv(dy), _safe_inv(dz)
        g = group[k]
        row, col = pix[k] // width, pix[k] % width
        best = np.inf
        best_id = -1
        for p in range(n_prim):
            if col < rect[g, p, 0] or col > rect[g, p, 1] or row < rect[g, p, 2] or row > rect[g, p, 3]:
                continue
            lim = _mn(limit[k], best)
            if p < nb:
                t = _box_t(ox, oy, oz, dx, dy, dz, ix, iy, iz, box_c, box_R, box_h, box_flags, p)
            elif p < nb + nc:
                t = _cyl_t(ox, oy, oz, dx, dy, iz, cyl, p - nb)
            else:
                t = _hf_t(ox, oy, oz, dx, dy, dz, ix, iy, iz, hf_coef, hf_par, lim)
            if t < lim:
                best = t
                best_id = p
        t_out[k] = best
        ids_out[k] = best_id


def for_each_ground(xy, default_m, box_c, box_R, box_h, box_flags, cyl, cyl_ground, hf_coef, hf_par, out):
    """Scene.ground_height of each point of ``xy (n, 2)`` into ``out (n,)``."""
    for k in range(xy.shape[0]):
        out[k] = _ground_one(xy[k, 0], xy[k, 1], default_m, box_c, box_R, box_h, box_flags, cyl, cyl_ground,
                             hf_coef, hf_par)


def _ground_one(x, y, default_m, box_c, box_R, box_h, box_flags, cyl, cyl_ground, hf_coef, hf_par):
    z = -np.inf
    for i in range(box_c.shape[0]):
        if box_flags[i, 2] == 0:
            continue
        ex, ey = x - box_c[i, 0], y - box_c[i, 1]
        q0 = ex * box_R[i, 0, 0] + ey * box_R[i, 1, 0]
        q1 = ex * box_R[i, 0, 1] + ey * box_R[i, 1, 1]
        if abs(q0) <= box_h[i, 0] and abs(q1) <= box_h[i, 1]:
            z = _mx(z, box_c[i, 2] + (-1.0 if box_flags[i, 0] != 0 else 1.0) * box_h[i, 2])
    for i in range(cyl.shape[0]):
        if cyl_ground[i] != 0 and math.hypot(x - cyl[i, 0], y - cyl[i, 1]) <= cyl[i, 2]:
            z = _mx(z, cyl[i, 5])
    if hf_par[11] > 0.0 and hf_par[12] > 0.0 and _hf_contains(hf_par, x, y):
        z = _mx(z, _hf_height(hf_coef, hf_par, x, y))
    return z if math.isfinite(z) else default_m


if HAVE_NUMBA:
    _mn, _mx, _safe_inv, _first_entry = (_jit()(f) for f in (_mn, _mx, _safe_inv, _first_entry))
    _hf_height, _hf_contains, _box_t, _cyl_t, _hf_t = (_jit()(f) for f in (_hf_height, _hf_contains, _box_t, _cyl_t,
                                                                            _hf_t))
    _ground_one = _jit()(_ground_one)
    _cast_kernel = _jit()(_cast_kernel)
    for_each_ground = _jit()(for_each_ground)


def warm_up() -> float:
    """Compile (or load from the cache) the kernels on a tiny scene; returns the seconds it took."""
    import time

    from sim_world.obstacles import Box, Cylinder, HeightField
    from sim_world.scene import Scene

    t0 = time.perf_counter()
    scene = Scene([Box("b", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), ground=True)], [Cylinder("c", (3.0, 0.0), 0.3, 0.0, 1.0)],
                  HeightField("h", (-5.0, -5.0), 1.0, np.zeros((3, 3))))
    packed = scene.packed
    o = np.array([[-3.0, 0.0, 0.5]])
    d = np.array([[1.0, 0.0, 0.0]])
    packed.cast(o, d, np.array([10.0]), np.zeros(1, np.int64), np.zeros(1, np.int64), 1,
                np.zeros((1, scene.n_primitives, 4), np.int64))
    packed.ground(o[:, :2], 0.0)
    return time.perf_counter() - t0
