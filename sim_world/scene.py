"""Obstacle primitives and a vectorised ray caster over all of them.

Primitives (all in the world frame W, ENU, metres):

* :class:`Box`: an oriented box (centre, full size, roll/pitch/yaw). ``inverted=True`` makes it
  an *enclosure*: its inside is free space and everything outside is solid (a room's walls,
  floor and ceiling as one primitive, which is also six times cheaper to ray cast).
* :class:`Cylinder`: a vertical, capped cylinder (tree trunks, pillars).
* :class:`HeightField`: terrain ``z = h(x, y)`` by bilinear interpolation of a regular grid;
  solid below. Outside its rectangle there is no terrain.

A :class:`Scene` packs them into arrays. :meth:`Scene.cast` intersects many rays at once and
returns the first hit distance of each (``inf`` for none within its ``max_t``). Rays belong to
*groups* (one per camera); :meth:`Scene.relevant_for_cameras` culls, per group, the primitives
whose bounding sphere is out of range or outside the camera's cone, so each primitive is
tested only against the rays that can see it. Boxes and cylinders are exact slab/quadric
tests; the height field is sphere-traced with its global Lipschitz bound (each step is the
vertical gap over the largest rate at which the gap can shrink, so it never passes the first
crossing) to a 1 mm gap.

Primitives flagged ``ground`` (the floor, the terrain) are what vehicles stand on: they are
left out of :meth:`Scene.signed_distance` collision checks and make up
:meth:`Scene.ground_height`. An enclosure's floor face counts as ground in the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import rot_x, rot_y, rot_z

_TOL_HIT_M = 1e-3  # height-field gap at which a ray counts as having hit the terrain
_MAX_TRACE_STEPS = 24  # then grazing rays are finished by marching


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


class Scene:
    """All obstacles of a world, packed for vectorised queries.

    Primitive indices: boxes first, then cylinders, then the height field (if any).
    """

    def __init__(self, boxes=(), cylinders=(), heightfield: HeightField | None = None):
        self.boxes: tuple[Box, ...] = tuple(boxes)
        self.cylinders: tuple[Cylinder, ...] = tuple(cylinders)
        self.heightfield = heightfield
        nb, nc = len(self.boxes), len(self.cylinders)
        self.n_boxes, self.n_cylinders = nb, nc
        self.n_primitives = nb + nc + (heightfield is not None)
        self.names = tuple(b.name for b in self.boxes) + tuple(c.name for c in self.cylinders) + (
            (heightfield.name,) if heightfield is not None else ())
        self.box_c = np.array([b.center_m for b in self.boxes], dtype=float).reshape(nb, 3)
        self.box_R = np.array([b.R_W_O for b in self.boxes], dtype=float).reshape(nb, 3, 3)
        self.box_h = np.array([b.half_m for b in self.boxes], dtype=float).reshape(nb, 3)
        self.box_inverted = np.array([b.inverted for b in self.boxes], dtype=bool)
        self._box_axis_aligned = [bool(np.array_equal(R, np.eye(3))) for R in self.box_R]
        self.cyl_xy = np.array([c.center_xy_m for c in self.cylinders], dtype=float).reshape(nc, 2)
        self.cyl_r = np.array([c.radius_m for c in self.cylinders], dtype=float)
        self.cyl_z = np.array([(c.z_min_m, c.z_max_m) for c in self.cylinders], dtype=float).reshape(nc, 2)
        self.ground_mask = np.array([b.ground for b in self.boxes] + [c.ground for c in self.cylinders] + (
            [heightfield.ground] if heightfield is not None else []), dtype=bool)
        # Bounding spheres for culling.
        centers, radii = [], []
        for b in self.boxes:
            centers.append(b.center_m)
            radii.append(float(np.linalg.norm(b.half_m)))
        for c in self.cylinders:
            centers.append((c.center_xy_m[0], c.center_xy_m[1], 0.5 * (c.z_min_m + c.z_max_m)))
            radii.append(math.hypot(c.radius_m, 0.5 * (c.z_max_m - c.z_min_m)))
        if heightfield is not None:
            x0, x1, y0, y1 = heightfield.extent_xy_m
            hz = heightfield.heights_m
            centers.append((0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (hz.min() + hz.max())))
            radii.append(0.5 * math.sqrt((x1 - x0) ** 2 + (y1 - y0) ** 2 + (hz.max() - hz.min()) ** 2))
        self.sphere_c = np.array(centers, dtype=float).reshape(-1, 3)
        self.sphere_r = np.array(radii, dtype=float)

    # --- culling --------------------------------------------------------------------------

    def relevant_for_cameras(self, origins: np.ndarray, axes: np.ndarray, half_angle_rad: float,
                             range_m: float) -> np.ndarray:
        """``(G, P)`` bool: primitive p may be hit by a ray of camera g.

        ``origins`` ``(G, 3)`` camera centres, ``axes`` ``(G, 3)`` unit optical axes in W; rays
        leave within ``half_angle_rad`` of the axis and are at most ``range_m`` long. A primitive
        is kept when its bounding sphere is within range and intersects that cone.
        """
        d = self.sphere_c[None, :, :] - np.asarray(origins, dtype=float)[:, None, :]
        dist = np.linalg.norm(d, axis=-1)
        r = self.sphere_r[None, :]
        inside = dist <= r
        with np.errstate(invalid="ignore", divide="ignore"):
            cos_c = np.einsum("gpk,gk->gp", d, np.asarray(axes, dtype=float)) / dist
            angle = np.arccos(np.clip(cos_c, -1.0, 1.0)) - np.arcsin(np.clip(r / dist, 0.0, 1.0))
        return inside | ((dist - r <= range_m) & (angle <= half_angle_rad))

    # --- ray casting ----------------------------------------------------------------------

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_t, groups: np.ndarray | None = None,
             relevant: np.ndarray | None = None, *, candidates=None, return_ids: bool = False):
        """First hit distance along each ray.

        ``origins``, ``dirs`` ``(K, 3)`` in W (``dirs`` unit length), ``max_t`` scalar or ``(K,)``
        (m). Culling, optional: ``groups`` ``(K,)`` (group index of each ray) with ``relevant``
        ``(G, P)`` from :meth:`relevant_for_cameras`; or ``candidates``, one entry per primitive:
        the indices of the rays to test against it (``None``: all rays). Returns ``t (K,)``
        (``inf`` where nothing is hit within ``max_t``), and with ``return_ids`` also the hit
        primitive index ``(K,)`` (-1 for none).
        """
        # Component-major (3, K) arrays: the per-axis arithmetic below runs on contiguous rows.
        o3 = np.ascontiguousarray(np.asarray(origins, dtype=float).reshape(-1, 3).T)
        d3 = np.ascontiguousarray(np.asarray(dirs, dtype=float).reshape(-1, 3).T)
        K = o3.shape[1]
        inv3 = None
        limit = np.broadcast_to(np.asarray(max_t, dtype=float), (K,))
        best = np.full(K, np.inf)
        ids = np.full(K, -1, dtype=np.intp)
        if candidates is None and relevant is not None:
            candidates = candidates_from_groups(groups, relevant)
        for p in range(self.n_primitives):
            idx = None if candidates is None else candidates[p]
            if idx is not None and len(idx) == 0:
                continue
            if idx is None:
                if inv3 is None:
                    inv3 = _safe_inverse(d3)
                oo, dd, ii, lim = o3, d3, inv3, np.minimum(limit, best)
            else:
                dd = d3[:, idx]
                oo, ii, lim = o3[:, idx], _safe_inverse(dd), np.minimum(limit[idx], best[idx])
            t = self._cast_one(p, oo, dd, ii, lim)
            better = t < lim
            if not better.any():
                continue
            sel = np.flatnonzero(better) if idx is None else idx[better]
            best[sel] = t[better]
            ids[sel] = p
        return (best, ids) if return_ids else best

    @property
    def bounding_corners(self) -> np.ndarray:
        """``(P, 8, 3)`` corners of a box bounding each primitive (for projection culling)."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        out = []
        for i in range(self.n_boxes):
            out.append(self.box_c[i] + (signs * self.box_h[i]) @ self.box_R[i].T)
        for i in range(self.n_cylinders):
            lo = np.array([*(self.cyl_xy[i] - self.cyl_r[i]), self.cyl_z[i, 0]])
            hi = np.array([*(self.cyl_xy[i] + self.cyl_r[i]), self.cyl_z[i, 1]])
            out.append(0.5 * (lo + hi) + signs * 0.5 * (hi - lo))
        if self.heightfield is not None:
            x0, x1, y0, y1 = self.heightfield.extent_xy_m
            lo = np.array([x0, y0, self.heightfield.heights_m.min() - 1.0])
            hi = np.array([x1, y1, self.heightfield.heights_m.max()])
            out.append(0.5 * (lo + hi) + signs * 0.5 * (hi - lo))
        return np.array(out, dtype=float).reshape(-1, 8, 3)

    def _cast_one(self, p: int, o3, d3, inv3, limit) -> np.ndarray:
        if p < self.n_boxes:
            return self._cast_box(p, o3, d3, inv3)
        if p < self.n_boxes + self.n_cylinders:
            return self._cast_cylinder(p - self.n_boxes, o3, d3, inv3)
        return self._cast_heightfield(o3, d3, inv3, limit)

    def _cast_box(self, i: int, o3, d3, inv3) -> np.ndarray:
        R, h, c = self.box_R[i], self.box_h[i], self.box_c[i]
        if self._box_axis_aligned[i] or o3.shape[1] == 0:
            o_l = o3 - c[:, None]
            inv_l = inv3
        else:
            o_l = R.T @ (o3 - c[:, None])
            inv_l = _safe_inverse(R.T @ d3)
        if self.box_inverted[i]:
            # From inside the enclosure the ray leaves it (hits a wall) where it crosses the first
            # far plane: on each axis the plane ahead of it. Outside the enclosure is solid.
            t_out = (np.where(inv_l[0] > 0, h[0], -h[0]) - o_l[0]) * inv_l[0]
            for k in (1, 2):
                np.minimum(t_out, (np.where(inv_l[k] > 0, h[k], -h[k]) - o_l[k]) * inv_l[k], out=t_out)
            inside = (np.abs(o_l[0]) < h[0]) & (np.abs(o_l[1]) < h[1]) & (np.abs(o_l[2]) < h[2])
            return np.where(inside, t_out, 0.0)
        t_in, t_out = _slab3(o_l, inv_l, -h, h)
        return _first_entry(t_in, t_out)

    def _cast_cylinder(self, i: int, o3, d3, inv3) -> np.ndarray:
        ex = o3[0] - self.cyl_xy[i, 0]
        ey = o3[1] - self.cyl_xy[i, 1]
        a = d3[0] * d3[0] + d3[1] * d3[1]
        b = ex * d3[0] + ey * d3[1]
        c = ex * ex + ey * ey - self.cyl_r[i] ** 2
        disc = b * b - a * c
        vertical = a < 1e-14
        a_safe = np.where(vertical, 1.0, a)
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0 = np.where(vertical, -np.inf, (-b - sq) / a_safe)
        t1 = np.where(vertical, np.inf, (-b + sq) / a_safe)
        miss_xy = np.where(vertical, c > 0.0, disc < 0.0)
        tz1 = (self.cyl_z[i, 0] - o3[2]) * inv3[2]
        tz2 = (self.cyl_z[i, 1] - o3[2]) * inv3[2]
        t_in = np.maximum(t0, np.minimum(tz1, tz2))
        t_out = np.minimum(t1, np.maximum(tz1, tz2))
        t = _first_entry(t_in, t_out)
        t[miss_xy] = np.inf
        return t

    def _cast_heightfield(self, o3, d3, inv3, limit) -> np.ndarray:
        hf = self.heightfield
        x0, x1, y0, y1 = hf.extent_xy_m
        zlo = float(hf.heights_m.min()) - 1.0
        zhi = float(hf.heights_m.max())
        t_in, t_out = _slab3(o3, inv3, np.array([x0, y0, zlo]), np.array([x1, y1, zhi]))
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
        for it in range(_MAX_TRACE_STEPS):
            if act.size == 0:
                break
            gap = oz + t * dz - hf.height_xy(ox + t * dx, oy + t * dy)
            hit = alive & (gap <= _TOL_HIT_M)
            if hit.any():
                out[act[hit]] = t[hit]
            t = np.where(alive, t + np.maximum(gap * inv_rate, 0.2 * _TOL_HIT_M), t)
            alive &= ~hit & (t <= t_end)
            if it % 4 == 3 or it == _MAX_TRACE_STEPS - 1:  # compacting every step costs more than it saves
                act, t, t_end = act[alive], t[alive], t_end[alive]
                ox, oy, oz, dx, dy, dz, inv_rate = (a[alive] for a in (ox, oy, oz, dx, dy, dz, inv_rate))
                alive = np.ones(act.size, dtype=bool)
        if act.size:
            # Rays that graze the terrain converge slowly: finish them by marching in quarter cells
            # to the first sample at (or under) the surface, then bisecting back to the crossing.
            out[act] = self._march_heightfield(np.column_stack([ox, oy, oz]), np.column_stack([dx, dy, dz]), t, t_end)
        return out

    def _march_heightfield(self, o: np.ndarray, d: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
        hf = self.heightfield
        step = 0.25 * hf.cell_m
        n_steps = int(np.ceil((t1 - t0).max() / step)) + 1
        ts = np.minimum(t0[:, None] + step * np.arange(1, n_steps + 1)[None, :], t1[:, None])
        pts = o[:, None, :] + ts[..., None] * d[:, None, :]
        gap = pts[..., 2] - hf.height(pts[..., :2])
        under = gap <= _TOL_HIT_M
        found = under.any(axis=1)
        j = np.argmax(under, axis=1)
        hi = ts[np.arange(len(ts)), j]
        lo = np.where(j > 0, ts[np.arange(len(ts)), np.maximum(j - 1, 0)], t0)
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            p = o + mid[:, None] * d
            below = p[:, 2] - hf.height(p[:, :2]) <= _TOL_HIT_M
            hi = np.where(below, mid, hi)
            lo = np.where(below, lo, mid)
        return np.where(found, hi, np.inf)

    # --- distances and ground -------------------------------------------------------------

    def signed_distance(self, points: np.ndarray, *, include_ground: bool = False) -> np.ndarray:
        """Distance (m) from ``(n, 3)`` points to the nearest solid, negative inside one.

        Ground primitives (and an enclosure's floor face) are skipped unless ``include_ground``.
        The height field contributes its vertical gap scaled by ``1 / sqrt(1 + L^2)``, a lower
        bound of the true distance.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        best = np.full(pts.shape[0], np.inf)
        for i, box in enumerate(self.boxes):
            if box.ground and not include_ground and not box.inverted:
                continue
            q = (pts - self.box_c[i]) @ self.box_R[i]
            h = self.box_h[i]
            if box.inverted:
                # Distances to the six inner faces (positive inside); the floor face is ground.
                faces = np.concatenate([h - q, q + h], axis=1)  # +x,+y,+z then -x,-y,-z
                if box.ground and not include_ground:
                    faces = np.delete(faces, 5, axis=1)
                best = np.minimum(best, faces.min(axis=1))
            else:
                a = np.abs(q) - h
                outside = np.linalg.norm(np.maximum(a, 0.0), axis=1)
                best = np.minimum(best, outside + np.minimum(a.max(axis=1), 0.0))
        for i, cyl in enumerate(self.cylinders):
            if cyl.ground and not include_ground:
                continue
            radial = np.hypot(pts[:, 0] - self.cyl_xy[i, 0], pts[:, 1] - self.cyl_xy[i, 1]) - self.cyl_r[i]
            zc = 0.5 * (self.cyl_z[i, 0] + self.cyl_z[i, 1])
            axial = np.abs(pts[:, 2] - zc) - 0.5 * (self.cyl_z[i, 1] - self.cyl_z[i, 0])
            a = np.stack([radial, axial], axis=1)
            best = np.minimum(best, np.linalg.norm(np.maximum(a, 0.0), axis=1) + np.minimum(a.max(axis=1), 0.0))
        hf = self.heightfield
        if hf is not None and (include_ground or not hf.ground):
            gap = (pts[:, 2] - hf.height(pts[:, :2])) / math.sqrt(1.0 + hf.lipschitz**2)
            best = np.minimum(best, np.where(hf.contains_xy(pts[:, :2]), gap, np.inf))
        return best

    def ground_height(self, xy: np.ndarray, default_m: float = 0.0) -> np.ndarray:
        """Height of the ground (ground boxes' tops, an enclosure's floor, the terrain) under
        ``(n, 2)`` points; ``default_m`` where there is none."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        out = np.full(xy.shape[0], -np.inf)
        for i, box in enumerate(self.boxes):
            if not box.ground:
                continue
            # The top (or, for an enclosure, bottom) face of a level box.
            q = (xy - self.box_c[i, :2]) @ self.box_R[i, :2, :2]
            inside = np.all(np.abs(q) <= self.box_h[i, :2], axis=1)
            z = self.box_c[i, 2] + (-1.0 if box.inverted else 1.0) * self.box_h[i, 2]
            out = np.where(inside, np.maximum(out, z), out)
        for i, cyl in enumerate(self.cylinders):
            if cyl.ground:
                inside = np.hypot(xy[:, 0] - self.cyl_xy[i, 0], xy[:, 1] - self.cyl_xy[i, 1]) <= self.cyl_r[i]
                out = np.where(inside, np.maximum(out, self.cyl_z[i, 1]), out)
        hf = self.heightfield
        if hf is not None and hf.ground:
            out = np.where(hf.contains_xy(xy), np.maximum(out, hf.height(xy)), out)
        return np.where(np.isfinite(out), out, default_m)


def candidates_from_groups(groups: np.ndarray, relevant: np.ndarray) -> list[np.ndarray | None]:
    """Per primitive, the rays whose group has it relevant (``None`` where every group does)."""
    groups = np.asarray(groups)
    out: list[np.ndarray | None] = []
    for p in range(relevant.shape[1]):
        col = relevant[:, p]
        out.append(None if col.all() else np.flatnonzero(col[groups]))
    return out


def _safe_inverse(d3: np.ndarray) -> np.ndarray:
    """``1 / d`` with exact zeros replaced by 1e-300 first: a huge but finite reciprocal, so no
    ``0 * inf = NaN`` arises in the slab tests."""
    return 1.0 / np.where(d3 == 0.0, 1e-300, d3)


def _slab3(o3: np.ndarray, inv3: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def _first_entry(t_in: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """Hit distance into a solid given the ray's [t_in, t_out] overlap: 0 if it starts inside."""
    hit = (t_out >= np.maximum(t_in, 0.0)) & (t_out >= 0.0)
    return np.where(hit, np.maximum(t_in, 0.0), np.inf)
