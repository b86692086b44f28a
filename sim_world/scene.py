"""The scene: all obstacles of a world packed for vectorised ray casting, culling and distances.

A :class:`Scene` holds the primitives of :mod:`sim_world.obstacles` (boxes first, then
cylinders, then the height field). :meth:`Scene.cast` intersects many rays at once and returns
the first hit distance of each (``inf`` for none within its ``max_t``). Rays belong to
*groups* (one per camera); :meth:`Scene.relevant_for_cameras` culls, per group, the primitives
whose bounding sphere is out of range or outside the camera's cone, so each primitive is
tested only against the rays that can see it (or pass per-primitive ``candidates``, as the
depth renderer does from projected bounding boxes).

Primitives flagged ``ground`` (the floor, the terrain) are what vehicles stand on: they are
left out of :meth:`Scene.signed_distance` collision checks and make up
:meth:`Scene.ground_height`. An enclosure's floor face counts as ground in the same way.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from sim_world import cast_kernel
from sim_world.obstacles import (
    Box,
    Cylinder,
    HeightField,
    ray_box,
    ray_cylinder,
    ray_heightfield,
    safe_inverse,
)

__all__ = ["Box", "Cylinder", "HeightField", "Scene", "SceneGround", "candidates_from_groups"]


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
             relevant: np.ndarray | None = None, *, candidates=None, return_ids: bool = False,
             compiled: bool | None = None):
        """First hit distance along each ray.

        ``origins``, ``dirs`` ``(K, 3)`` in W (``dirs`` unit length), ``max_t`` scalar or ``(K,)``
        (m). Culling, optional: ``groups`` ``(K,)`` (group index of each ray) with ``relevant``
        ``(G, P)`` from :meth:`relevant_for_cameras`; or ``candidates``, one entry per primitive:
        the indices of the rays to test against it (``None``: all rays). Returns ``t (K,)``
        (``inf`` where nothing is hit within ``max_t``), and with ``return_ids`` also the hit
        primitive index ``(K,)`` (-1 for none).

        Without ``candidates`` the rays go to the compiled kernel of :mod:`sim_world.cast_kernel`
        (``compiled=False``, or numba missing: the numpy reference below, with equal results).
        """
        if candidates is None and (cast_kernel.HAVE_NUMBA if compiled is None else compiled):
            o = np.asarray(origins, dtype=float).reshape(-1, 3)
            K = o.shape[0]
            limit = np.broadcast_to(np.asarray(max_t, dtype=float), (K,))
            if relevant is None:
                g, rect = np.zeros(K, dtype=np.int64), self._all_rect
            else:
                g, rect = groups, np.where(np.asarray(relevant, dtype=bool)[..., None], _PIXEL_RECT, _EMPTY_RECT)
            t, ids = self.packed.cast(o, dirs, limit, g, np.zeros(K, dtype=np.int64), 1, rect)
            return (t, ids) if return_ids else t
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
                    inv3 = safe_inverse(d3)
                oo, dd, ii, lim = o3, d3, inv3, np.minimum(limit, best)
            else:
                dd = d3[:, idx]
                oo, ii, lim = o3[:, idx], safe_inverse(dd), np.minimum(limit[idx], best[idx])
            t = self._cast_one(p, oo, dd, ii, lim)
            better = t < lim
            if not better.any():
                continue
            sel = np.flatnonzero(better) if idx is None else idx[better]
            best[sel] = t[better]
            ids[sel] = p
        return (best, ids) if return_ids else best

    def cast_rects(self, origins: np.ndarray, dirs: np.ndarray, max_t: np.ndarray, groups: np.ndarray,
                   pixels: np.ndarray, width: int, rects: np.ndarray) -> np.ndarray:
        """First hit distance along each ray, culled by pixel rectangles (compiled).

        ``origins``, ``dirs`` ``(K, 3)`` in W, ``max_t (K,)`` (m); ray k is pixel ``pixels[k]``
        (row-major, ``width`` columns) of camera ``groups[k]`` and is tested against primitive p
        only if that pixel lies in ``rects[groups[k], p] = [u0, u1, v0, v1]`` (inclusive).
        Returns ``t (K,)``, ``inf`` where nothing is hit.
        """
        return self.packed.cast(origins, dirs, max_t, groups, pixels, width, rects)[0]

    @functools.cached_property
    def packed(self) -> cast_kernel.PackedScene:
        """The primitives packed for the compiled kernels."""
        return cast_kernel.PackedScene(self)

    @functools.cached_property
    def _all_rect(self) -> np.ndarray:
        return np.zeros((1, self.n_primitives, 4), dtype=np.int64)

    @functools.cached_property
    def bounding_corners(self) -> np.ndarray:
        """``(P, 8, 3)`` corners of a box bounding each primitive (for projection culling), read-only."""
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
        corners = np.array(out, dtype=float).reshape(-1, 8, 3)
        corners.flags.writeable = False
        return corners

    @functools.cached_property
    def _bounding_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre ``(B + C, 3)`` and radius ``(B + C,)`` of a sphere around each box and cylinder."""
        centres = [self.box_c[i] for i in range(self.n_boxes)]
        radii = [float(np.linalg.norm(self.box_h[i])) for i in range(self.n_boxes)]
        for i in range(self.n_cylinders):
            zc = 0.5 * (self.cyl_z[i, 0] + self.cyl_z[i, 1])
            centres.append(np.array([self.cyl_xy[i, 0], self.cyl_xy[i, 1], zc]))
            radii.append(float(np.hypot(self.cyl_r[i], 0.5 * (self.cyl_z[i, 1] - self.cyl_z[i, 0]))))
        return np.array(centres, dtype=float).reshape(-1, 3), np.array(radii, dtype=float)

    def _cast_one(self, p: int, o3, d3, inv3, limit) -> np.ndarray:
        if p < self.n_boxes:
            return ray_box(o3, d3, inv3, self.box_c[p], self.box_R[p], self.box_h[p],
                           inverted=bool(self.box_inverted[p]), axis_aligned=self._box_axis_aligned[p])
        if p < self.n_boxes + self.n_cylinders:
            i = p - self.n_boxes
            return ray_cylinder(o3, d3, inv3, self.cyl_xy[i], float(self.cyl_r[i]), float(self.cyl_z[i, 0]),
                                float(self.cyl_z[i, 1]))
        return ray_heightfield(self.heightfield, o3, d3, inv3, limit)

    # --- distances and ground -------------------------------------------------------------

    def signed_distance(self, points: np.ndarray, *, include_ground: bool = False,
                        cutoff_m: float | None = None) -> np.ndarray:
        """Distance (m) from ``(n, 3)`` points to the nearest solid, negative inside one.

        Ground primitives (and an enclosure's floor face) are skipped unless ``include_ground``.
        The height field contributes its vertical gap scaled by ``1 / sqrt(1 + L^2)``, a lower
        bound of the true distance. With ``cutoff_m`` only distances below it are exact: a box
        or cylinder whose bounding sphere is farther than that from every point is skipped, and
        where nothing is nearer the result is some value ``>= cutoff_m`` (the collision check
        of every control step asks only "closer than the vehicle radius?").
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        best = np.full(pts.shape[0], np.inf)
        near = None
        if cutoff_m is not None and pts.shape[0]:
            centres, radii = self._bounding_spheres
            gap = np.linalg.norm(pts[:, None, :] - centres[None], axis=2) - radii[None]
            near = (gap < cutoff_m).any(axis=0)
        for i, box in enumerate(self.boxes):
            if box.ground and not include_ground and not box.inverted:
                continue
            if near is not None and not box.inverted and not near[i]:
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
            if near is not None and not near[self.n_boxes + i]:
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


class SceneGround:
    """A scene's :meth:`Scene.ground_height` as a ground function ``(n, 2) -> (n,)`` (m), with
    ``default_m`` where there is no ground; the compiled fleet evaluates it itself."""

    def __init__(self, scene: Scene, default_m: float = 0.0):
        self.scene = scene
        self.default_m = float(default_m)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        return self.scene.ground_height(xy, self.default_m)


# Culling rectangles of a one-pixel image: relevant (the pixel is inside) and culled (empty).
_PIXEL_RECT = np.zeros(4, dtype=np.int64)
_EMPTY_RECT = np.array([1, 0, 1, 0], dtype=np.int64)


def candidates_from_groups(groups: np.ndarray, relevant: np.ndarray) -> list[np.ndarray | None]:
    """Per primitive, the rays whose group has it relevant (``None`` where every group does)."""
    groups = np.asarray(groups)
    out: list[np.ndarray | None] = []
    for p in range(relevant.shape[1]):
        col = relevant[:, p]
        out.append(None if col.all() else np.flatnonzero(col[groups]))
    return out
