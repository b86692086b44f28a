"""Obstacle primitives and their ray intersections, vectorised over rays.

All in the world frame W (ENU, metres):

* :class:`Box`: an oriented box (centre, full size, roll/pitch/yaw). ``inverted=True`` makes it
  an *enclosure*: its inside is free space and everything outside is solid (a room's walls,
  floor and ceiling as one primitive, which is also six times cheaper to ray cast).
* :class:`Cylinder`: a vertical, capped cylinder (tree trunks, pillars).
* :class:`HeightField`: terrain ``z = h(x, y)`` by bilinear interpolation of a regular grid;
  solid below. Outside its rectangle there is no terrain.

The ``ray_*`` functions take rays component-major, ``(3, K)`` arrays of origins, unit
directions and reciprocal directions (:func:`safe_inverse`), so that the per-axis arithmetic
runs on contiguous rows, and return the first hit distance of each ray (0 for a ray that
starts inside the solid, ``inf`` for none). Boxes and cylinders are exact slab and quadric
tests; the height field is sphere-traced (:func:`ray_heightfield`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import rot_x, rot_y, rot_z

TOL_HIT_M = 1e-3  # height-field gap at which a ray counts as having hit the terrain
MAX_TRACE_STEPS = 24  # sphere-tracing steps; then grazing rays are finished by marching


@dataclass(frozen=True)
class Box:
    """An oriented box. ``size_m`` is the full extent along its own axes; ``rpy_rad`` rotates it
    (``R_W_O = Rz(yaw) Ry(pitch) Rx(roll)``). ``inverted``: solid outside, free inside."""

    name: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inverted: bool = False
    ground: bool = False

    @property
    def R_W_O(self) -> np.ndarray:
        r, p, y = self.rpy_rad
        return rot_z(y) @ rot_y(p) @ rot_x(r)

    @property
    def half_m(self) -> np.ndarray:
        return 0.5 * np.asarray(self.size_m, dtype=float)


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder with flat caps, from ``z_min_m`` to ``z_max_m``."""

    name: str
    center_xy_m: tuple[float, float]
    radius_m: float
    z_min_m: float
    z_max_m: float
    ground: bool = False


@dataclass(frozen=True, eq=False)
class HeightField:
    """Terrain over ``[x0, x0 + (nx-1) cell] x [y0, y0 + (ny-1) cell]``; ``heights_m[iy, ix]``."""

    name: str
    origin_xy_m: tuple[float, float]
    cell_m: float
    heights_m: np.ndarray
    ground: bool = True
    lipschitz: float = field(init=False)

    def __post_init__(self) -> None:
        h = np.asarray(self.heights_m, dtype=float)
        if h.ndim != 2 or min(h.shape) < 2 or not np.isfinite(h).all():
            raise ValueError("heights_m must be a finite (ny >= 2, nx >= 2) grid")
        h = h.copy()
        h.flags.writeable = False
        object.__setattr__(self, "heights_m", h)
        # Bilinear patches: |dh/dx| is largest on a cell edge, so the edge slopes bound the gradient.
        gx = np.abs(np.diff(h, axis=1)).max() / self.cell_m
        gy = np.abs(np.diff(h, axis=0)).max() / self.cell_m
        object.__setattr__(self, "lipschitz", float(math.hypot(gx, gy)))

    @property
    def extent_xy_m(self) -> tuple[float, float, float, float]:
        ny, nx = self.heights_m.shape
        x0, y0 = self.origin_xy_m
        return x0, x0 + (nx - 1) * self.cell_m, y0, y0 + (ny - 1) * self.cell_m

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear height at ``(..., 2)`` points (clamped to the grid's border outside it)."""
        xy = np.asarray(xy, dtype=float)
        return self.height_xy(xy[..., 0], xy[..., 1])

    def height_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`height` from separate coordinate arrays (the ray tracer's fast path)."""
        ny, nx = self.heights_m.shape
        gx = (np.asarray(x, dtype=float) - self.origin_xy_m[0]) * (1.0 / self.cell_m)
        gy = (np.asarray(y, dtype=float) - self.origin_xy_m[1]) * (1.0 / self.cell_m)
        np.clip(gx, 0.0, nx - 1.0, out=gx)
        np.clip(gy, 0.0, ny - 1.0, out=gy)
        ix = np.minimum(gx.astype(np.intp), nx - 2)
        iy = np.minimum(gy.astype(np.intp), ny - 2)
        fx = gx - ix
        fy = gy - iy
        # One gather of the cell's coefficients: h = a + b fx + c fy + d fx fy.
        k = self._coef[iy * (nx - 1) + ix]
        return k[..., 0] + fx * (k[..., 1] + k[..., 3] * fy) + k[..., 2] * fy

    @property
    def _coef(self) -> np.ndarray:
        coef = self.__dict__.get("_coef_cache")
        if coef is None:
            h = self.heights_m
            h00, h01, h10, h11 = h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:]
            coef = np.stack([h00, h01 - h00, h10 - h00, h11 - h01 - h10 + h00], axis=-1).reshape(-1, 4)
            object.__setattr__(self, "_coef_cache", coef)
        return coef

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        x0, x1, y0, y1 = self.extent_xy_m
        xy = np.asarray(xy, dtype=float)
        return (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)


def ray_box(o3, d3, inv3, center: np.ndarray, R_W_O: np.ndarray, half: np.ndarray, *, inverted: bool = False,
            axis_aligned: bool = False) -> np.ndarray:
    """First hit of rays with a box (solid, or an enclosure when ``inverted``); ``inf`` for none.

    ``o3``, ``d3``, ``inv3``: ``(3, K)`` origins, unit directions and their reciprocals in W.
    """
    R, h, c = R_W_O, half, center
    if axis_aligned or o3.shape[1] == 0:
        o_l = o3 - c[:, None]
        inv_l = inv3
    else:
        o_l = _rotate_rows(R, o3 - c[:, None])
        inv_l = safe_inverse(_rotate_rows(R, d3))
    if inverted:
        # From inside the enclosure the ray leaves it (hits a wall) where it crosses the first
        # far plane: on each axis the plane ahead of it. Outside the enclosure is solid.
        t_out = (np.where(inv_l[0] > 0, h[0], -h[0]) - o_l[0]) * inv_l[0]
        for k in (1, 2):
            np.minimum(t_out, (np.where(inv_l[k] > 0, h[k], -h[k]) - o_l[k]) * inv_l[k], out=t_out)
        inside = (np.abs(o_l[0]) < h[0]) & (np.abs(o_l[1]) < h[1]) & (np.abs(o_l[2]) < h[2])
        return np.where(inside, t_out, 0.0)
    t_in, t_out = slab3(o_l, inv_l, -h, h)
    return first_entry(t_in, t_out)


def ray_cylinder(o3, d3, inv3, center_xy: np.ndarray, radius: float, z_min: float, z_max: float) -> np.ndarray:
    """First hit of rays with a vertical capped cylinder; ``inf`` for none (see :func:`ray_box`)."""
    ex = o3[0] - center_xy[0]
    ey = o3[1] - center_xy[1]
    a = d3[0] * d3[0] + d3[1] * d3[1]
    b = ex * d3[0] + ey * d3[1]
    c = ex * ex + ey * ey - radius**2
    disc = b * b - a * c
    vertical = a < 1e-14
    a_safe = np.where(vertical, 1.0, a)
    sq = np.sqrt(np.maximum(disc, 0.0))
    t0 = np.where(vertical, -np.inf, (-b - sq) / a_safe)
    t1 = np.where(vertical, np.inf, (-b + sq) / a_safe)
    miss_xy = np.where(vertical, c > 0.0, disc < 0.0)
    tz1 = (z_min - o3[2]) * inv3[2]
    tz2 = (z_max - o3[2]) * inv3[2]
    t_in = np.maximum(t0, np.minimum(tz1, tz2))
    t_out = np.minimum(t1, np.maximum(tz1, tz2))
    t = first_entry(t_in, t_out)
    t[miss_xy] = np.inf
    return t


def ray_heightfield(hf: HeightField, o3, d3, inv3, limit: np.ndarray) -> np.ndarray:
    """First hit of rays with the terrain within ``limit (K,)``; ``inf`` for none.

    Sphere tracing with the global Lipschitz bound: each step is the vertical gap over the
    largest rate at which it can close, so the first crossing is never passed; a ray stops
    within ``TOL_HIT_M`` of the surface. Rays still going after ``MAX_TRACE_STEPS`` (grazing
    the terrain) are finished by marching in quarter cells and bisecting.
    """
    x0, x1, y0, y1 = hf.extent_xy_m
    zlo = float(hf.heights_m.min()) - 1.0
    zhi = float(hf.heights_m.max())
    t_in, t_out = slab3(o3, inv3, np.array([x0, y0, zlo]), np.array([x1, y1, zhi]))
    t = np.maximum(t_in, 0.0)
    t_end = np.minimum(t_out, limit)
    out = np.full(o3.shape[1], np.inf)
    act = np.flatnonzero(t <= t_end)
    if act.size == 0:
        return out
    oa, da = o3[:, act].T, d3[:, act].T
    # Rays starting below the terrain are inside the solid.
    inside = (oa[:, 2] <= hf.height(oa[:, :2])) & hf.contains_xy(oa[:, :2])
    out[act[inside]] = 0.0
    keep = ~inside
    act, oa, da, t, t_end = act[keep], oa[keep], da[keep], t[act][keep], t_end[act][keep]
    ox, oy, oz = oa[:, 0].copy(), oa[:, 1].copy(), oa[:, 2].copy()
    dx, dy, dz = da[:, 0].copy(), da[:, 1].copy(), da[:, 2].copy()
    # |d/dt (z - h)| <= |d_z| + L |d_xy|: the largest rate at which the gap can close.
    inv_rate = 1.0 / (np.abs(dz) + hf.lipschitz * np.hypot(dx, dy) + 1e-12)
    alive = np.ones(act.size, dtype=bool)
    for it in range(MAX_TRACE_STEPS):
        if act.size == 0:
            break
        gap = oz + t * dz - hf.height_xy(ox + t * dx, oy + t * dy)
        hit = alive & (gap <= TOL_HIT_M)
        if hit.any():
            out[act[hit]] = t[hit]
        t = np.where(alive, t + np.maximum(gap * inv_rate, 0.2 * TOL_HIT_M), t)
        alive &= ~hit & (t <= t_end)
        if it % 4 == 3 or it == MAX_TRACE_STEPS - 1:  # compacting every step costs more than it saves
            act, t, t_end = act[alive], t[alive], t_end[alive]
            ox, oy, oz, dx, dy, dz, inv_rate = (a[alive] for a in (ox, oy, oz, dx, dy, dz, inv_rate))
            alive = np.ones(act.size, dtype=bool)
    if act.size:
        # Rays that graze the terrain converge slowly: finish them by marching in quarter cells
        # to the first sample at (or under) the surface, then bisecting back to the crossing.
        out[act] = _march_heightfield(hf, np.column_stack([ox, oy, oz]), np.column_stack([dx, dy, dz]), t,
                                      t_end)
    return out


def _march_heightfield(hf: HeightField, o: np.ndarray, d: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    step = 0.25 * hf.cell_m
    n_steps = int(np.ceil((t1 - t0).max() / step)) + 1
    ts = np.minimum(t0[:, None] + step * np.arange(1, n_steps + 1)[None, :], t1[:, None])
    pts = o[:, None, :] + ts[..., None] * d[:, None, :]
    gap = pts[..., 2] - hf.height(pts[..., :2])
    under = gap <= TOL_HIT_M
    found = under.any(axis=1)
    j = np.argmax(under, axis=1)
    hi = ts[np.arange(len(ts)), j]
    lo = np.where(j > 0, ts[np.arange(len(ts)), np.maximum(j - 1, 0)], t0)
    for _ in range(8):
        mid = 0.5 * (lo + hi)
        p = o + mid[:, None] * d
        below = p[:, 2] - hf.height(p[:, :2]) <= TOL_HIT_M
        hi = np.where(below, mid, hi)
        lo = np.where(below, lo, mid)
    return np.where(found, hi, np.inf)


def _rotate_rows(R: np.ndarray, x3: np.ndarray) -> np.ndarray:
    """``R^T x`` for ``(3, K)`` columns, summed left to right without fused multiply-adds (a BLAS
    product may fuse them, machine-dependently), as the compiled caster of
    :mod:`sim_world.cast_kernel` does: the two agree to the last bit."""
    out = np.empty_like(x3)
    for i in range(3):
        out[i] = R[0, i] * x3[0] + R[1, i] * x3[1] + R[2, i] * x3[2]
    return out


def safe_inverse(d3: np.ndarray) -> np.ndarray:
    """``1 / d`` with exact zeros replaced by 1e-300 first: a huge but finite reciprocal, so no
    ``0 * inf = NaN`` arises in the slab tests."""
    return 1.0 / np.where(d3 == 0.0, 1e-300, d3)


def slab3(o3: np.ndarray, inv3: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit parameters of rays ``o + t d`` through the axis-aligned box ``[lo, hi]``.

    ``o3``, ``inv3``: ``(3, K)`` origins and reciprocal directions. An axis-parallel ray has a
    huge reciprocal on that axis, so outside that slab both of its parameters are huge with one
    sign and the ray misses, inside they bracket everything.
    """
    t1 = (lo[0] - o3[0]) * inv3[0]
    t2 = (hi[0] - o3[0]) * inv3[0]
    t_near, t_far = np.minimum(t1, t2), np.maximum(t1, t2)
    for k in (1, 2):
        t1 = (lo[k] - o3[k]) * inv3[k]
        t2 = (hi[k] - o3[k]) * inv3[k]
        np.maximum(t_near, np.minimum(t1, t2), out=t_near)
        np.minimum(t_far, np.maximum(t1, t2), out=t_far)
    return t_near, t_far


def first_entry(t_in: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """Hit distance into a solid given the ray's [t_in, t_out] overlap: 0 if it starts inside."""
    hit = (t_out >= np.maximum(t_in, 0.0)) & (t_out >= 0.0)
    return np.where(hit, np.maximum(t_in, 0.0), np.inf)
