"""Compiled camera-frustum tests of the frame: landmarks in view, and primitives' pixel rectangles.

Per camera frame the world tests every landmark against every camera's frustum
(:meth:`agent.camera.CameraConfig.in_frustum`) and projects every primitive's bounding box into
every depth camera (:meth:`sim_world.depth.DepthRenderer.pixel_rects`). In numpy both are a
dozen or two whole-array passes (or, for the few primitives, as many calls on tiny arrays),
where the cost is the passes and the calls, not the arithmetic. The kernels here do the same
per element in one compiled loop.

Bit-identical to the numpy code by construction: the inputs that numpy computes with BLAS or
``einsum`` (points in the camera frames, the corners, the sphere distances) are still computed
there and passed in; the kernels do only elementwise arithmetic (``*``, ``/``, ``+``, ``-``,
``ceil``, ``floor``, comparisons) in the reference's order, without fast-math (nothing fused or
reassociated), so every decision and every rectangle bound is the same. Tests compare them with
the numpy code on random and boundary inputs. Without numba the numpy code runs.
"""

from __future__ import annotations

import numpy as np

from agent.camera import CameraConfig
from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit

__all__ = ["HAVE_NUMBA", "in_frustum", "pixel_rects"]


def in_frustum(camera: CameraConfig, p_C: np.ndarray) -> np.ndarray:
    """``camera.in_frustum(p_C)`` for ``p_C (n, L, 3)``: ``(n, L)`` bool (compiled when numba is there)."""
    if not HAVE_NUMBA:  # pragma: no cover
        return camera.in_frustum(p_C)
    p = np.ascontiguousarray(p_C, dtype=float)
    out = np.empty(p.shape[:2], dtype=np.bool_)
    _in_frustum_kernel(p.reshape(-1, 3), float(camera.fx_px), float(camera.fy_px), float(camera.cx_px),
                       float(camera.cy_px), float(camera.width_px), float(camera.height_px),
                       float(camera.min_depth_m), float(camera.max_depth_m), out.reshape(-1))
    return out


def _in_frustum_kernel(p, fx, fy, cx, cy, width, height, z_min, z_max, out):
    for k in range(p.shape[0]):
        z = p[k, 2]
        u = fx * p[k, 0] / z + cx
        v = fy * p[k, 1] / z + cy
        out[k] = z >= z_min and z <= z_max and u >= 0.0 and u < width and v >= 0.0 and v < height


def pixel_rects(c_C: np.ndarray, dist_m: np.ndarray, sphere_r_m: np.ndarray, ray_range_m: float,
                camera: CameraConfig, width_px: int, height_px: int) -> np.ndarray:
    """:meth:`~sim_world.depth.DepthRenderer.pixel_rects` from its projected inputs (compiled).

    ``c_C (n, P, 8, 3)``: each primitive's bounding-box corners in each camera; ``dist_m (n, P)``:
    camera centre to the primitive's bounding-sphere centre; ``sphere_r_m (P,)``. Returns
    ``(n, P, 4)`` int64 ``[u0, u1, v0, v1]`` (``[1, 0, 1, 0]`` where the primitive is not seen).
    """
    c = np.ascontiguousarray(c_C, dtype=float)
    n, P = c.shape[:2]
    out = np.empty((n, P, 4), dtype=np.int64)
    _rects_kernel(c, np.ascontiguousarray(dist_m, dtype=float), np.ascontiguousarray(sphere_r_m, dtype=float),
                  float(ray_range_m), float(camera.fx_px), float(camera.fy_px), float(camera.cx_px),
                  float(camera.cy_px), int(width_px), int(height_px), out)
    return out


def _clip(x, lo, hi):
    """np.clip of a non-NaN float (minimum(maximum(x, lo), hi))."""
    x = lo if x < lo else x
    return hi if x > hi else x


def _rects_kernel(c, dist, sphere_r, ray_range, fx, fy, cx, cy, w, h, out):
    for i in range(c.shape[0]):
        for p in range(c.shape[1]):
            all_front, any_front = True, False
            u_lo, u_hi, v_lo, v_hi = np.inf, -np.inf, np.inf, -np.inf
            for k in range(8):
                z = c[i, p, k, 2]
                if z > 1e-6:
                    any_front = True
                else:
                    all_front = False
                u = fx * c[i, p, k, 0] / z + cx
                v = fy * c[i, p, k, 1] / z + cy
                u_lo, u_hi = min(u_lo, u), max(u_hi, u)  # (finite whenever all corners are in front)
                v_lo, v_hi = min(v_lo, v), max(v_hi, v)
            if all_front:
                u0, u1 = np.ceil(u_lo - 0.5), np.floor(u_hi - 0.5)
                v0, v1 = np.ceil(v_lo - 0.5), np.floor(v_hi - 0.5)
            else:  # some corner behind the camera: every pixel may see it
                u0, u1, v0, v1 = 0.0, float(w - 1), 0.0, float(h - 1)
            seen = any_front and (dist[i, p] - sphere_r[p] <= ray_range) and u1 >= u0 and v1 >= v0
            seen = seen and u1 >= 0 and u0 <= w - 1 and v1 >= 0 and v0 <= h - 1
            if seen:
                out[i, p, 0] = np.int64(_clip(u0, -1.0, float(w)))
                out[i, p, 1] = np.int64(_clip(u1, -1.0, float(w)))
                out[i, p, 2] = np.int64(_clip(v0, -1.0, float(h)))
                out[i, p, 3] = np.int64(_clip(v1, -1.0, float(h)))
            else:
                out[i, p, 0], out[i, p, 1], out[i, p, 2], out[i, p, 3] = 1, 0, 1, 0


if HAVE_NUMBA:
    _clip = _jit()(_clip)
    _in_frustum_kernel = _jit()(_in_frustum_kernel)
    _rects_kernel = _jit()(_rects_kernel)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels."""
    cam = CameraConfig()
    in_frustum(cam, np.ones((1, 1, 3)))
    pixel_rects(np.ones((1, 1, 8, 3)), np.ones((1, 1)), np.ones(1), 1.0, cam, cam.width_px, cam.height_px)
