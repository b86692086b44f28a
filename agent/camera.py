"""Pinhole stereo camera: intrinsics, mount, projection, frustum test, stereo noise.

One model serves the planner (which predicts what a camera will see), the simulator (which
renders what it does see) and the VIO simulation (which triangulates with stereo noise), so
that all three agree on what "visible" means.

Frames: C is the camera (x right, y down, z forward); B is the FLU body. The default mount
looks along the body x axis, optionally pitched down by ``pitch_down_rad``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from agent.geometry import make_transform, rot_y

# Camera axes expressed in the body for a forward-looking camera:
# x_C -> -y_B (right), y_C -> -z_B (down), z_C -> +x_B (forward).
R_B_C_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole stereo camera.

    Defaults: a 640x480 camera with a 90 deg horizontal field of view (about 74 deg vertical),
    features usable between 0.3 and 8 m, a 9.5 cm stereo baseline (Intel RealSense D455) with
    0.5 px feature noise and 0.25 px disparity noise.
    """

    fx_px: float = 320.0
    fy_px: float = 320.0
    cx_px: float = 320.0
    cy_px: float = 240.0
    width_px: int = 640
    height_px: int = 480
    min_depth_m: float = 0.3
    max_depth_m: float = 8.0
    stereo_baseline_m: float = 0.095
    sigma_pixel_px: float = 0.5
    sigma_disparity_px: float = 0.25
    mount_position_B_m: tuple[float, float, float] = (0.1, 0.0, 0.0)
    pitch_down_rad: float = 0.0

    @property
    def T_B_C(self) -> np.ndarray:
        """Camera pose in the body, ``(4, 4)``, a fresh array. Pitching down rotates about the body y axis."""
        return self._T_B_C.copy()

    @functools.cached_property
    def _T_B_C(self) -> np.ndarray:
        # Built once per configuration (a frozen one): the planner and the simulator ask for it
        # several times per frame.
        return make_transform(rot_y(self.pitch_down_rad) @ R_B_C_FORWARD, self.mount_position_B_m)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0, 0, 1.0]])

    def scaled(self, width_px: int, height_px: int) -> CameraConfig:
        """The same camera resampled to another image size (for example the depth image)."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        return replace(self, fx_px=self.fx_px * sx, fy_px=self.fy_px * sy, cx_px=self.cx_px * sx,
                       cy_px=self.cy_px * sy, width_px=width_px, height_px=height_px)

    def project(self, p_C: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(..., 2)`` of points ``p_C`` ``(..., 3)``; z must be positive."""
        p_C = np.asarray(p_C, dtype=float)
        z = p_C[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx_px * p_C[..., 0] / z + self.cx_px
            v = self.fy_px * p_C[..., 1] / z + self.cy_px
        return np.stack([u, v], axis=-1)

    def in_frustum(self, p_C: np.ndarray) -> np.ndarray:
        """True where a point lies within the depth range and projects inside the image.

        ``(..., 3) -> (...,)`` bool. Occlusion is not considered here (the simulator adds it).
        """
        p_C = np.asarray(p_C, dtype=float)
        z = p_C[..., 2]
        uv = self.project(p_C)
        with np.errstate(invalid="ignore"):
            return (
                (z >= self.min_depth_m)
                & (z <= self.max_depth_m)
                & (uv[..., 0] >= 0.0)
                & (uv[..., 0] < self.width_px)
                & (uv[..., 1] >= 0.0)
                & (uv[..., 1] < self.height_px)
            )

    def ray_directions_C(self) -> np.ndarray:
        """Unit rays through the pixel centres, ``(height_px, width_px, 3)`` in C."""
        u = np.arange(self.width_px) + 0.5
        v = np.arange(self.height_px) + 0.5
        uu, vv = np.meshgrid(u, v)
        d = np.stack(
            [(uu - self.cx_px) / self.fx_px, (vv - self.cy_px) / self.fy_px, np.ones_like(uu)],
            axis=-1,
        )
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def stereo_covariance_C(self, p_C: np.ndarray) -> np.ndarray:
        """Covariance ``(..., 3, 3)`` of a stereo-triangulated point ``p_C`` ``(..., 3)``, in C.

        The camera measures (u, v, disparity d = f b / z) with independent noise
        ``sigma_pixel_px`` on u and v and ``sigma_disparity_px`` on d. Propagating through
        ``z = f b / d, x = (u - c_x) z / f_x, y = (v - c_y) z / f_y`` gives the Jacobian
        ``J = [[z/f_x, 0, (x/z) g], [0, z/f_y, (y/z) g], [0, 0, g]]`` with
        ``g = dz/dd = -z^2 / (f_x b)``, so the depth noise grows as ``z^2 / (f b)``.
        """
        p_C = np.asarray(p_C, dtype=float)
        x, y, z = p_C[..., 0], p_C[..., 1], p_C[..., 2]
        g = -(z**2) / (self.fx_px * self.stereo_baseline_m)
        J = np.zeros((*p_C.shape[:-1], 3, 3))
        J[..., 0, 0] = z / self.fx_px
        J[..., 1, 1] = z / self.fy_px
        J[..., 0, 2] = x / z * g
        J[..., 1, 2] = y / z * g
        J[..., 2, 2] = g
        s = np.array([self.sigma_pixel_px, self.sigma_pixel_px, self.sigma_disparity_px]) ** 2
        return (J * s) @ np.swapaxes(J, -1, -2)

    def stereo_covariance_B(self, p_B: np.ndarray) -> np.ndarray:
        """:meth:`stereo_covariance_C` for points given, and returned, in the body frame."""
        T_B_C = self.T_B_C
        R_B_C = T_B_C[:3, :3]
        p_C = (np.asarray(p_B, dtype=float) - T_B_C[:3, 3]) @ R_B_C
        return R_B_C @ self.stereo_covariance_C(p_C) @ R_B_C.T
