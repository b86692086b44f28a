"""Depth images rendered by the scene's ray caster.

Each pixel casts one ray through its centre (``CameraConfig.ray_directions_C`` of the camera
resampled to the depth image size, default 64 x 48) and reports the *z-depth* of the first
hit (distance along the optical axis, as depth cameras do). Pixels without a return within
``max_range_m`` (z-depth) hold ``max_range_m``, as :class:`protocol.messages.DepthImage`
prescribes. Optional stereo-like noise (off by default) adds Gaussian z-depth noise with
standard deviation ``noise_scale * z^2 sigma_d / (f b)`` using the camera's disparity noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.camera import CameraConfig
from agent.geometry import invert_transform
from protocol.config import require
from protocol.messages import DepthImage
from sim_world import cast_kernel, frustum_kernel
from sim_world.scene import Scene
from sim_world.visibility import camera_half_angle_rad


@dataclass(frozen=True)
class DepthConfig:
    """Depth image size, range and noise. Defaults: 64 x 48, 10 m, noise-free."""

    width_px: int = 64
    height_px: int = 48
    max_range_m: float = 10.0
    noise_scale: float = 0.0

    def __post_init__(self) -> None:
        require(self.width_px >= 2, "width_px", "must be at least 2")
        require(self.height_px >= 2, "height_px", "must be at least 2")
        require(self.max_range_m > 0, "max_range_m", "must be positive")
        require(self.noise_scale >= 0, "noise_scale", "must be non-negative")


class DepthRenderer:
    """Renders ``(n, h, w)`` depth images for ``n`` camera poses at once."""

    def __init__(self, camera: CameraConfig, config: DepthConfig | None = None):
        self.config = config or DepthConfig()
        self.camera = camera.scaled(self.config.width_px, self.config.height_px)
        rays = self.camera.ray_directions_C().reshape(-1, 3)
        self._rays_C = rays
        self._z = rays[:, 2]
        # A ray's length limit that caps its z-depth at max_range_m.
        self._max_t = self.config.max_range_m / self._z
        self.half_angle_rad = camera_half_angle_rad(self.camera)
        self.ray_range_m = float(self._max_t.max())
        self._pixel = np.arange(rays.shape[0], dtype=np.int64)
        self._ray_tables: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _tables(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-ray length limit, camera and pixel for ``n`` cameras (the same every frame: built once per n)."""
        tables = self._ray_tables.get(n)
        if tables is None:
            R = self._rays_C.shape[0]
            tables = (np.tile(self._max_t, n), np.repeat(np.arange(n, dtype=np.int64), R), np.tile(self._pixel, n))
            self._ray_tables[n] = tables  # (private; the caster only reads them)
        return tables

    def render(self, scene: Scene, T_W_C: np.ndarray, rngs=None, *, compiled: bool | None = None) -> np.ndarray:
        """Depth images ``(n, h, w)`` float32 (m) for cameras ``T_W_C (n, 4, 4)``.

        ``rngs``: one generator per camera for the depth noise (used when ``noise_scale > 0``).
        The rays go to the compiled caster, culled by :meth:`pixel_rects` (``compiled=False`` or
        no numba: the numpy caster with :meth:`candidate_pixels`; the same images).
        """
        T_W_C = np.asarray(T_W_C, dtype=float).reshape(-1, 4, 4)
        n, R = len(T_W_C), self._rays_C.shape[0]
        dirs = np.matmul(self._rays_C[None], np.swapaxes(T_W_C[:, :3, :3], 1, 2)).reshape(-1, 3)
        origins = np.repeat(T_W_C[:, :3, 3], R, axis=0)
        if compiled if compiled is not None else cast_kernel.HAVE_NUMBA:
            max_t, group, pixel = self._tables(n)
            rects = self.pixel_rects(scene, T_W_C)
            t = scene.cast_rects(origins, dirs, max_t, group, pixel, self.config.width_px, rects)
        else:
            t = scene.cast(origins, dirs, np.tile(self._max_t, n), candidates=self.candidate_pixels(scene, T_W_C))
        z = t.reshape(n, R) * self._z
        if self.config.noise_scale > 0 and rngs is not None:
            cam = self.camera
            sigma = self.config.noise_scale * z**2 * cam.sigma_disparity_px / (cam.fx_px * cam.stereo_baseline_m)
            noise = np.stack([r.standard_normal(R) for r in rngs])
            z = np.where(np.isfinite(z), z + sigma * noise, z)
        z = np.where(np.isfinite(z), np.clip(z, 0.0, self.config.max_range_m), self.config.max_range_m)
        return z.reshape(n, self.config.height_px, self.config.width_px).astype(np.float32)

    def candidate_pixels(self, scene: Scene, T_W_C: np.ndarray) -> list[np.ndarray | None]:
        """Per primitive, the flat indices (camera-major) of the pixels whose rays may hit it.

        The primitive's bounding box is projected into every camera: where all eight corners are
        in front, its image lies inside the corners' pixel rectangle (the projection of a convex
        body is the hull of its projected corners); where some are behind, every pixel counts;
        where all are behind or it is out of range, none.
        """
        u0, u1, v0, v1, seen = self._projected_rects(scene, T_W_C)
        h, w = self.config.height_px, self.config.width_px
        cols, rows = np.arange(w), np.arange(h)
        n = len(T_W_C)
        out: list[np.ndarray | None] = []
        for p in range(scene.n_primitives):
            cams = np.flatnonzero(seen[:, p])
            if cams.size == 0:
                out.append(np.zeros(0, dtype=np.intp))
                continue
            full = (u0[cams, p] <= 0) & (u1[cams, p] >= w - 1) & (v0[cams, p] <= 0) & (v1[cams, p] >= h - 1)
            if cams.size == n and full.all():
                out.append(None)
                continue
            col_ok = (cols >= u0[cams, p, None]) & (cols <= u1[cams, p, None])
            row_ok = (rows >= v0[cams, p, None]) & (rows <= v1[cams, p, None])
            mask = row_ok[:, :, None] & col_ok[:, None, :]
            local = np.nonzero(mask)
            out.append(cams[local[0]] * (h * w) + local[1] * w + local[2])
        return out

    def pixel_rects(self, scene: Scene, T_W_C: np.ndarray, *, compiled: bool | None = None) -> np.ndarray:
        """``(n, P, 4)`` int ``[u0, u1, v0, v1]``: the pixels (inclusive column and row ranges) of
        each camera whose rays may hit each primitive, the same as :meth:`candidate_pixels`
        (an empty range, ``u0 > u1``, where none may).

        The corners and sphere distances are computed here; the rest of the projection runs
        compiled (:mod:`sim_world.frustum_kernel`, the same bits; ``compiled=False``: numpy).
        """
        if compiled if compiled is not None else frustum_kernel.HAVE_NUMBA:
            c_C, dist = self._projection_inputs(scene, T_W_C)
            return frustum_kernel.pixel_rects(c_C, dist, scene.sphere_r, self.ray_range_m, self.camera,
                                              self.config.width_px, self.config.height_px)
        u0, u1, v0, v1, seen = self._projected_rects(scene, T_W_C)
        w, h = self.config.width_px, self.config.height_px
        # Clipped just outside the image first, so that huge values convert to int exactly as
        # they compare with the pixel indices.
        rect = np.stack([np.clip(u0, -1, w), np.clip(u1, -1, w), np.clip(v0, -1, h), np.clip(v1, -1, h)], axis=-1)
        rect = np.where(seen[..., None], rect, 0.0).astype(np.int64)  # (NaN where not seen)
        rect[~seen] = (1, 0, 1, 0)
        return rect

    @staticmethod
    def _projection_inputs(scene: Scene, T_W_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounding-box corners in each camera ``(n, P, 8, 3)`` and camera-to-sphere-centre
        distances ``(n, P)`` (m)."""
        T_C_W = invert_transform(T_W_C)
        corners = scene.bounding_corners  # (P, 8, 3)
        c_C = np.einsum("nij,pkj->npki", T_C_W[:, :3, :3], corners) + T_C_W[:, None, None, :3, 3]
        return c_C, np.linalg.norm(scene.sphere_c[None] - T_W_C[:, None, :3, 3], axis=2)

    def _projected_rects(self, scene: Scene, T_W_C: np.ndarray):
        """Pixel rectangle ``u0, u1, v0, v1 (n, P)`` (float, inclusive) and ``seen (n, P)``."""
        cam = self.camera
        h, w = self.config.height_px, self.config.width_px
        c_C, dist = self._projection_inputs(scene, T_W_C)
        z = c_C[..., 2]
        front = z > 1e-6
        all_front = front.all(axis=2)
        any_front = front.any(axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx_px * c_C[..., 0] / z + cam.cx_px
            v = cam.fy_px * c_C[..., 1] / z + cam.cy_px
        # Pixel i has its centre at i + 0.5; keep the columns/rows whose centre is in the rectangle.
        u0 = np.where(all_front, np.ceil(u.min(axis=2) - 0.5), 0)
        u1 = np.where(all_front, np.floor(u.max(axis=2) - 0.5), w - 1)
        v0 = np.where(all_front, np.ceil(v.min(axis=2) - 0.5), 0)
        v1 = np.where(all_front, np.floor(v.max(axis=2) - 0.5), h - 1)
        # Out of range: the bounding sphere's nearest point is beyond the longest ray.
        seen = any_front & (dist - scene.sphere_r[None] <= self.ray_range_m) & (u1 >= u0) & (v1 >= v0)
        seen &= (u1 >= 0) & (u0 <= w - 1) & (v1 >= 0) & (v0 <= h - 1)
        return u0, u1, v0, v1, seen

    def message(self, agent: str, seq: int, stamp_ns: int, T_B_C: np.ndarray, depth_m: np.ndarray) -> DepthImage:
        """Wrap one rendered image into a :class:`~protocol.messages.DepthImage`."""
        cam = self.camera
        return DepthImage(agent=agent, seq=seq, stamp_ns=stamp_ns, fx_px=cam.fx_px, fy_px=cam.fy_px,
                          cx_px=cam.cx_px, cy_px=cam.cy_px, max_range_m=self.config.max_range_m,
                          T_B_C=T_B_C, depth_m=depth_m)
