"""Which landmarks each camera sees: frustum, depth range and occlusion by ray casting.

For ``n`` cameras and ``L`` landmarks, :func:`visible_landmarks` first applies the camera model
(:meth:`agent.camera.CameraConfig.in_frustum`: in front, within the depth range, projecting
inside the image) to all ``n x L`` pairs at once, then casts one ray per surviving pair from the
camera centre to the landmark through the scene. A landmark is occluded when anything is hit
more than ``OCCLUSION_MARGIN_M`` before it: landmarks lie *on* surfaces, so the ray always
meets their own surface at their distance, and the margin keeps that from counting. The
height field's tracer treats rays that graze the terrain for long as hits, so features seen at
a few degrees of incidence on the terrain count as occluded (they would not be trackable).

:func:`visible_landmarks_naive` is the plain reference (one camera, one landmark, one ray at a
time) for the tests and the benchmark's baseline.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from agent.camera import CameraConfig
from agent.geometry import invert_transform
from sim_world import frustum_kernel
from sim_world.scene import Scene

OCCLUSION_MARGIN_M = 0.02


@functools.lru_cache(maxsize=64)  # a camera (a frozen config) asks every frame
def camera_half_angle_rad(camera: CameraConfig) -> float:
    """Half the diagonal field of view: every ray of the image lies within it of the axis."""
    corners_u = np.array([0.0, camera.width_px])
    corners_v = np.array([0.0, camera.height_px])
    tx = np.max(np.abs(corners_u - camera.cx_px)) / camera.fx_px
    ty = np.max(np.abs(corners_v - camera.cy_px)) / camera.fy_px
    return math.atan(math.hypot(tx, ty))


@functools.lru_cache(maxsize=64)
def feature_ray_range_m(camera: CameraConfig) -> float:
    """Longest camera-to-feature distance: the depth limit at the image corner."""
    return camera.max_depth_m / math.cos(camera_half_angle_rad(camera))


def relevant_primitives(scene: Scene, camera: CameraConfig, T_W_C: np.ndarray, range_m: float) -> np.ndarray:
    """``(n, P)`` bool: primitives each camera can possibly see within ``range_m``."""
    T_W_C = np.asarray(T_W_C, dtype=float).reshape(-1, 4, 4)
    return scene.relevant_for_cameras(T_W_C[:, :3, 3], T_W_C[:, :3, 2], camera_half_angle_rad(camera), range_m)


@dataclass(frozen=True, eq=False)
class Visibility:
    """``visible (n, L)`` bool and the landmarks in each camera frame, ``p_C (n, L, 3)`` (m)."""

    visible: np.ndarray
    p_C: np.ndarray

    @property
    def counts(self) -> np.ndarray:
        """Visible landmarks per camera, ``(n,)``."""
        return self.visible.sum(axis=1)


def visible_landmarks(scene: Scene, camera: CameraConfig, T_W_C: np.ndarray, points_W: np.ndarray,
                      relevant: np.ndarray | None = None) -> Visibility:
    """Frustum, range and occlusion test of ``points_W (L, 3)`` for cameras ``T_W_C (n, 4, 4)``.

    ``relevant`` ``(n, P)`` (from :func:`relevant_primitives`) culls the scene per camera; by
    default it is computed here.
    """
    T_W_C = np.asarray(T_W_C, dtype=float).reshape(-1, 4, 4)
    pts = np.asarray(points_W, dtype=float).reshape(-1, 3)
    T_C_W = invert_transform(T_W_C)
    # (n, L, 3): every landmark in every camera frame.
    p_C = np.matmul(pts[None], np.swapaxes(T_C_W[:, :3, :3], 1, 2)) + T_C_W[:, None, :3, 3]
    in_view = frustum_kernel.in_frustum(camera, p_C)  # camera.in_frustum, compiled (the same bits)
    cam_idx, lm_idx = np.nonzero(in_view)
    if cam_idx.size:
        if relevant is None:
            relevant = relevant_primitives(scene, camera, T_W_C, feature_ray_range_m(camera))
        origins = T_W_C[cam_idx, :3, 3]
        delta = pts[lm_idx] - origins
        dist = np.sqrt(np.einsum("ij,ij->i", delta, delta))
        dirs = delta / dist[:, None]
        t = scene.cast(origins, dirs, dist - OCCLUSION_MARGIN_M, groups=cam_idx, relevant=relevant)
        blocked = np.isfinite(t)
        in_view[cam_idx[blocked], lm_idx[blocked]] = False
    return Visibility(in_view, p_C)


def visible_landmarks_naive(scene: Scene, camera: CameraConfig, T_W_C: np.ndarray, points_W: np.ndarray) -> np.ndarray:
    """Reference implementation: loops over cameras and landmarks, one ray per call, no culling."""
    T_W_C = np.asarray(T_W_C, dtype=float).reshape(-1, 4, 4)
    pts = np.asarray(points_W, dtype=float).reshape(-1, 3)
    out = np.zeros((len(T_W_C), len(pts)), dtype=bool)
    for i, T in enumerate(T_W_C):
        R, o = T[:3, :3], T[:3, 3]
        for j, p in enumerate(pts):
            p_C = R.T @ (p - o)
            if not camera.in_frustum(p_C):
                continue
            dist = float(np.linalg.norm(p - o))
            t = scene.cast(o[None], ((p - o) / dist)[None], dist - OCCLUSION_MARGIN_M)
            out[i, j] = not np.isfinite(t[0])
    return out
